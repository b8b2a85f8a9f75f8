"""Fixed-horizon training windows without materialising them, and the jittable batch sampler.

Layout of a `WindowedDataset` (M rows): each episode of length L is followed by H - 1 padding
rows, so a window of H rows starting at ANY real step stays inside its own episode block. Only
these padded flat arrays live on the device (M = N + E (H - 1) rows); a batch is gathered with
`vmap(lax.dynamic_slice)` from uniformly drawn window starts. For 1M steps, H = 100 and ~2k
episodes that is ~1.2M rows instead of the 100M rows all windows would take.

Padding rows: the episode's last observation (and goal) repeated, action 0 (in normalised units,
the middle of the range), reward 0, return 0, valid False, timesteps continuing L, L+1, ...
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.normalizers import DataNormalizers


def returns_to_go(rewards: Any, episode_starts: Any, episode_lengths: Any,
                  gamma: float) -> np.ndarray:
    """Discounted return from each step to the end of its episode: sum_k gamma^k r_{t+k}.

    rewards: [N] raw; episode_starts, episode_lengths: [E]. Returns [N] float32 (computed in
    float64). Host-side numpy; called once when building windows.
    """
    r = np.asarray(rewards, np.float64)
    starts = np.asarray(episode_starts, np.int64)
    lengths = np.asarray(episode_lengths, np.int64)
    if r.ndim != 1:
        raise ValueError(f"rewards: expected shape [N], got {r.shape}")
    if starts.shape != lengths.shape or starts.ndim != 1:
        raise ValueError(f"episode_starts {starts.shape} and episode_lengths {lengths.shape}: "
                         "expected equal shapes [E]")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma: expected a value in [0, 1], got {gamma}")
    out = np.zeros_like(r)
    for s, n in zip(starts, lengths):
        seg = r[s:s + n]
        # y[t] = x[t] + gamma y[t-1] over the reversed episode is the reverse discounted sum.
        out[s:s + n] = scipy.signal.lfilter([1.0], [1.0, -gamma], seg[::-1])[::-1]
    return out.astype(np.float32)


@flax.struct.dataclass
class WindowedDataset:
    """Padded flat arrays on device (M rows) plus every valid window start.

    observations: [M, obs_dim] normalised.      actions: [M, act_dim] normalised (0 on padding).
    rewards: [M] raw / reward_scale.            returns: [M] discounted RTG / returns_scale.
    goals: [M, goal_dim] normalised with the observation normaliser's goal dims ([M, 0] if none).
    valid: [M] bool, False on padding.          timesteps: [M] int32, step within the episode.
    starts: [S] int32, row of every real step (S = number of steps).
    normalizers: the DataNormalizers actually used (scales and goal dims resolved).
    horizon (static): window length H.  gamma (static): discount used for `returns`.
    max_timestep (static): 1 + the largest value in `timesteps` (size of a time embedding table).
    """

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    returns: jax.Array
    goals: jax.Array
    valid: jax.Array
    timesteps: jax.Array
    starts: jax.Array
    normalizers: DataNormalizers
    horizon: int = flax.struct.field(pytree_node=False, default=1)
    gamma: float = flax.struct.field(pytree_node=False, default=0.99)
    max_timestep: int = flax.struct.field(pytree_node=False, default=1)

    @property
    def goal_obs_dims(self) -> tuple[int, ...] | None:
        return self.normalizers.goal_obs_dims

    @property
    def num_windows(self) -> int:
        return int(self.starts.shape[0])


@flax.struct.dataclass
class Batch:
    """A batch of B windows of H steps (model units).

    observations: [B, H, obs_dim]; actions: [B, H, act_dim]; rewards: [B, H]; valid: [B, H] bool;
    timesteps: [B, H] int32; returns: [B] RTG at the window start; goals: [B, goal_dim] dataset
    goal at the window start; hindsight_goals: [B, len(goal_obs_dims)] goal dims of the LAST VALID
    observation of the window (normalised), for hindsight relabelling ([B, 0] without goal dims);
    start_rows: [B] int32 row of each window start in the WindowedDataset (None if built by hand).
    """

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    valid: jax.Array
    timesteps: jax.Array
    returns: jax.Array
    goals: jax.Array
    hindsight_goals: jax.Array
    start_rows: jax.Array | None = None


def start_return(episodes: Episodes, gamma: float, returns_scale: float, quantile: float = 1.0,
                 termination_penalty: float = 0.0) -> float:
    """The `quantile` (1.0: the best) of the scaled discounted returns-to-go the episodes of
    `episodes` start with: returns_to_go(...)[first step] / returns_scale, over episodes.

    A return-conditioned planner evaluated from an env's initial state is asked for a return
    from a start state; the best start return is the most a target can ask without leaving the
    data, and a lower quantile stays where the data is denser. termination_penalty is added to
    the reward of every terminal step first, as methods that train on penalised returns
    (Diffuser, Decision Diffuser) do.
    """
    if returns_scale <= 0:
        raise ValueError(f"returns_scale: expected a positive value, got {returns_scale}")
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile: expected a value in [0, 1], got {quantile}")
    rewards = np.asarray(episodes.rewards, np.float64)
    if termination_penalty:
        rewards = rewards + termination_penalty * np.asarray(episodes.terminals, np.float64)
    rtg = returns_to_go(rewards, episodes.episode_starts, episodes.episode_lengths, gamma)
    starts = rtg[np.asarray(episodes.episode_starts)].astype(np.float64)
    return float(np.quantile(starts, quantile) / returns_scale)


def _resolve(name: str, explicit: Any, carried: Any, default: Any) -> Any:
    """A setting given both as a kwarg and on the normalisers must agree."""
    if explicit is None:
        return default if carried is None else carried
    if carried is not None and not np.array_equal(np.asarray(explicit), np.asarray(carried)):
        raise ValueError(f"{name}={explicit} differs from normalizers.{name}={carried}; "
                         "set it in one place")
    return explicit


def _resolve_normalizers(normalizers: Any, episodes: Episodes, returns_scale: float | None,
                         reward_scale: float | None,
                         goal_obs_dims: Sequence[int] | None) -> DataNormalizers:
    dims = None if goal_obs_dims is None else tuple(int(d) for d in goal_obs_dims)
    dims = _resolve("goal_obs_dims", dims, getattr(normalizers, "goal_obs_dims", None), None)
    if episodes.goals is not None:
        if dims is None:
            raise ValueError("goal_obs_dims: the dataset has goals, so say which observation dims "
                             "they correspond to (e.g. (0, 1) for Maze2D x, y)")
        if len(dims) != episodes.goal_dim:
            raise ValueError(f"goal_obs_dims={dims}: expected {episodes.goal_dim} dims to match "
                             f"goals [N, {episodes.goal_dim}]")
    if dims is not None and (min(dims) < 0 or max(dims) >= episodes.obs_dim):
        raise ValueError(f"goal_obs_dims={dims}: expected indices in [0, {episodes.obs_dim})")
    rew = _resolve("reward_scale", reward_scale, getattr(normalizers, "reward_scale", None), 1.0)
    ret = _resolve("returns_scale", returns_scale, getattr(normalizers, "returns_scale", None),
                   1.0)
    for name, value in (("reward_scale", rew), ("returns_scale", ret)):
        if not float(value) > 0.0:
            raise ValueError(f"{name}: expected > 0, got {value}")
    return DataNormalizers(observations=normalizers.observations, actions=normalizers.actions,
                           reward_scale=float(rew), returns_scale=float(ret), goal_obs_dims=dims)


def _padded_rows(lengths: np.ndarray, starts: np.ndarray,
                 horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each padded row: source step index [M], step within episode [M], validity [M]."""
    block = lengths + horizon - 1
    block_starts = np.concatenate([[0], np.cumsum(block)[:-1]])
    episode_of_row = np.repeat(np.arange(lengths.shape[0]), block)
    t = np.arange(int(block.sum())) - block_starts[episode_of_row]
    ep_len = lengths[episode_of_row]
    source = starts[episode_of_row] + np.minimum(t, ep_len - 1)
    return source, t, t < ep_len


def make_windowed_dataset(episodes: Episodes, horizon: int, *, normalizers: DataNormalizers,
                          gamma: float = 0.99, returns_scale: float | None = None,
                          reward_scale: float | None = None,
                          goal_obs_dims: Sequence[int] | None = None) -> WindowedDataset:
    """Normalises, pads and uploads `episodes` for windows of `horizon` steps.

    normalizers: a DataNormalizers (anything with `.observations` / `.actions` normalisers works).
    returns_scale, reward_scale, goal_obs_dims: None takes the value carried by `normalizers`
      (scales default to 1.0); a value given both here and there must agree.
    gamma: discount of the returns-to-go (computed on raw rewards, then divided by returns_scale).
    """
    if int(horizon) < 1:
        raise ValueError(f"horizon: expected >= 1, got {horizon}")
    horizon = int(horizon)
    dn = _resolve_normalizers(normalizers, episodes, returns_scale, reward_scale, goal_obs_dims)
    source, t, valid = _padded_rows(episodes.episode_lengths, episodes.episode_starts, horizon)

    obs = np.asarray(dn.observations.normalize(episodes.observations))[source]
    act = np.asarray(dn.actions.normalize(episodes.actions))[source]
    act[~valid] = 0.0
    rew = np.where(valid, episodes.rewards[source] / dn.reward_scale, 0.0)
    rtg = returns_to_go(episodes.rewards, episodes.episode_starts, episodes.episode_lengths, gamma)
    ret = np.where(valid, rtg[source] / dn.returns_scale, 0.0)
    if episodes.goals is not None:
        goals = np.asarray(dn.goal_normalizer().normalize(episodes.goals))[source]
    else:
        goals = np.zeros((source.shape[0], 0), np.float32)
    return WindowedDataset(
        observations=jnp.asarray(obs, jnp.float32), actions=jnp.asarray(act, jnp.float32),
        rewards=jnp.asarray(rew, jnp.float32), returns=jnp.asarray(ret, jnp.float32),
        goals=jnp.asarray(goals, jnp.float32), valid=jnp.asarray(valid),
        timesteps=jnp.asarray(t, jnp.int32), starts=jnp.asarray(np.flatnonzero(valid), jnp.int32),
        normalizers=dn, horizon=horizon, gamma=float(gamma), max_timestep=int(t.max()) + 1)


def _window(arr: jax.Array, start: jax.Array, horizon: int) -> jax.Array:
    """arr: [M, ...] -> [H, ...] rows start .. start + H - 1."""
    return jax.lax.dynamic_slice_in_dim(arr, start, horizon, axis=0)


@functools.partial(jax.jit, static_argnames=("batch_size",))
def sample_batch(dataset: WindowedDataset, key: jax.Array, batch_size: int) -> Batch:
    """Draws `batch_size` windows uniformly over all valid starts (with replacement)."""
    idx = jax.random.randint(key, (batch_size,), 0, dataset.starts.shape[0])
    rows = dataset.starts[idx]                                              # [B]
    take = jax.vmap(functools.partial(_window, horizon=dataset.horizon), in_axes=(None, 0))
    obs = take(dataset.observations, rows)                                  # [B, H, obs_dim]
    valid = take(dataset.valid, rows)                                       # [B, H]
    # Valid rows form a prefix of each window (a window starts at a real step).
    last = jnp.sum(valid.astype(jnp.int32), axis=1) - 1                     # [B]
    last_obs = jnp.take_along_axis(obs, last[:, None, None], axis=1)[:, 0]  # [B, obs_dim]
    dims = dataset.goal_obs_dims
    hindsight = (last_obs[:, np.asarray(dims)] if dims is not None
                 else jnp.zeros((batch_size, 0), obs.dtype))
    return Batch(observations=obs, actions=take(dataset.actions, rows),
                 rewards=take(dataset.rewards, rows), valid=valid,
                 timesteps=take(dataset.timesteps, rows), returns=dataset.returns[rows],
                 goals=dataset.goals[rows], hindsight_goals=hindsight, start_rows=rows)


def make_batch_sampler(dataset: WindowedDataset,
                       batch_size: int) -> Callable[[jax.Array], Batch]:
    """`sample(key) -> Batch`, jitted once; the dataset is passed as an argument, not baked into
    the compiled program as a constant."""
    batch_size = int(batch_size)
    if batch_size < 1:
        raise ValueError(f"batch_size: expected >= 1, got {batch_size}")

    def sample(key: jax.Array) -> Batch:
        return sample_batch(dataset, key, batch_size)

    return sample
