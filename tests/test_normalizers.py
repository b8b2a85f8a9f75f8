"""Normalisers: round trips, CDF uniformity and clamping, constant dims, select_dims, dicts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.data import (
    NORMALIZERS, CDFNormalizer, DataNormalizers, Episodes, GaussianNormalizer, MinMaxNormalizer,
    data_normalizers_from_dict, data_normalizers_to_dict, fit_data_normalizers, fit_normalizer,
    normalizer_from_dict, normalizer_to_dict)


def _data(n=4000, seed=0):
    rng = np.random.default_rng(seed)
    # Skewed, heavy-tailed, bounded and constant dims.
    return np.stack([rng.normal(2.0, 3.0, n), rng.exponential(1.0, n), rng.uniform(-5, 5, n),
                     np.full(n, 1.5), rng.standard_t(3, n)], axis=1).astype(np.float32)


@pytest.mark.parametrize("kind", sorted(NORMALIZERS))
def test_round_trip_and_constant_dims(kind):
    x = _data()
    n = fit_normalizer(kind, x, num_quantiles=500)
    assert type(n).kind == kind
    y = jax.jit(lambda a: n.normalize(a))(x)
    assert y.shape == x.shape
    np.testing.assert_array_equal(np.asarray(y[:, 3]), 0.0)       # constant dim -> 0
    back = np.asarray(n.unnormalize(y))
    np.testing.assert_array_equal(back[:, 3], 1.5)                # ... and back exactly
    scale = x.std(axis=0) + 1.0
    # CDF inverts piecewise-linearly between quantiles: exact at quantile knots, close between.
    tol = 2e-2 if kind == "cdf" else 1e-5
    assert np.max(np.abs(back - x) / scale) < tol


@pytest.mark.parametrize("kind", sorted(NORMALIZERS))
def test_batched_leading_dims_without_rank_promotion(kind):
    x = _data(600)
    n = fit_normalizer(kind, x, num_quantiles=50)
    xb = x.reshape(20, 30, 5)
    np.testing.assert_allclose(np.asarray(n.normalize(xb)).reshape(600, 5),
                               np.asarray(n.normalize(x)), atol=1e-6)
    with pytest.raises(ValueError, match=r"\[\.\.\., 5\]"):
        n.normalize(x[:, :4])


def test_cdf_maps_training_data_uniformly_into_range_and_clamps():
    x = _data(20000)
    n = fit_normalizer("cdf", x, num_quantiles=1000)
    y = np.asarray(n.normalize(x))
    assert y.min() >= -1.0 and y.max() <= 1.0
    for d in (0, 1, 2, 4):
        hist, _ = np.histogram(y[:, d], bins=10, range=(-1, 1))
        np.testing.assert_allclose(hist / len(y), 0.1, atol=0.01)
    # Outside the fitted range -> clamped; unnormalize clamps y first.
    far = np.array([[1e3, 1e3, 1e3, 1e3, 1e3], [-1e3, -1e3, -1e3, 1.5, -1e3]], np.float32)
    yf = np.asarray(n.normalize(far))
    np.testing.assert_array_equal(yf[0, [0, 1, 2, 4]], 1.0)
    np.testing.assert_array_equal(yf[1, [0, 1, 2, 4]], -1.0)
    np.testing.assert_allclose(np.asarray(n.unnormalize(jnp.full((1, 5), 3.0)))[0],
                               x.max(axis=0), rtol=1e-6)


def test_minmax_maps_range_to_unit_interval_and_gaussian_standardises():
    x = _data()
    y = np.asarray(fit_normalizer("minmax", x).normalize(x))
    np.testing.assert_allclose(y.min(axis=0)[[0, 1, 2, 4]], -1.0, atol=1e-6)
    np.testing.assert_allclose(y.max(axis=0)[[0, 1, 2, 4]], 1.0, atol=1e-6)
    z = np.asarray(fit_normalizer("gaussian", x).normalize(x))
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=1e-4)
    np.testing.assert_allclose(z.std(axis=0)[[0, 1, 2, 4]], 1.0, atol=1e-4)


@pytest.mark.parametrize("kind", sorted(NORMALIZERS))
def test_select_dims_matches_full_normaliser(kind):
    x = _data(1000)
    n = fit_normalizer(kind, x, num_quantiles=100)
    sub = n.select_dims((4, 0))
    assert type(sub) is type(n)
    np.testing.assert_allclose(np.asarray(sub.normalize(x[:, [4, 0]])),
                               np.asarray(n.normalize(x))[:, [4, 0]], atol=1e-6)
    with pytest.raises(ValueError, match="dims"):
        n.select_dims((5,))


@pytest.mark.parametrize("kind", sorted(NORMALIZERS))
def test_to_from_dict_round_trip(kind):
    x = _data(500)
    n = fit_normalizer(kind, x, num_quantiles=64)
    d = normalizer_to_dict(n)
    assert d["kind"] == kind and all(isinstance(a, np.ndarray) for a in d["arrays"].values())
    m = normalizer_from_dict(d)
    assert type(m) is type(n)
    np.testing.assert_array_equal(np.asarray(m.normalize(x)), np.asarray(n.normalize(x)))


def test_unknown_kind_lists_known_ones():
    with pytest.raises(ValueError, match=r"'cdf', 'gaussian', 'minmax'"):
        fit_normalizer("zscore", _data(10))
    with pytest.raises(ValueError, match="kind"):
        normalizer_from_dict({"kind": "nope", "arrays": {}})


def test_normalizers_are_pytrees_and_jittable():
    n = fit_normalizer("cdf", _data(300), num_quantiles=32)
    leaves = jax.tree.leaves(n)
    assert len(leaves) == 1 and leaves[0].shape == (32, 5)
    f = jax.jit(lambda norm, a: norm.unnormalize(norm.normalize(a)))
    assert f(n, _data(7)).shape == (7, 5)
    assert isinstance(n, CDFNormalizer)
    assert GaussianNormalizer.kind == "gaussian" and MinMaxNormalizer.kind == "minmax"


def test_data_normalizers_fit_goal_and_dict():
    x = _data(400)
    rng = np.random.default_rng(1)
    ep = Episodes.from_flat(x, rng.normal(size=(400, 2)), rng.normal(size=400),
                            np.zeros(400, bool), np.zeros(400, bool))
    dn = fit_data_normalizers(ep, "cdf", action_kind="gaussian", num_quantiles=50,
                              reward_scale=10.0, returns_scale=400.0, goal_obs_dims=(0, 2))
    assert isinstance(dn.actions, GaussianNormalizer)
    g = x[:5, [0, 2]]
    np.testing.assert_allclose(np.asarray(dn.normalize_goal(g)),
                               np.asarray(dn.observations.normalize(x[:5]))[:, [0, 2]], atol=1e-6)
    np.testing.assert_allclose(np.asarray(dn.unnormalize_goal(dn.normalize_goal(g))), g,
                               atol=0.05)
    back = data_normalizers_from_dict(data_normalizers_to_dict(dn))
    assert back.goal_obs_dims == (0, 2) and back.returns_scale == 400.0
    np.testing.assert_array_equal(np.asarray(back.actions.normalize(ep.actions)),
                                  np.asarray(dn.actions.normalize(ep.actions)))
    with pytest.raises(ValueError, match="goal_obs_dims"):
        DataNormalizers(dn.observations, dn.actions).goal_normalizer()
