"""Scripted Maze2D datasets after D4RL's recipe, batched: vmap over envs, lax.scan over time.

Each parallel env is one continuous stream, as D4RL's single 1M-step trajectory: a waypoint
controller drives the ball to a goal (a uniform open cell plus U(-0.1, 0.1) noise); on arrival,
or after `max_segment_steps`, a new goal is drawn and the stream goes on from where the ball is.

Controller (facts from D4RL's `WaypointController`, our own code): a shortest path of maze cells
from the ball's cell to the goal's cell; the ball is steered to the next cell on it by
    action = clip(p_gain * (waypoint - xy) + d_gain * velocity, -1, 1)
and moves on to the following cell once within `solve_thresh` of the waypoint; intermediate
waypoints are cell - U(0, 0.2)^2 (towards the free centre of D4RL's shifted cells), the last is
the goal cell's centre. A goal is reached within `solve_thresh` of that centre. Gaussian noise
(std 0.5) is added to the action, which is clipped again. Path planning is jittable: an all-pairs
next-cell table [K, K] from BFS on the cell grid is indexed in the scan.

Recorded per step (D4RL's maze2d files): observations (x, y, vx, vy) before the action, actions,
rewards w.r.t. the fixed evaluation goal 'G' (sparse: dist <= 0.5, of observations[t] as in
D4RL's files unless `reward_of_next_obs`), terminals all False, timeouts True where a goal was
reached or a segment timed out (D4RL uses timeouts to split its one trajectory at reached goals),
and infos/goal, the goal the controller pursued.

Deliberate differences from D4RL's script: it keeps recording a stale observation on the step
after a goal is reached (its `s` is not advanced there); we record the true state. Its waypoint
test also requires a per-step displacement < 0.1, which always holds (|v| <= ~5.3 gives <= ~0.055).
A segment here is at most `max_segment_steps` steps (D4RL: one more).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import math
import platform
from collections import deque
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.hdf5 import write_d4rl_hdf5_atomic
from dstacks_jax.datagen.maze2d_settings import Maze2DGenConfig, as_maze2d_config
from dstacks_jax.envs import make
from dstacks_jax.envs.maze2d import MAZE_LAYOUTS, maze_reward, parse_layout

Progress = Callable[[int, int], None]  # (steps done, total steps) -> None
_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))  # fixed order: deterministic tie-breaking
_VERSIONED = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "h5py")


# ------------------------------------------------------------------------------- path planning
class MazeTables(NamedTuple):
    """Static planning tables of one maze (K open cells, 'G' included).

    cells: [K, 2] float32 cell centres (row = x, column = y, D4RL's coordinates).
    next_cell: [K, K] int32, next_cell[c, t] = the neighbour of c on a shortest path to t
      (t itself when c == t).
    distance: [K, K] int32 path lengths in cells.
    """

    cells: jax.Array
    next_cell: jax.Array
    distance: jax.Array


def shortest_path_tables(walls: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """BFS from every cell. walls: [W, H] bool, cells: [K, 2] int -> (distance, next_cell) [K, K].

    Raises ValueError if some open cell cannot reach another.
    """
    index = {tuple(int(v) for v in c): k for k, c in enumerate(cells)}
    num = len(cells)
    distance = np.full((num, num), -1, np.int64)
    for t, target in enumerate(cells):
        distance[t, t] = 0
        queue = deque([tuple(int(v) for v in target)])
        while queue:
            cur = queue.popleft()
            for di, dj in _NEIGHBOURS:
                nxt = (cur[0] + di, cur[1] + dj)
                if nxt in index and distance[index[nxt], t] < 0:
                    distance[index[nxt], t] = distance[index[cur], t] + 1
                    queue.append(nxt)
    if (distance < 0).any():
        c, t = np.argwhere(distance < 0)[0]
        raise ValueError(f"walls: open cell {tuple(cells[c])} cannot reach {tuple(cells[t])}")
    next_cell = np.arange(num)[None, :].repeat(num, axis=0)  # next_cell[t, t] = t
    for c, cell in enumerate(cells):
        for t in range(num):
            if c == t:
                continue
            for di, dj in _NEIGHBOURS:
                n = index.get((int(cell[0]) + di, int(cell[1]) + dj))
                if n is not None and distance[n, t] == distance[c, t] - 1:
                    next_cell[c, t] = n
                    break
    return distance, next_cell


def maze_tables(maze: str) -> MazeTables:
    """Planning tables of D4RL's layout `maze` ('umaze' | 'medium' | 'large')."""
    walls, cells, _ = parse_layout(MAZE_LAYOUTS[maze])
    distance, next_cell = shortest_path_tables(walls, cells)
    return MazeTables(cells=jnp.asarray(cells, jnp.float32),
                      next_cell=jnp.asarray(next_cell, jnp.int32),
                      distance=jnp.asarray(distance, jnp.int32))


def nearest_cell(tables: MazeTables, xy: jax.Array) -> jax.Array:
    """Index of the open cell whose centre is nearest to xy: [2] -> [] int32.

    Equals D4RL's round(xy) except next to a wall, where rounding may name the wall cell (the
    cells are shifted by 0.2 against the walls) and we take the open neighbour instead.
    """
    return jnp.argmin(jnp.sum(jnp.square(tables.cells - xy[None, :]), axis=-1)).astype(jnp.int32)


# ------------------------------------------------------------------------------------ controller
class ControllerState(NamedTuple):
    """Per-env controller state (unbatched shapes).

    goal: [2] the pursued goal (cell + noise), recorded as infos/goal.
    target_cell: [] int32 index of the goal's cell.
    waypoint: [2] the point currently steered to.
    waypoint_cell: [] int32 index of the waypoint's cell.
    segment_step: [] int32 steps since the goal was drawn.
    """

    goal: jax.Array
    target_cell: jax.Array
    waypoint: jax.Array
    waypoint_cell: jax.Array
    segment_step: jax.Array


def _waypoint(tables: MazeTables, cfg: Maze2DGenConfig, cell: jax.Array, target_cell: jax.Array,
              key: jax.Array) -> jax.Array:
    """Waypoint position of `cell`: jittered unless it is the target cell. -> [2]."""
    jitter = cfg.waypoint_noise * jax.random.uniform(key, (2,))
    return tables.cells[cell] - jnp.where(cell == target_cell, 0.0, 1.0) * jitter


def new_goal(tables: MazeTables, cfg: Maze2DGenConfig, key: jax.Array,
             xy: jax.Array) -> ControllerState:
    """Draws a goal and plans from the ball's position xy: [2]."""
    k_cell, k_noise, k_wp = jax.random.split(key, 3)
    target = jax.random.randint(k_cell, (), 0, tables.cells.shape[0]).astype(jnp.int32)
    goal = tables.cells[target] + jax.random.uniform(
        k_noise, (2,), minval=-cfg.goal_noise, maxval=cfg.goal_noise)
    first = tables.next_cell[nearest_cell(tables, xy), target]
    return ControllerState(goal=goal, target_cell=target,
                           waypoint=_waypoint(tables, cfg, first, target, k_wp),
                           waypoint_cell=first, segment_step=jnp.zeros((), jnp.int32))


def controller_step(tables: MazeTables, cfg: Maze2DGenConfig, ctrl: ControllerState,
                    obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array, ControllerState]:
    """One noiseless PD action. obs: [4] (x, y, vx, vy).

    Returns (action [2] in [-1, 1], reached [] bool: the goal's centre is within solve_thresh,
    controller state with the waypoint advanced if it was reached).
    """
    xy, vel = obs[:2], obs[2:4]
    centre = tables.cells[ctrl.target_cell]
    reached = jnp.linalg.norm(xy - centre) < cfg.solve_thresh
    aim = jnp.where(reached, centre, ctrl.waypoint)
    action = jnp.clip(cfg.p_gain * (aim - xy) + cfg.d_gain * vel, -1.0, 1.0)
    advance = (~reached) & (jnp.linalg.norm(xy - ctrl.waypoint) < cfg.solve_thresh)
    nxt = tables.next_cell[ctrl.waypoint_cell, ctrl.target_cell]
    ctrl = ctrl._replace(
        waypoint_cell=jnp.where(advance, nxt, ctrl.waypoint_cell),
        waypoint=jnp.where(advance, _waypoint(tables, cfg, nxt, ctrl.target_cell, key),
                           ctrl.waypoint))
    return action, reached, ctrl


# ------------------------------------------------------------------------------------- rollouts
class StepRecord(NamedTuple):
    """What one env records per step: observation [4], action [2], reward [], goal [2],
    reached [] bool (segment ended at its goal), timed_out [] bool (segment hit its length)."""

    observation: jax.Array
    action: jax.Array
    reward: jax.Array
    goal: jax.Array
    reached: jax.Array
    timed_out: jax.Array


def _segment_limit(cfg: Maze2DGenConfig, env) -> int:
    return cfg.max_segment_steps or int(env.episode_length)


def make_maze2d_rollout(cfg: Maze2DGenConfig, env=None, tables: MazeTables | None = None):
    """Factory of the two pure, vmapped functions of a batched generator.

    Returns (init, run_chunk):
      init(env_keys: [N] keys) -> carry (env states and controller states, batched over N).
      run_chunk(carry, env_keys, start_step: [] int32, length: int) -> (carry, StepRecord with
        leaves [length, N, ...]); `length` is static (one compile per distinct length).
    Env i's reset uses split(env_keys[i])[0]; its step t uses fold_in(split(env_keys[i])[1], t)
    with the global step t, so a stream does not depend on how it is cut into chunks.
    """
    env = make(cfg.env_name, physics=cfg.physics) if env is None else env
    tables = maze_tables(cfg.maze) if tables is None else tables
    fixed_goal = jnp.asarray(env.fixed_goal, jnp.float32)
    limit = _segment_limit(cfg, env)

    def init_one(env_key):
        k_reset, k_goal = jax.random.split(jax.random.split(env_key)[0])
        state = env.reset(k_reset)
        return state, new_goal(tables, cfg, k_goal, state.obs[:2])

    def step_one(carry, env_key, t):
        state, ctrl = carry
        step_key = jax.random.fold_in(jax.random.split(env_key)[1], t)
        k_noise, k_wp, k_goal = jax.random.split(step_key, 3)
        obs = state.obs
        action, reached, ctrl = controller_step(tables, cfg, ctrl, obs, k_wp)
        action = jnp.clip(action + cfg.action_noise * jax.random.normal(k_noise, (2,)), -1.0, 1.0)
        timed_out = (~reached) & (ctrl.segment_step + 1 >= limit)
        state = env.step(state, action)
        scored = state.obs if cfg.reward_of_next_obs else obs
        record = StepRecord(observation=obs, action=action,
                            reward=maze_reward(scored[:2], fixed_goal, cfg.reward_type),
                            goal=ctrl.goal, reached=reached, timed_out=timed_out)
        fresh = new_goal(tables, cfg, k_goal, state.obs[:2])
        ended = reached | timed_out
        ctrl = jax.tree.map(lambda new, old: jnp.where(ended, new, old), fresh,
                            ctrl._replace(segment_step=ctrl.segment_step + 1))
        return (state, ctrl), record

    step_batch = jax.vmap(step_one, in_axes=(0, 0, None))

    @jax.jit
    def init(env_keys):
        return jax.vmap(init_one)(env_keys)

    def run_chunk(carry, env_keys, start_step, length: int):
        def body(c, t):
            return step_batch(c, env_keys, t)
        return jax.lax.scan(body, carry, start_step + jnp.arange(length, dtype=jnp.int32))

    return init, jax.jit(run_chunk, static_argnames="length")


# ----------------------------------------------------------------------------------- generation
@functools.lru_cache(maxsize=8)
def _compiled_rollout(cfg: Maze2DGenConfig):
    """(env, init, run_chunk) per config, the fields that do not change the traced program
    (num_steps, seed, chunk_steps) normalised away by the caller. Cached because compiling an
    MJX rollout takes 20-40 s on a small CPU (MuJoCo C: ~5 s), and the registry or a test may
    generate several datasets with one config in one process; jit's own cache is keyed on the
    function object, which each call of the factory makes anew."""
    env = make(cfg.env_name, physics=cfg.physics)
    return (env,) + make_maze2d_rollout(cfg, env)


def _library_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "absent"
    try:
        versions["dstacks_jax"] = importlib.metadata.version("dstacks_jax")
    except importlib.metadata.PackageNotFoundError:
        versions["dstacks_jax"] = "unknown"
    return versions


def _flatten_streams(records: dict[str, np.ndarray], num_steps: int) -> dict[str, np.ndarray]:
    """[T, N, ...] per-env streams -> [N * T, ...] env after env, cut to num_steps rows.

    The last row of each stream (and of the cut dataset) gets a timeout: the budget truncated it.
    """
    flat = {k: np.swapaxes(v, 0, 1).reshape((-1,) + v.shape[2:])[:num_steps]
            for k, v in records.items()}
    steps_per_env = records["reward"].shape[0]
    cut = np.zeros(num_steps, bool)
    cut[steps_per_env - 1::steps_per_env] = True
    cut[-1] = True
    flat["cut"] = cut
    return flat


def generate_maze2d(config: Maze2DGenConfig | Mapping | Any,
                    progress: Progress | None = None) -> Episodes:
    """Generates a Maze2D dataset; config: Maze2DGenConfig, ConfigDict or dict.

    Runs ceil(num_steps / num_envs) steps per env in chunks of `chunk_steps` (one compiled scan,
    reused), calls progress(steps_done, num_steps) after each chunk, and returns `num_steps`
    steps: env 0's stream, then env 1's, ... Metadata: generator config, seed, library versions,
    goal statistics (goals_reached_fraction = reached / (reached + timed out)).
    """
    cfg = as_maze2d_config(config)
    env, init, run_chunk = _compiled_rollout(
        dataclasses.replace(cfg, num_steps=1, seed=0, chunk_steps=1))
    per_env = math.ceil(cfg.num_steps / cfg.num_envs)
    length = min(cfg.chunk_steps, per_env)
    num_chunks = math.ceil(per_env / length)
    root = jax.random.PRNGKey(cfg.seed)
    env_keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.arange(cfg.num_envs))
    carry = init(env_keys)
    parts: list[StepRecord] = []
    for c in range(num_chunks):
        carry, rec = run_chunk(carry, env_keys, jnp.int32(c * length), length=length)
        parts.append(jax.tree.map(np.asarray, rec))
        if progress is not None:
            progress(min((c + 1) * length * cfg.num_envs, cfg.num_steps), cfg.num_steps)
    records = {k: np.concatenate([getattr(p, k) for p in parts])[:per_env]
               for k in StepRecord._fields}
    flat = _flatten_streams(records, cfg.num_steps)
    timeouts = flat["reached"] | flat["timed_out"] | flat["cut"]
    reached, timed = int(flat["reached"].sum()), int(flat["timed_out"].sum())
    metadata = {
        "env_name": cfg.env_name,
        "generator": "dstacks_jax.datagen.maze2d (D4RL waypoint-controller recipe)",
        "generator_config": cfg.to_dict(),
        "seed": cfg.seed,
        "physics": cfg.physics,
        "library_versions": _library_versions(),
        "num_goals_reached": reached,
        "num_segments_timed_out": timed,
        "num_streams_cut": int(flat["cut"].sum()),
        "goals_reached_fraction": reached / max(reached + timed, 1),
        "segment_limit": _segment_limit(cfg, env),
        "reward_type": cfg.reward_type,
        "terminals_note": "all False: maze2d never terminates; timeouts end segments",
    }
    return Episodes.from_flat(flat["observation"], flat["action"], flat["reward"],
                              np.zeros(cfg.num_steps, bool), timeouts, goals=flat["goal"],
                              metadata=metadata, source=f"generate_maze2d({cfg.env_name})")


def write_maze2d(config: Maze2DGenConfig | Mapping | Any, path: str,
                 progress: Progress | None = None) -> Episodes:
    """Generates (see generate_maze2d) and writes a D4RL-layout HDF5 file at `path` (atomically:
    a crash leaves no partial file there)."""
    episodes = generate_maze2d(config, progress=progress)
    write_d4rl_hdf5_atomic(path, episodes)
    return episodes
