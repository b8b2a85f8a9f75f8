"""Per-dimension normalisers (pytrees) for observations, actions and goals.

Every normaliser acts independently on each of the D feature dimensions of `x: [..., D]`, so
`n.select_dims(dims).normalize(x[..., dims]) == n.normalize(x)[..., dims]`; this is how a goal
(x, y) is normalised with the observation normaliser's x, y dimensions.

Kinds (registry `NORMALIZERS`):
  "cdf"      per-dimension empirical CDF, x -> 2 F(x) - 1 (the original release's default). F is
             the piecewise-linear interpolation of `num_quantiles` quantiles, so training data
             maps roughly uniformly onto [-1, 1]. Values outside the fitted range are CLAMPED to
             -1 / +1 (and unnormalize clamps y to [-1, 1]): the map is not invertible there.
  "gaussian" (x - mean) / std.
  "minmax"   affine map of [low, high] onto [-1, 1]; no clamping.
A constant dimension (zero spread) maps to 0 and back to its constant for every kind.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Mapping, Sequence, Union

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

_TINY = 1e-8  # spread below which a dimension counts as constant


def _row(v: jax.Array, x: jax.Array) -> jax.Array:
    """Reshapes per-dimension `v: [D]` to [1, ..., 1, D] matching `x: [..., D]` (no rank
    promotion), after checking the feature size."""
    if x.ndim == 0 or x.shape[-1] != v.shape[-1]:
        raise ValueError(f"x: expected shape [..., {v.shape[-1]}], got {tuple(x.shape)}")
    return jnp.reshape(v, (1,) * (x.ndim - 1) + v.shape)


def _dims_index(dims: Sequence[int], size: int) -> np.ndarray:
    idx = np.asarray(list(dims), dtype=np.int64)
    if idx.ndim != 1 or idx.size == 0 or idx.min() < -size or idx.max() >= size:
        raise ValueError(f"dims: expected a non-empty sequence of indices in [0, {size}), "
                         f"got {list(dims)}")
    return idx


@flax.struct.dataclass
class GaussianNormalizer:
    """x -> (x - mean) / std. mean, std: [D]; std of a constant dimension is stored as 1."""

    mean: jax.Array
    std: jax.Array
    kind: ClassVar[str] = "gaussian"

    def normalize(self, x: jax.Array) -> jax.Array:
        """x: [..., D] -> [..., D]."""
        x = jnp.asarray(x)
        return (x - _row(self.mean, x)) / _row(self.std, x)

    def unnormalize(self, y: jax.Array) -> jax.Array:
        """y: [..., D] -> [..., D]."""
        y = jnp.asarray(y)
        return y * _row(self.std, y) + _row(self.mean, y)

    def select_dims(self, dims: Sequence[int]) -> "GaussianNormalizer":
        idx = _dims_index(dims, self.mean.shape[0])
        return GaussianNormalizer(mean=self.mean[idx], std=self.std[idx])


@flax.struct.dataclass
class MinMaxNormalizer:
    """Affine map of [low, high] onto [-1, 1]. low, high: [D]. Constant dims map to 0."""

    low: jax.Array
    high: jax.Array
    kind: ClassVar[str] = "minmax"

    def _parts(self, x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        low, high = _row(self.low, x), _row(self.high, x)
        const = (high - low) <= _TINY
        return low, jnp.where(const, 1.0, high - low), const

    def normalize(self, x: jax.Array) -> jax.Array:
        """x: [..., D] -> [..., D]; [low, high] -> [-1, 1], no clamping."""
        x = jnp.asarray(x)
        low, span, const = self._parts(x)
        return jnp.where(const, 0.0, 2.0 * (x - low) / span - 1.0)

    def unnormalize(self, y: jax.Array) -> jax.Array:
        """y: [..., D] -> [..., D]."""
        y = jnp.asarray(y)
        low, span, const = self._parts(y)
        return jnp.where(const, low, (y + 1.0) * 0.5 * span + low)

    def select_dims(self, dims: Sequence[int]) -> "MinMaxNormalizer":
        idx = _dims_index(dims, self.low.shape[0])
        return MinMaxNormalizer(low=self.low[idx], high=self.high[idx])


@jax.jit  # one compiled call instead of many eager ops (normalising 1M rows, tests)
def _interp_per_dim(x: jax.Array, xp: jax.Array, fp: jax.Array) -> jax.Array:
    """Per-dimension jnp.interp. x: [..., D]; xp, fp: [Q, D] (xp non-decreasing per column)."""
    flat = jnp.reshape(x, (-1, x.shape[-1]))                      # [M, D]
    out = jax.vmap(jnp.interp, in_axes=(1, 1, 1), out_axes=1)(flat, xp, fp)
    return jnp.reshape(out, x.shape)


@flax.struct.dataclass
class CDFNormalizer:
    """x -> 2 F(x) - 1 with F the per-dimension empirical CDF.

    quantiles: [Q, D], column d holds the values of dimension d at probabilities
    linspace(0, 1, Q). F interpolates linearly between them; the inverse interpolates the quantile
    function. Inputs outside [quantiles[0], quantiles[-1]] are clamped to -1 / +1, and unnormalize
    clamps y to [-1, 1] first, so round trips are exact only inside the fitted range. Constant
    dimensions map to 0 and back to the constant.
    """

    quantiles: jax.Array
    kind: ClassVar[str] = "cdf"

    def _probs(self) -> jax.Array:
        q = self.quantiles.shape[0]
        probs = jnp.linspace(0.0, 1.0, q, dtype=self.quantiles.dtype)
        return jnp.broadcast_to(probs[:, None], self.quantiles.shape)

    def _const(self, x: jax.Array) -> jax.Array:
        return _row(self.quantiles[-1] - self.quantiles[0], x) <= _TINY

    def normalize(self, x: jax.Array) -> jax.Array:
        """x: [..., D] -> [..., D] in [-1, 1]."""
        x = jnp.asarray(x, self.quantiles.dtype)
        const = self._const(x)
        y = 2.0 * _interp_per_dim(x, self.quantiles, self._probs()) - 1.0
        return jnp.where(const, 0.0, y)

    def unnormalize(self, y: jax.Array) -> jax.Array:
        """y: [..., D] (clamped to [-1, 1]) -> [..., D] inside the fitted range."""
        y = jnp.asarray(y, self.quantiles.dtype)
        const = self._const(y)
        p = (jnp.clip(y, -1.0, 1.0) + 1.0) * 0.5
        x = _interp_per_dim(p, self._probs(), self.quantiles)
        return jnp.where(const, _row(self.quantiles[0], y), x)

    def select_dims(self, dims: Sequence[int]) -> "CDFNormalizer":
        idx = _dims_index(dims, self.quantiles.shape[1])
        return CDFNormalizer(quantiles=self.quantiles[:, idx])


Normalizer = Union[GaussianNormalizer, MinMaxNormalizer, CDFNormalizer]


def _fit_gaussian(data: np.ndarray, num_quantiles: int) -> GaussianNormalizer:
    del num_quantiles
    std = data.std(axis=0)
    std = np.where(std > _TINY, std, 1.0)  # constant dims: (x - c) / 1 = 0 and back exactly
    return GaussianNormalizer(mean=jnp.asarray(data.mean(axis=0), jnp.float32),
                              std=jnp.asarray(std, jnp.float32))


def _fit_minmax(data: np.ndarray, num_quantiles: int) -> MinMaxNormalizer:
    del num_quantiles
    return MinMaxNormalizer(low=jnp.asarray(data.min(axis=0), jnp.float32),
                            high=jnp.asarray(data.max(axis=0), jnp.float32))


def _fit_cdf(data: np.ndarray, num_quantiles: int) -> CDFNormalizer:
    if num_quantiles < 2:
        raise ValueError(f"num_quantiles: expected >= 2, got {num_quantiles}")
    q = np.quantile(data, np.linspace(0.0, 1.0, num_quantiles), axis=0)  # [Q, D], float64
    # float32 rounding keeps each column non-decreasing, as interp needs.
    return CDFNormalizer(quantiles=jnp.asarray(q, jnp.float32))


# name -> (class, fit function); the one place a kind string is resolved.
NORMALIZERS: dict[str, tuple[type, Any]] = {
    "cdf": (CDFNormalizer, _fit_cdf),
    "gaussian": (GaussianNormalizer, _fit_gaussian),
    "minmax": (MinMaxNormalizer, _fit_minmax),
}


def _lookup(kind: str) -> tuple[type, Any]:
    if kind not in NORMALIZERS:
        raise ValueError(f"normalizer kind: unknown {kind!r}, expected one of {sorted(NORMALIZERS)}")
    return NORMALIZERS[kind]


def fit_normalizer(kind: str, data: Any, num_quantiles: int = 1000) -> Normalizer:
    """Fits a normaliser of `kind` to `data: [N, D]` (host array; statistics in float64)."""
    _, fit = _lookup(kind)
    arr = np.asarray(data, np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise ValueError(f"data: expected shape [N, D] with N >= 1, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError("data: contains NaN or inf")
    return fit(arr, num_quantiles)


def normalizer_to_dict(n: Normalizer) -> dict[str, Any]:
    """{"kind": str, "arrays": {field: np.ndarray}}: kind goes to JSON, arrays to orbax."""
    arrays = {f.name: np.asarray(getattr(n, f.name)) for f in dataclasses.fields(n)}
    return {"kind": type(n).kind, "arrays": arrays}


def normalizer_from_dict(d: Mapping[str, Any]) -> Normalizer:
    """Inverse of `normalizer_to_dict`."""
    if "kind" not in d or "arrays" not in d:
        raise ValueError(f"normalizer dict: expected keys 'kind' and 'arrays', got {sorted(d)}")
    cls, _ = _lookup(d["kind"])
    arrays = {k: jnp.asarray(np.asarray(v), jnp.float32) for k, v in d["arrays"].items()}
    try:
        return cls(**arrays)
    except TypeError as e:
        raise ValueError(f"normalizer dict for kind {d['kind']!r}: bad array names "
                         f"{sorted(arrays)}: {e}") from e


@flax.struct.dataclass
class DataNormalizers:
    """Everything that maps raw dataset units to model units, as one pytree for checkpoints.

    observations, actions: per-dimension normalisers ([obs_dim], [act_dim]).
    reward_scale: per-step rewards are divided by it (None: not set, windows use 1).
    returns_scale: returns-to-go are divided by it (None: not set, windows use 1).
    goal_obs_dims (static): which observation dims a goal vector corresponds to, e.g. (0, 1) for
      Maze2D (x, y); goals are normalised with `observations.select_dims(goal_obs_dims)`.
    The scales are pytree leaves (traced under jit), the goal dims are static.
    """

    observations: Normalizer
    actions: Normalizer
    reward_scale: float | None = None
    returns_scale: float | None = None
    goal_obs_dims: tuple[int, ...] | None = flax.struct.field(pytree_node=False, default=None)

    def goal_normalizer(self) -> Normalizer:
        """The observation normaliser restricted to `goal_obs_dims`."""
        if self.goal_obs_dims is None:
            raise ValueError("goal_obs_dims: not set on these DataNormalizers, cannot normalise "
                             "goals")
        return self.observations.select_dims(self.goal_obs_dims)

    def normalize_goal(self, g: jax.Array) -> jax.Array:
        """g: [..., goal_dim] raw -> normalised."""
        return self.goal_normalizer().normalize(g)

    def unnormalize_goal(self, g: jax.Array) -> jax.Array:
        """g: [..., goal_dim] normalised -> raw."""
        return self.goal_normalizer().unnormalize(g)


def fit_data_normalizers(episodes: Any, kind: str = "cdf", *, action_kind: str | None = None,
                         num_quantiles: int = 1000, reward_scale: float | None = None,
                         returns_scale: float | None = None,
                         goal_obs_dims: Sequence[int] | None = None) -> DataNormalizers:
    """Fits observation and action normalisers to an `Episodes` container.

    kind: normaliser for observations (and actions unless `action_kind` is given).
    """
    return DataNormalizers(
        observations=fit_normalizer(kind, episodes.observations, num_quantiles),
        actions=fit_normalizer(action_kind or kind, episodes.actions, num_quantiles),
        reward_scale=None if reward_scale is None else float(reward_scale),
        returns_scale=None if returns_scale is None else float(returns_scale),
        goal_obs_dims=None if goal_obs_dims is None else tuple(int(d) for d in goal_obs_dims))


def data_normalizers_to_dict(dn: DataNormalizers) -> dict[str, Any]:
    """JSON-friendly except for the numpy arrays under each normaliser's "arrays"."""
    return {"observations": normalizer_to_dict(dn.observations),
            "actions": normalizer_to_dict(dn.actions),
            "reward_scale": None if dn.reward_scale is None else float(dn.reward_scale),
            "returns_scale": None if dn.returns_scale is None else float(dn.returns_scale),
            "goal_obs_dims": None if dn.goal_obs_dims is None else list(dn.goal_obs_dims)}


def data_normalizers_from_dict(d: Mapping[str, Any]) -> DataNormalizers:
    """Inverse of `data_normalizers_to_dict`."""
    dims = d.get("goal_obs_dims")
    return DataNormalizers(
        observations=normalizer_from_dict(d["observations"]),
        actions=normalizer_from_dict(d["actions"]),
        reward_scale=d.get("reward_scale"), returns_scale=d.get("returns_scale"),
        goal_obs_dims=None if dims is None else tuple(int(x) for x in dims))
