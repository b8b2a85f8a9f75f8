"""Returns-to-go, padded window layout, and the jitted batch sampler."""

import jax
import numpy as np
import pytest

from dstacks_jax.data import (
    Episodes, fit_data_normalizers, make_batch_sampler, make_windowed_dataset, returns_to_go,
    sample_batch)

H = 4


def _episodes(lengths=(3, 6, 1, 5), goals=True, seed=0):
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    term = np.zeros(n, bool)
    term[np.cumsum(lengths) - 1] = True
    obs = rng.normal(size=(n, 3))
    return Episodes.from_flat(obs, rng.normal(size=(n, 2)), rng.normal(size=n), term,
                              np.zeros(n, bool),
                              goals=rng.normal(size=(n, 2)) if goals else None)


def _slow_rtg(rewards, starts, lengths, gamma):
    out = np.zeros(len(rewards))
    for s, n in zip(starts, lengths):
        for t in range(n):
            out[s + t] = sum(gamma ** k * rewards[s + t + k] for k in range(n - t))
    return out


def test_returns_to_go_matches_python_reference():
    ep = _episodes(lengths=(7, 1, 12))
    for gamma in (0.0, 0.9, 1.0):
        got = returns_to_go(ep.rewards, ep.episode_starts, ep.episode_lengths, gamma)
        want = _slow_rtg(ep.rewards.astype(np.float64), ep.episode_starts, ep.episode_lengths,
                         gamma)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="gamma"):
        returns_to_go(ep.rewards, ep.episode_starts, ep.episode_lengths, 1.5)


def _dataset(ep, **kw):
    dn = fit_data_normalizers(ep, "minmax", goal_obs_dims=(2, 0) if ep.goals is not None else None)
    kw.setdefault("gamma", 0.9)
    return make_windowed_dataset(ep, H, normalizers=dn, returns_scale=10.0, reward_scale=2.0,
                                 **kw), dn


def test_padded_layout_valid_mask_timesteps_and_values():
    ep = _episodes()
    ds, dn = _dataset(ep)
    assert ds.horizon == H
    ds = jax.tree.map(np.asarray, ds)  # host copies: one transfer instead of many device slices
    lengths = ep.episode_lengths
    m = int(lengths.sum() + len(lengths) * (H - 1))
    assert ds.observations.shape == (m, 3) and ds.goals.shape == (m, 2)
    assert ds.starts.shape == (ep.num_steps,)
    valid = np.asarray(ds.valid)
    want_valid = np.concatenate([np.r_[np.ones(n, bool), np.zeros(H - 1, bool)] for n in lengths])
    np.testing.assert_array_equal(valid, want_valid)
    want_t = np.concatenate([np.arange(n + H - 1) for n in lengths])
    np.testing.assert_array_equal(np.asarray(ds.timesteps), want_t)
    assert ds.max_timestep == int(want_t.max()) + 1
    np.testing.assert_array_equal(np.asarray(ds.starts), np.flatnonzero(want_valid))

    obs_n = np.asarray(dn.observations.normalize(ep.observations))
    rtg = returns_to_go(ep.rewards, ep.episode_starts, ep.episode_lengths, 0.9)
    row = 0
    for e, n in enumerate(lengths):
        s = ep.episode_starts[e]
        block = slice(row, row + n + H - 1)
        real, pad = slice(row, row + n), slice(row + n, row + n + H - 1)
        np.testing.assert_allclose(np.asarray(ds.observations[real]), obs_n[s:s + n], atol=1e-6)
        # Padding repeats the last observation / goal, zero action, reward and return.
        np.testing.assert_allclose(np.asarray(ds.observations[pad]),
                                   np.repeat(obs_n[s + n - 1][None], H - 1, 0), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(ds.actions[pad]), 0.0)
        np.testing.assert_array_equal(np.asarray(ds.rewards[pad]), 0.0)
        np.testing.assert_array_equal(np.asarray(ds.returns[pad]), 0.0)
        np.testing.assert_allclose(np.asarray(ds.rewards[real]), ep.rewards[s:s + n] / 2.0,
                                   rtol=1e-6)
        np.testing.assert_allclose(np.asarray(ds.returns[real]), rtg[s:s + n] / 10.0, rtol=1e-5,
                                   atol=1e-6)
        goals = np.asarray(dn.normalize_goal(ep.goals[s:s + n]))
        np.testing.assert_allclose(np.asarray(ds.goals[block]),
                                   np.concatenate([goals, np.repeat(goals[-1:], H - 1, 0)]),
                                   atol=1e-6)
        row += n + H - 1


def _reference_window(ds, row):
    sl = slice(row, row + H)
    return {k: np.asarray(getattr(ds, k)[sl]) for k in
            ("observations", "actions", "rewards", "valid", "timesteps")}


def test_sampler_under_jit_shapes_valid_starts_and_contents():
    ep = _episodes()
    ds, _ = _dataset(ep)
    sample = make_batch_sampler(ds, 64)
    batch = jax.tree.map(np.asarray, sample(jax.random.PRNGKey(1)))
    ds = jax.tree.map(np.asarray, ds)
    assert batch.observations.shape == (64, H, 3) and batch.actions.shape == (64, H, 2)
    assert batch.rewards.shape == batch.valid.shape == batch.timesteps.shape == (64, H)
    assert batch.returns.shape == (64,) and batch.goals.shape == (64, 2)
    assert batch.hindsight_goals.shape == (64, 2)
    rows = np.asarray(batch.start_rows)
    assert np.asarray(ds.valid)[rows].all()                       # only valid starts
    assert np.asarray(batch.valid[:, 0]).all()
    # Draws cover many distinct starts (uniform over all 15 real steps).
    assert len(set(rows.tolist())) >= 10
    for b in range(64):
        ref = _reference_window(ds, rows[b])
        for k, v in ref.items():
            np.testing.assert_array_equal(np.asarray(getattr(batch, k)[b]), v)
        assert np.asarray(batch.returns[b]) == np.asarray(ds.returns[rows[b]])
        np.testing.assert_array_equal(np.asarray(batch.goals[b]), np.asarray(ds.goals[rows[b]]))
        # Hindsight goal: goal dims (2, 0) of the last VALID observation in the window.
        last = int(ref["valid"].sum()) - 1
        np.testing.assert_array_equal(np.asarray(batch.hindsight_goals[b]),
                                      ref["observations"][last, [2, 0]])
    # Same key -> same batch; it is a pure function of the key.
    again = sample(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(np.asarray(again.start_rows), rows)


def test_windows_that_run_past_the_episode_end_are_masked():
    ep = _episodes(lengths=(2, 2))
    ds, _ = _dataset(ep)
    batch = sample_batch(ds, jax.random.PRNGKey(0), batch_size=32)
    t0 = np.asarray(batch.timesteps[:, 0])
    nvalid = np.asarray(batch.valid).sum(axis=1)
    np.testing.assert_array_equal(nvalid, 2 - t0)                 # length 2 episodes
    np.testing.assert_array_equal(np.asarray(batch.timesteps),
                                  t0[:, None] + np.arange(H)[None])


def test_no_goals_gives_empty_goal_arrays_and_errors_on_bad_settings():
    ep = _episodes(goals=False)
    ds, dn = _dataset(ep)
    assert ds.goals.shape == (ds.observations.shape[0], 0)
    batch = sample_batch(ds, jax.random.PRNGKey(0), batch_size=5)
    assert batch.goals.shape == (5, 0) and batch.hindsight_goals.shape == (5, 0)
    with pytest.raises(ValueError, match="returns_scale"):
        make_windowed_dataset(ep, H, normalizers=dn.replace(returns_scale=400.0),
                              returns_scale=10.0)
    with pytest.raises(ValueError, match="horizon"):
        make_windowed_dataset(ep, 0, normalizers=dn)
    g = _episodes(goals=True)
    with pytest.raises(ValueError, match="goal_obs_dims"):
        make_windowed_dataset(g, H, normalizers=fit_data_normalizers(g, "minmax"))


def test_scales_default_to_the_normalizers_values():
    ep = _episodes(goals=False)
    dn = fit_data_normalizers(ep, "gaussian", reward_scale=4.0)
    ds = make_windowed_dataset(ep, H, normalizers=dn, gamma=1.0)
    assert ds.normalizers.reward_scale == 4.0 and ds.normalizers.returns_scale == 1.0
    np.testing.assert_allclose(np.asarray(ds.rewards[:3]), ep.rewards[:3] / 4.0, rtol=1e-6)
    np.testing.assert_allclose(float(ds.returns[0]), ep.rewards[:3].sum(), rtol=1e-5)


def test_memory_is_flat_arrays_only():
    # 20k steps, H = 100: the dataset holds rows for steps + padding, never all windows.
    n, length, h = 20000, 500, 100
    rng = np.random.default_rng(0)
    term = np.zeros(n, bool)
    term[length - 1::length] = True
    ep = Episodes.from_flat(rng.normal(size=(n, 3)), rng.normal(size=(n, 2)), rng.normal(size=n),
                            term, np.zeros(n, bool))
    ds = make_windowed_dataset(ep, h, normalizers=fit_data_normalizers(ep, "gaussian"))
    assert ds.observations.shape[0] == n + (n // length) * (h - 1)
    assert sample_batch(ds, jax.random.PRNGKey(0), batch_size=8).observations.shape == (8, h, 3)
