"""Factory, POMDP occlusion, action transforms and D4RL normalised scores."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.envs import ENV_NAMES, make, normalized_score
from dstacks_jax.envs.scores import REFERENCE_RETURNS, canonical_env_name
from dstacks_jax.envs.wrappers import ActionTransform, ObservationOcclusion, occluded_indices


def test_make_builds_every_env_with_the_contract_attributes():
    expected = {"hopper": (11, 3, 0, 1000), "walker2d": (17, 6, 0, 1000),
                "halfcheetah": (17, 6, 0, 1000), "maze2d-umaze": (4, 2, 2, 300),
                "maze2d-medium": (4, 2, 2, 600), "maze2d-large": (4, 2, 2, 800)}
    assert set(ENV_NAMES) == set(expected)
    for name, (obs, act, goal, length) in expected.items():
        env = make(name, physics="cpu")
        assert (env.observation_size, env.action_size, env.goal_size,
                env.episode_length) == (obs, act, goal, length), name
        state = env.reset(jax.random.PRNGKey(0))
        assert state.obs.shape == (obs,) and state.info["goal"].shape == (goal,)


def test_make_rejects_unknown_names_and_options():
    with pytest.raises(ValueError, match="known:.*hopper.*maze2d-umaze"):
        make("ant")
    with pytest.raises(ValueError, match=r"unknown option.*\['colour'\].*known"):
        make("hopper", colour="red")
    with pytest.raises(ValueError, match="multi_goal"):  # maze-only option on locomotion
        make("hopper", multi_goal=True)
    with pytest.raises(ValueError, match="pomdp"):
        make("hopper", pomdp="last3_velocity")
    with pytest.raises(ValueError, match="action_transform"):
        make("maze2d-umaze", action_transform="shear")
    with pytest.raises(ValueError, match="2-D action"):
        make("hopper", action_transform="rotate30")
    with pytest.raises(ValueError, match="physics"):
        make("hopper", physics="gpu")


@pytest.mark.parametrize("name,preset,hidden", [
    ("hopper", "last2_velocity", (9, 10)),
    ("hopper", "first2_velocity", (5, 6)),
    ("hopper", "middle2_velocity", (7, 8)),
    ("hopper", "first2_position", (0, 1)),
    ("walker2d", "last2_velocity", (15, 16)),
    ("halfcheetah", "last2_velocity", (15, 16)),
    ("halfcheetah", "first2_velocity", (8, 9)),
    ("maze2d-umaze", "last2_velocity", (2, 3)),
])
def test_occlusion_picks_the_right_indices(name, preset, hidden):
    env = make(name, pomdp=preset, physics="cpu")
    full_dim = sum(env.obs_layout)
    assert env.occluded == hidden
    assert env.observation_size == full_dim - 2
    state = env.reset(jax.random.PRNGKey(3))
    full = np.asarray(state.info["full_obs"])
    keep = [i for i in range(full_dim) if i not in hidden]
    np.testing.assert_array_equal(np.asarray(state.obs), full[keep])
    # Stepping goes through the unoccluded env: same physics as without the wrapper.
    base = make(name, physics="cpu")
    action = 0.3 * jnp.ones(env.action_size)
    s1 = env.step(state, action)
    s0 = base.step(base.reset(jax.random.PRNGKey(3)), action)
    np.testing.assert_allclose(np.asarray(s1.obs), np.asarray(s0.obs)[keep], atol=1e-6)
    assert float(s1.reward) == pytest.approx(float(s0.reward), abs=1e-6)


def test_custom_occlusion_indices_and_errors():
    env = make("hopper", pomdp=(0, 4, 10), physics="cpu")
    assert env.occluded == (0, 4, 10) and env.observation_size == 8
    with pytest.raises(ValueError, match="distinct"):
        ObservationOcclusion(make("hopper", physics="cpu"), (11,))
    assert occluded_indices("middle2_velocity", (8, 9)) == (11, 12)


def test_reflected_and_rotated_actions():
    a = jnp.array([0.6, 0.3])
    reflect = make("maze2d-umaze", action_transform="reflect_x", physics="cpu")
    rotate = make("maze2d-umaze", action_transform="rotate30", physics="cpu")
    np.testing.assert_allclose(np.asarray(reflect.transform_action(a)), [0.6, -0.3], atol=1e-7)
    c, s = math.cos(math.pi / 6), math.sin(math.pi / 6)
    np.testing.assert_allclose(np.asarray(rotate.transform_action(a)),
                               [0.6 * c - 0.3 * s, 0.6 * s + 0.3 * c], atol=1e-6)
    # Counter-clockwise: +x turns towards +y by 30 degrees.
    ex = np.asarray(rotate.transform_action(jnp.array([1.0, 0.0])))
    assert math.degrees(math.atan2(ex[1], ex[0])) == pytest.approx(30.0, abs=1e-4)
    # The wrapped env moves the ball exactly as the plain env under the transformed force.
    base = make("maze2d-umaze", physics="cpu")
    start = (jnp.array([3.0, 2.0]), jnp.zeros(2))
    for env in (reflect, rotate):
        moved = env.step(env.reset_to(*start), a)
        want = base.step(base.reset_to(*start), env.transform_action(a))
        np.testing.assert_allclose(np.asarray(moved.obs), np.asarray(want.obs), atol=1e-7)
    plain = base.step(base.reset_to(*start), a)
    assert not np.allclose(np.asarray(plain.obs), np.asarray(reflect.step(
        reflect.reset_to(*start), a).obs))
    assert isinstance(reflect, ActionTransform) and reflect.episode_length == 300


def test_normalized_score_reference_returns_map_to_0_and_100():
    for name, (low, high) in REFERENCE_RETURNS.items():
        assert normalized_score(name, low) == pytest.approx(0.0, abs=1e-9)
        assert normalized_score(name, high) == pytest.approx(100.0, abs=1e-9)
    np.testing.assert_allclose(normalized_score("hopper-medium-v2", np.array([-20.272305, 3234.3])),
                               [0.0, 100.0], atol=1e-9)
    jax_scores = normalized_score("maze2d-umaze-v1", jnp.array([23.85, 161.86]))
    np.testing.assert_allclose(np.asarray(jax_scores), [0.0, 100.0], atol=1e-3)
    mid = (3234.3 - 20.272305) / 2
    assert normalized_score("hopper-medium-expert-v2", mid) == pytest.approx(50.0)


def test_canonical_env_names_and_errors():
    assert canonical_env_name("halfcheetah-medium-replay-v2") == "halfcheetah"
    assert canonical_env_name("walker2d-expert-v2") == "walker2d"
    assert canonical_env_name("maze2d-large-v1") == "maze2d-large"
    assert canonical_env_name("Hopper-v5") == "hopper"
    assert canonical_env_name("maze2d-umaze-dense-v1") == "maze2d-umaze-dense"
    with pytest.raises(ValueError, match="known"):
        normalized_score("ant-medium-v2", 1.0)


@pytest.mark.parametrize("maze, low, high", [
    ("umaze", 68.537689, 193.66285642381482),
    ("medium", 44.264742, 297.4552547777125),
    ("large", 30.569041, 303.4857382709002)])
def test_dense_maze_is_scored_with_the_dense_references(maze, low, high):
    """D4RL's -dense tasks have their own (random, expert) returns: a dense env must not be
    scored against the sparse task's."""
    dense = make(f"maze2d-{maze}", reward="dense", physics="cpu")
    sparse = make(f"maze2d-{maze}", physics="cpu")
    assert dense.name == f"maze2d-{maze}-dense" and sparse.name == f"maze2d-{maze}"
    # Through the wrappers too (the compositional variants wrap the dense maze).
    wrapped = make(f"maze2d-{maze}", reward="dense", action_transform="rotate30",
                   multi_goal=True, physics="cpu")
    assert wrapped.name == dense.name
    returns = np.array([low, high, (low + high) / 2])
    np.testing.assert_allclose(normalized_score(dense.name, returns), [0.0, 100.0, 50.0],
                               atol=1e-9)
    sparse_low, sparse_high = REFERENCE_RETURNS[f"maze2d-{maze}"]
    assert (sparse_low, sparse_high) != (low, high)
    assert normalized_score(sparse.name, low) != pytest.approx(0.0)


def test_evaluation_of_a_dense_maze_reports_dense_scores():
    from dstacks_jax.envs import Policy, evaluate

    still = Policy(init=lambda obs, goal, key: (), act=lambda s, obs, goal, key, r: (jnp.zeros(2), s))
    env = make("maze2d-umaze", reward="dense")
    result = evaluate(still, env, 2, jax.random.PRNGKey(0), max_steps=5, backend="cpu")
    low, high = 68.537689, 193.66285642381482
    assert np.all(result.returns > 0)  # exp(-distance) every step
    np.testing.assert_allclose(result.scores, 100 * (result.returns - low) / (high - low),
                               rtol=1e-6)
