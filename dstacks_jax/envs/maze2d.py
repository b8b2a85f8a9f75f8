"""Maze2D: D4RL's point-mass mazes (umaze / medium / large) in MJX or MuJoCo C.

Coordinates follow D4RL: row i of the layout string is x = i, column j is y = j, and
the observation is (x, y, vx, vy) = (qpos, qvel). The fixed goal is the 'G' cell; a
start is a uniformly chosen open cell (including the goal cell) plus U(-0.1, 0.1)
noise, with velocity N(0, 0.1^2). Each step clips the action to [-1, 1] and the
velocity to [-5, 5] (as D4RL), then takes one 0.01 s physics step.

Rewards: "sparse" = 1 if ||xy - goal|| <= 0.5 else 0 (D4RL's v1 tasks, whose
normalised scores use it); "dense" = exp(-||xy - goal||) (D4RL's -dense tasks: the env is
named "maze2d-<maze>-dense" and scored with their reference returns). Episodes never terminate;
evaluation stops at `episode_length` (300 / 600 / 800).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State

from dstacks_jax.envs.base import MujocoEnv

# D4RL's layouts: '#' wall, 'O' open, 'G' open goal cell.
MAZE_LAYOUTS: dict[str, tuple[str, ...]] = {
    "umaze": (
        "#####",
        "#GOO#",
        "###O#",
        "#OOO#",
        "#####",
    ),
    "medium": (
        "########",
        "#OO##OO#",
        "#OO#OOO#",
        "##OOO###",
        "#OO#OOO#",
        "#O#OO#O#",
        "#OOO#OG#",
        "########",
    ),
    "large": (
        "############",
        "#OOOO#OOOOO#",
        "#O##O#O#O#O#",
        "#OOOOOO#OOO#",
        "#O####O###O#",
        "#OO#O#OOOOO#",
        "##O#O#O#O###",
        "#OO#OOO#OGO#",
        "############",
    ),
}
EPISODE_LENGTHS = {"umaze": 300, "medium": 600, "large": 800}
REWARD_TYPES = ("sparse", "dense")
GOAL_RADIUS = 0.5
# D4RL puts the particle body at (1.2, 1.2) and wall (i, j) at (i + 1, j + 1): in qpos
# coordinates the wall of cell (i, j) is centred at (i, j) + WALL_OFFSET.
WALL_OFFSET = -0.2
VELOCITY_CLIP = 5.0
_ASSET = os.path.join(os.path.dirname(__file__), "assets", "maze2d_point_mass.xml")


def parse_layout(layout: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """layout rows -> (walls: [W, H] bool, open cells: [K, 2] int, goal cell: [2] int).

    Open cells are sorted (row, column) with the goal cell appended last, D4RL's order
    of start locations.
    """
    if len({len(r) for r in layout}) != 1:
        raise ValueError(f"layout rows must have equal length, got {[len(r) for r in layout]}")
    grid = np.array([list(r) for r in layout])
    unknown = set(np.unique(grid)) - {"#", "O", "G"}
    if unknown:
        raise ValueError(f"layout has unknown tiles {sorted(unknown)}; expected '#', 'O', 'G'")
    goals = np.argwhere(grid == "G")
    if len(goals) != 1:
        raise ValueError(f"layout must have exactly one 'G' cell, got {len(goals)}")
    open_cells = np.argwhere(grid == "O")  # argwhere is already row-major sorted
    return grid == "#", np.concatenate([open_cells, goals], axis=0), goals[0]


def maze_xml(walls: np.ndarray) -> str:
    """MJCF text for a wall grid walls: [W, H] bool."""
    with open(_ASSET) as f:
        template = f.read()
    geoms = "\n".join(
        f'    <geom name="wall_{i}_{j}" type="box" pos="{i + WALL_OFFSET:g} {j + WALL_OFFSET:g} 0"'
        f' size="0.5 0.5 0.2" rgba="0.7 0.5 0.3 1"/>'
        for i, j in np.argwhere(walls)
    )
    return template.replace("<!-- WALLS -->", geoms)


def maze_reward(xy: jax.Array, goal: jax.Array, reward_type: str) -> jax.Array:
    """xy, goal: [2] -> scalar reward."""
    dist = jnp.sqrt(jnp.sum(jnp.square(xy - goal)))
    if reward_type == "sparse":
        return (dist <= GOAL_RADIUS).astype(jnp.float32)
    return jnp.exp(-dist)


def goal_reaching(xy: np.ndarray, goals: np.ndarray, lengths: np.ndarray,
                  radius: float = GOAL_RADIUS) -> dict:
    """Arrival and detour statistics of Maze2D rollouts (host-side, for eval.json).

    xy: [N, T, 2] positions, goals: [N, 2], lengths: [N] valid steps per episode. An episode
    arrives at its first step within `radius` of the goal (the sparse reward's radius); it
    *leaves* if a later step of the episode is outside the radius again: the detour of the paper's
    appendix, where a plan from the goal to the goal wanders off. Fractions are None when no
    episode (for left_fraction: no arrived episode) counts.
    """
    xy, goals = np.asarray(xy, np.float64), np.asarray(goals, np.float64)
    lengths = np.asarray(lengths)
    steps = np.arange(xy.shape[1])[None, :]
    valid = steps < lengths[:, None]
    inside = (np.linalg.norm(xy - goals[:, None, :], axis=-1) <= radius) & valid
    arrived = inside.any(axis=1)
    first = np.where(arrived, np.argmax(inside, axis=1), -1)
    left = arrived & (valid & ~inside & (steps > first[:, None])).any(axis=1)
    count = len(arrived)
    return {
        "radius": float(radius),
        "arrived_fraction": float(arrived.mean()) if count else None,
        "left_fraction": float(left[arrived].mean()) if arrived.any() else None,
        "first_arrival_step_mean": float(first[arrived].mean()) if arrived.any() else None,
        "first_arrival_step": [int(f) if a else None for f, a in zip(first, arrived)],
        "left_after_arrival": [bool(v) for v in left],
        "steps_in_goal": [int(v) for v in inside.sum(axis=1)],
    }


class Maze2D(MujocoEnv):
    """One Maze2D task. maze: "umaze" | "medium" | "large"."""

    goal_size = 2
    obs_layout = (2, 2)

    def __init__(self, maze: str = "umaze", *, reward: str = "sparse", multi_goal: bool = False,
                 physics: str = "mjx"):
        if maze not in MAZE_LAYOUTS:
            raise ValueError(f"maze must be one of {sorted(MAZE_LAYOUTS)}, got {maze!r}")
        if reward not in REWARD_TYPES:
            raise ValueError(f"reward must be one of {REWARD_TYPES}, got {reward!r}")
        self.maze = maze
        # The name selects the D4RL reference returns of the normalised score: a dense maze is
        # scored against D4RL's "-dense" task, not the sparse one.
        self.name = f"maze2d-{maze}" + ("-dense" if reward == "dense" else "")
        self.episode_length = EPISODE_LENGTHS[maze]
        self.reward_type = reward
        self.multi_goal = bool(multi_goal)
        self.walls, cells, goal = parse_layout(MAZE_LAYOUTS[maze])
        self.start_cells = jnp.asarray(cells, jnp.float32)  # [K, 2]
        self.fixed_goal = jnp.asarray(goal, jnp.float32)  # [2]
        mj_model = mujoco.MjModel.from_xml_string(maze_xml(self.walls))
        super().__init__(mj_model, n_frames=1, physics=physics, qvel_clip=VELOCITY_CLIP)

    def _random_cell(self, key: jax.Array) -> jax.Array:
        """A uniformly drawn start cell plus U(-0.1, 0.1) noise: [2]."""
        k_idx, k_noise = jax.random.split(key)
        idx = jax.random.randint(k_idx, (), 0, self.start_cells.shape[0])
        return self.start_cells[idx] + jax.random.uniform(k_noise, (2,), minval=-0.1, maxval=0.1)

    def reset(self, rng: jax.Array) -> State:
        k_pos, k_vel, k_goal = jax.random.split(rng, 3)
        qpos = self._random_cell(k_pos)
        qvel = 0.1 * jax.random.normal(k_vel, (2,))
        goal = self._random_cell(k_goal) if self.multi_goal else self.fixed_goal
        return self.reset_to(qpos, qvel, goal)

    def reset_to(self, qpos: jax.Array, qvel: jax.Array, goal: jax.Array | None = None) -> State:
        goal = self.fixed_goal if goal is None else jnp.asarray(goal, jnp.float32)
        ps = self.physics.init(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))
        obs = jnp.concatenate([ps.qpos, ps.qvel])
        return self._state(ps, obs, goal, {"distance": self._distance(obs, goal)})

    @staticmethod
    def _distance(obs: jax.Array, goal: jax.Array) -> jax.Array:
        return jnp.sqrt(jnp.sum(jnp.square(obs[:2] - goal)))

    def step(self, state: State, action: jax.Array) -> State:
        """action: [2] force in [-1, 1] (clipped)."""
        ps = self.physics.step(state.pipeline_state, jnp.clip(action, -1.0, 1.0))
        obs = jnp.concatenate([ps.qpos, ps.qvel])
        goal = state.info["goal"]
        reward = maze_reward(obs[:2], goal, self.reward_type)
        metrics = {"distance": self._distance(obs, goal)}
        return state.replace(pipeline_state=ps, obs=obs, reward=reward,
                             done=jnp.zeros((), jnp.float32),
                             metrics={**state.metrics, **metrics})
