"""The `Episodes` container: flat per-step arrays of an offline RL dataset plus episode boundaries.

Everything downstream (windows, normalisers, HDF5 writers) works from this one host-side (numpy)
container. Steps of all episodes are stored back to back; episode `e` occupies rows
`episode_starts[e] : episode_starts[e] + episode_lengths[e]`, and the starts are always the running
sum of the lengths (episodes are packed, in order, with no gaps).
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Any, Mapping, Sequence

import numpy as np


class DatasetError(ValueError):
    """A dataset file or array is malformed; the message names the source (file) and the field."""


def _fail(source: str, field: str, problem: str) -> DatasetError:
    return DatasetError(f"{source}: field '{field}': {problem}")


def _as_array(x: Any, dtype: Any, source: str, field: str, rank: int) -> np.ndarray:
    """Converts `x` to `dtype` and checks its rank; [N, 1] is accepted for rank-1 fields."""
    try:
        # A value beyond float32's range becomes inf here, which the finiteness check reports.
        with np.errstate(over="ignore"):
            arr = np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise _fail(source, field, f"cannot convert to {np.dtype(dtype).name}: {e}") from e
    if rank == 1 and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]  # Some files store per-step scalars as [N, 1].
    if arr.ndim != rank:
        raise _fail(source, field, f"expected rank {rank}, got shape {arr.shape}")
    return arr


def _check_finite(arr: np.ndarray, source: str, field: str) -> None:
    """Raises naming the first non-finite step (row) of `arr`."""
    bad = ~np.isfinite(arr)
    if bad.any():
        rows = np.flatnonzero(bad.reshape(arr.shape[0], -1).any(axis=1))
        first = int(rows[0])
        value = arr[first] if arr.ndim == 1 else arr[first][bad[first]][0]
        raise _fail(source, field,
                    f"non-finite value {value} at step {first} ({rows.size} bad steps in all)")


def _episode_bounds(terminals: np.ndarray, timeouts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Episode starts/lengths from per-step done flags; a trailing unfinished segment is kept.

    terminals, timeouts: [N] bool. Returns starts [E] int64, lengths [E] int64.
    """
    n = terminals.shape[0]
    ends = np.flatnonzero(terminals | timeouts) + 1  # exclusive end of each finished episode
    if ends.size == 0 or ends[-1] != n:
        ends = np.append(ends, n)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    return starts, (ends - starts).astype(np.int64)


@dataclasses.dataclass(frozen=True, eq=False)
class Episodes:
    """All steps of a dataset, flat, with episode boundaries. Host-side numpy arrays.

    Attributes:
      observations: [N, obs_dim] float32.
      actions: [N, act_dim] float32.
      rewards: [N] float32 (raw, unscaled).
      terminals: [N] bool, True on the last step of an episode that ended in a terminal state.
      timeouts: [N] bool, True on the last step of an episode cut by a time limit.
      goals: [N, goal_dim] float32 (e.g. Maze2D target (x, y)), or None.
      episode_starts: [E] int64, first row of each episode (running sum of the lengths).
      episode_lengths: [E] int64, each >= 1.
      metadata: free-form, JSON-friendly dict (env name, generator, ...).
      source: where the episodes came from (the file or folder read; "<memory>" otherwise).

    Build through `Episodes.from_flat` or `Episodes.from_episodes`, which validate.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    goals: np.ndarray | None
    episode_starts: np.ndarray
    episode_lengths: np.ndarray
    metadata: dict = dataclasses.field(default_factory=dict)
    source: str = "<memory>"

    # ----------------------------------------------------------------------------- construction
    @classmethod
    def from_flat(cls, observations: Any, actions: Any, rewards: Any, terminals: Any,
                  timeouts: Any, goals: Any = None, metadata: Mapping | None = None,
                  source: str = "<memory>") -> "Episodes":
        """Splits flat per-step arrays into episodes at `terminals | timeouts` and validates.

        observations: [N, obs_dim]; actions: [N, act_dim]; rewards, terminals, timeouts: [N]
        (or [N, 1]); goals: [N, goal_dim] or None. A trailing segment with neither flag set is kept
        as a final (unfinished) episode. Raises DatasetError naming `source` and the field for
        wrong ranks, unequal lengths, NaN/inf values, or no steps at all.
        """
        arrays = _validated_arrays(observations, actions, rewards, terminals, timeouts, goals,
                                   source)
        starts, lengths = _episode_bounds(arrays["terminals"], arrays["timeouts"])
        return cls(**arrays, episode_starts=starts, episode_lengths=lengths,
                   metadata=dict(metadata or {}), source=source)

    @classmethod
    def from_episodes(cls, episodes: Sequence[Mapping[str, Any]], metadata: Mapping | None = None,
                      source: str = "<memory>") -> "Episodes":
        """Packs a list of per-episode dicts (keys as returned by `episode(i)`) into one container.

        Boundaries are taken from the list, not from the flags, so an episode that ends with
        neither flag set stays separate from the next. `terminals`/`timeouts` default to False and
        `goals` must be present in all episodes or in none.
        """
        if len(episodes) == 0:
            raise _fail(source, "episodes", "no episodes given")
        has_goals = {("goals" in ep and ep["goals"] is not None) for ep in episodes}
        if len(has_goals) != 1:
            raise _fail(source, "goals", "present in some episodes but not in others")
        lengths = []
        for i, ep in enumerate(episodes):
            for key in ("observations", "actions", "rewards"):
                if key not in ep:
                    raise _fail(source, f"episode {i}/{key}", "missing")
            lengths.append(len(ep["rewards"]))
        if min(lengths) == 0:
            raise _fail(source, f"episode {lengths.index(0)}/rewards", "episode has no steps")

        def cat(key: str, dtype: Any) -> np.ndarray:
            parts = [np.asarray(ep[key], dtype) if key in ep else np.zeros(n, dtype)
                     for ep, n in zip(episodes, lengths)]
            try:
                return np.concatenate(parts, axis=0)
            except ValueError as e:
                raise _fail(source, key, f"episodes disagree in shape: {e}") from e

        arrays = _validated_arrays(
            cat("observations", np.float32), cat("actions", np.float32),
            cat("rewards", np.float32), cat("terminals", bool), cat("timeouts", bool),
            cat("goals", np.float32) if has_goals.pop() else None, source)
        lengths_arr = np.asarray(lengths, np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths_arr)[:-1]]).astype(np.int64)
        return cls(**arrays, episode_starts=starts, episode_lengths=lengths_arr,
                   metadata=dict(metadata or {}), source=source)

    # ------------------------------------------------------------------------------- properties
    @property
    def num_steps(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_lengths.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def goal_dim(self) -> int:
        return 0 if self.goals is None else int(self.goals.shape[1])

    # ---------------------------------------------------------------------------------- access
    def _check_index(self, i: int) -> int:
        if not -self.num_episodes <= i < self.num_episodes:
            raise IndexError(f"episode index {i} out of range for {self.num_episodes} episodes")
        return int(i) % self.num_episodes

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Arrays of episode `i`: observations [T, obs_dim], actions [T, act_dim], rewards,
        terminals, timeouts [T], and goals [T, goal_dim] when the dataset has goals."""
        i = self._check_index(i)
        sl = slice(int(self.episode_starts[i]), int(self.episode_starts[i] + self.episode_lengths[i]))
        out = {"observations": self.observations[sl], "actions": self.actions[sl],
               "rewards": self.rewards[sl], "terminals": self.terminals[sl],
               "timeouts": self.timeouts[sl]}
        if self.goals is not None:
            out["goals"] = self.goals[sl]
        return out

    def select(self, episode_indices: Sequence[int]) -> "Episodes":
        """A new container with the given episodes, in the given order, re-packed. Same metadata."""
        idx = [self._check_index(int(i)) for i in episode_indices]
        if not idx:
            raise ValueError("episode_indices: expected at least one episode, got none")
        rows = np.concatenate([np.arange(self.episode_starts[i],
                                         self.episode_starts[i] + self.episode_lengths[i])
                               for i in idx])
        lengths = self.episode_lengths[idx].astype(np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        return Episodes(
            observations=self.observations[rows], actions=self.actions[rows],
            rewards=self.rewards[rows], terminals=self.terminals[rows],
            timeouts=self.timeouts[rows],
            goals=None if self.goals is None else self.goals[rows],
            episode_starts=starts, episode_lengths=lengths, metadata=dict(self.metadata))

    @staticmethod
    def concatenate(episodes_list: Sequence["Episodes"]) -> "Episodes":
        """Episodes of all containers, in order (e.g. medium + expert = medium-expert).

        Dimensions must agree and goals must be present in all or none. The metadata of the first
        container is kept.
        """
        return concatenate_episodes(episodes_list)


def _validated_arrays(observations: Any, actions: Any, rewards: Any, terminals: Any,
                      timeouts: Any, goals: Any, source: str) -> dict[str, np.ndarray | None]:
    """Converts dtypes, checks ranks, equal step counts, finiteness and non-emptiness."""
    arrays: dict[str, np.ndarray | None] = {
        "observations": _as_array(observations, np.float32, source, "observations", 2),
        "actions": _as_array(actions, np.float32, source, "actions", 2),
        "rewards": _as_array(rewards, np.float32, source, "rewards", 1),
        "terminals": _as_array(terminals, bool, source, "terminals", 1),
        "timeouts": _as_array(timeouts, bool, source, "timeouts", 1),
        "goals": None if goals is None else _as_array(goals, np.float32, source, "goals", 2),
    }
    n = arrays["observations"].shape[0]
    if n == 0:
        raise _fail(source, "observations", "dataset has no steps")
    for name in ("observations", "actions", "goals"):
        if arrays[name] is not None and arrays[name].shape[1] == 0:
            raise _fail(source, name, f"has no dimensions (shape {arrays[name].shape})")
    for name, arr in arrays.items():
        if arr is not None and arr.shape[0] != n:
            raise _fail(source, name,
                        f"has {arr.shape[0]} steps but 'observations' has {n}")
    for name in ("observations", "actions", "rewards", "goals"):
        if arrays[name] is not None:
            _check_finite(arrays[name], source, name)
    return arrays


_HASHED_FIELDS = ("observations", "actions", "rewards", "terminals", "timeouts", "goals",
                  "episode_starts", "episode_lengths")


def arrays_sha256(episodes: Episodes) -> str:
    """The sha256 of a dataset's arrays as loaded (each field's name, dtype, shape and bytes).

    A file's own sha256 also covers its metadata (library versions, the generator's settings),
    so two files of the same arrays can differ in bytes; this hash tells them apart only by
    their data."""
    digest = hashlib.sha256()
    for name in _HASHED_FIELDS:
        value = getattr(episodes, name)
        if value is None:
            digest.update(f"{name}:none;".encode())
            continue
        value = np.ascontiguousarray(value)
        digest.update(f"{name}:{value.dtype.str}:{value.shape};".encode())
        digest.update(memoryview(value.reshape(-1).view(np.uint8)))
    return digest.hexdigest()


def concatenate_episodes(episodes_list: Sequence[Episodes]) -> Episodes:
    """Concatenates containers episode-wise; see `Episodes.concatenate`."""
    if len(episodes_list) == 0:
        raise ValueError("episodes_list: expected at least one Episodes, got none")
    first = episodes_list[0]
    for k, ep in enumerate(episodes_list[1:], start=1):
        for attr in ("obs_dim", "act_dim", "goal_dim"):
            if getattr(ep, attr) != getattr(first, attr):
                raise ValueError(f"episodes_list[{k}].{attr}={getattr(ep, attr)} differs from "
                                 f"episodes_list[0].{attr}={getattr(first, attr)}")
        if (ep.goals is None) != (first.goals is None):
            raise ValueError(f"episodes_list[{k}]: goals present in some containers only")
    lengths = np.concatenate([ep.episode_lengths for ep in episodes_list]).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)

    def cat(attr: str) -> np.ndarray:
        return np.concatenate([getattr(ep, attr) for ep in episodes_list], axis=0)

    return Episodes(observations=cat("observations"), actions=cat("actions"),
                    rewards=cat("rewards"), terminals=cat("terminals"), timeouts=cat("timeouts"),
                    goals=None if first.goals is None else cat("goals"),
                    episode_starts=starts, episode_lengths=lengths,
                    metadata=dict(first.metadata))


def split_by_episode(episodes: Episodes, val_fraction: float,
                     seed: int) -> tuple[Episodes, Episodes | None]:
    """Random split into (train, val) by whole episodes, so no window straddles both sets.

    val_fraction in [0, 1): the validation set gets round(val_fraction * E) episodes, at least one
    when val_fraction > 0. With val_fraction == 0 the result is (all episodes, None). Episodes keep
    their original order inside each set. Raises ValueError when no training episode would remain.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction: expected a value in [0, 1), got {val_fraction}")
    num = episodes.num_episodes
    if val_fraction == 0.0:
        return episodes, None
    num_val = max(1, int(round(val_fraction * num)))
    if num_val >= num:
        raise ValueError(f"val_fraction={val_fraction} leaves no training episode: the dataset has "
                         f"{num} episode(s) and {num_val} would go to validation")
    perm = np.random.default_rng(seed).permutation(num)
    val_idx = np.sort(perm[:num_val])
    train_idx = np.sort(perm[num_val:])
    return episodes.select(train_idx), episodes.select(val_idx)
