"""One-step transitions (o, a, r, o', done, goal) on the device, for the Q-learning baselines.

    table = make_transitions(data.train, data.normalizers, goal_source="hindsight")
    batch = sample_transitions(table, key, 256, horizon=64, radius=0.5)   # inside a jitted scan

Rows: every dataset step whose next observation is known (each episode's last step only when it
ended in a terminal state: its o' is unused, done = 1; a time-limit cut has no o' and is left
out). Observations are in model units (the data normaliser); actions stay in env units, since
the actor is a tanh-squashed Gaussian on the env's [-1, 1] box.

Goals (`goal_source`), as BC's:
  "none"      no goal: the dataset's reward and terminals (D4RL's protocol; for Maze2D the reward
              of reaching the env's fixed target, so the policy serves that target only);
  "dataset"   the dataset's per-step goal (Maze2D: the waypoint the controller pursued);
  "hindsight" the goal dims of an observation up to `horizon` steps later in the episode.
With a goal, the reward is Maze2D's sparse one for that goal, 1[||o'_goal_dims - g|| <= radius],
and reaching it ends the episode (done = 1): a goal-conditioned task whose value counts the
steps to the goal.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dstacks_jax.configs import ConfigError
from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.normalizers import DataNormalizers

GOAL_SOURCES = ("none", "dataset", "hindsight")


@flax.struct.dataclass
class TransitionTable:
    """Device arrays over all N dataset rows (R of them sampled).

    observations: [N, obs_dim] model units; actions: [N, act_dim] env units; rewards: [N] raw;
    terminals: [N] float 0/1; positions: [N, goal_dim] raw goal dims of each observation
    ([N, 0] without goals); goals: [N, goal_dim] raw dataset goals ([N, 0] unless "dataset");
    last_row: [N] int32 last row of each row's episode; rows: [R] int32 the rows with a next
    observation (row + 1, or the row itself when terminal).
    """

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    terminals: jax.Array
    positions: jax.Array
    goals: jax.Array
    last_row: jax.Array
    rows: jax.Array
    normalizers: DataNormalizers
    goal_source: str = flax.struct.field(pytree_node=False, default="none")

    @property
    def goal_dim(self) -> int:
        return 0 if self.goal_source == "none" else int(self.positions.shape[1])


class TransitionBatch(NamedTuple):
    """observations, next_observations: [B, obs_dim + goal_dim] (the normalised goal appended);
    actions: [B, act_dim]; rewards, dones: [B] (rewards raw, before any method transform)."""

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_observations: jax.Array
    dones: jax.Array


def make_transitions(episodes: Episodes, normalizers: DataNormalizers,
                     goal_source: str = "none") -> TransitionTable:
    """The transition table of `episodes` (see the module docstring)."""
    if goal_source not in GOAL_SOURCES:
        raise ConfigError(f"goal_source={goal_source!r} is not one of {list(GOAL_SOURCES)}")
    dims = tuple(normalizers.goal_obs_dims or ())
    if goal_source != "none" and not dims:
        raise ConfigError(f"goal_source={goal_source!r} needs goal dims (Maze2D's x, y) on the "
                          "normalizers; this dataset is return-conditioned: use 'none'")
    if goal_source == "dataset" and episodes.goals is None:
        raise ConfigError("goal_source='dataset' but the dataset has no goals; use 'hindsight'")
    n = episodes.num_steps
    ends = episodes.episode_starts + episodes.episode_lengths - 1
    last_row = np.repeat(ends, episodes.episode_lengths)
    is_last = np.zeros(n, bool)
    is_last[ends] = True
    terminals = np.asarray(episodes.terminals, bool)
    rows = np.flatnonzero(~is_last | terminals)
    if rows.size == 0:
        raise ConfigError("the dataset has no transition with a next observation (every episode "
                          "is a single time-limited step)")
    obs = np.asarray(normalizers.observations.normalize(episodes.observations), np.float32)
    positions = (episodes.observations[:, list(dims)] if goal_source != "none"
                 else np.zeros((n, 0), np.float32))
    goals = (episodes.goals if goal_source == "dataset" else np.zeros((n, 0), np.float32))
    return TransitionTable(
        observations=jnp.asarray(obs), actions=jnp.asarray(episodes.actions, jnp.float32),
        rewards=jnp.asarray(episodes.rewards, jnp.float32),
        terminals=jnp.asarray(terminals, jnp.float32),
        positions=jnp.asarray(positions, jnp.float32), goals=jnp.asarray(goals, jnp.float32),
        last_row=jnp.asarray(last_row, jnp.int32), rows=jnp.asarray(rows, jnp.int32),
        normalizers=normalizers, goal_source=goal_source)


def sample_transitions(table: TransitionTable, key: jax.Array, batch_size: int, *,
                       horizon: int = 64, radius: float = 0.5) -> TransitionBatch:
    """A uniform batch of transitions, goals relabelled per `table.goal_source` (traceable)."""
    row_key, offset_key = jax.random.split(key)
    rows = table.rows[jax.random.randint(row_key, (batch_size,), 0, table.rows.shape[0])]
    nxt = jnp.minimum(rows + 1, table.last_row[rows])
    obs, next_obs = table.observations[rows], table.observations[nxt]
    if table.goal_source == "none":
        return TransitionBatch(obs, table.actions[rows], table.rewards[rows], next_obs,
                               table.terminals[rows])
    if table.goal_source == "hindsight":
        offsets = jax.random.randint(offset_key, (batch_size,), 0, horizon)
        goal = table.positions[jnp.minimum(rows + offsets, table.last_row[rows])]
    else:
        goal = table.goals[rows]
    reached = jnp.linalg.norm(table.positions[nxt] - goal, axis=-1) <= radius
    reward = reached.astype(jnp.float32)
    g = table.normalizers.normalize_goal(goal)
    return TransitionBatch(jnp.concatenate([obs, g], -1), table.actions[rows], reward,
                           jnp.concatenate([next_obs, g], -1),
                           jnp.maximum(reward, table.terminals[rows]))


def policy_input(normalizers: DataNormalizers, goal_source: str, observation: jax.Array,
                 goal: jax.Array) -> jax.Array:
    """Evaluation-time input [obs_dim + goal_dim] of a raw observation and the env's goal."""
    obs = normalizers.observations.normalize(jnp.asarray(observation, jnp.float32))
    if goal_source == "none":
        return obs
    dims = normalizers.goal_obs_dims
    g = normalizers.normalize_goal(jnp.asarray(goal, jnp.float32)[:len(dims)])
    return jnp.concatenate([obs, g], -1)


def reward_transform(kind: str, episodes: Episodes):
    """r -> transformed reward, as the method papers do (`kind`):
    "none"; "return_range": r * 1000 / (max - min episode return) (IQL's locomotion);
    "minus_one": r - 1 (IQL's AntMaze: sparse goal rewards become -1 per step until the goal)."""
    if kind == "none":
        return lambda r: r
    if kind == "minus_one":
        return lambda r: r - 1.0
    if kind == "return_range":
        returns = np.add.reduceat(np.asarray(episodes.rewards, np.float64),
                                  episodes.episode_starts)
        spread = float(returns.max() - returns.min())
        scale = 1000.0 / spread if spread > 1e-8 else 1.0
        return lambda r: r * scale
    raise ConfigError(f"reward_transform={kind!r} is not one of "
                      "['none', 'return_range', 'minus_one']")
