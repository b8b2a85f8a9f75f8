"""The baseline methods' key mechanisms: IQL's expectile loss, CQL's logsumexp penalty, the
Decision Transformer's causal mask and return-to-go conditioning, hindsight transitions."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from dstacks_jax.baselines import get_method
from dstacks_jax.baselines.cql import cql_penalty
from dstacks_jax.baselines.dt import DecisionTransformerNet, dt_policy, returns_to_go
from dstacks_jax.baselines.iql import advantage_weights, expectile_loss
from dstacks_jax.baselines.method import MethodData
from dstacks_jax.baselines.networks import QEnsemble
from dstacks_jax.baselines.transitions import make_transitions, sample_transitions
from dstacks_jax.configs import ConfigError
from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.normalizers import fit_data_normalizers
from dstacks_jax.testing import synthetic_episodes


# ----------------------------------------------------------------------------------------- IQL

def test_expectile_loss_is_asymmetric_and_half_mse_at_one_half():
    diff = jnp.array([-2.0, -0.5, 0.0, 0.5, 2.0])
    np.testing.assert_allclose(expectile_loss(diff, 0.5), 0.5 * np.square(diff), rtol=1e-6)
    np.testing.assert_allclose(expectile_loss(diff, 0.7),
                               np.where(diff < 0, 0.3, 0.7) * np.square(diff), rtol=1e-6)
    assert float(expectile_loss(jnp.array(1.0), 0.9)) == pytest.approx(9 * float(
        expectile_loss(jnp.array(-1.0), 0.9)))


def test_expectile_loss_minimiser_is_the_upper_expectile():
    x = np.random.default_rng(0).normal(size=2000)

    def expectile(tau):  # root of sum |tau - 1(x < v)| (x - v) = 0, by bisection
        lo, hi = x.min(), x.max()
        for _ in range(100):
            v = 0.5 * (lo + hi)
            g = np.sum(np.where(x < v, 1 - tau, tau) * (x - v))
            lo, hi = (v, hi) if g > 0 else (lo, v)
        return v

    grad = jax.grad(lambda v, tau: jnp.mean(expectile_loss(jnp.asarray(x) - v, tau)))
    for tau in (0.5, 0.7, 0.9):
        v = expectile(tau)
        assert abs(float(grad(jnp.float32(v), tau))) < 1e-3, tau
    assert expectile(0.5) == pytest.approx(x.mean(), abs=1e-6)
    assert x.mean() < expectile(0.7) < expectile(0.9) < x.max()
    # The gradient of the mean-squared error (tau = 0.5) at the 0.7-expectile is not zero.
    assert abs(float(grad(jnp.float32(expectile(0.7)), 0.5))) > 0.05


def test_advantage_weights_clip_and_carry_no_gradient():
    adv = jnp.array([-1.0, 0.0, 1.0, 10.0])
    w = advantage_weights(adv, 3.0, 100.0)
    np.testing.assert_allclose(w, [np.exp(-3.0), 1.0, np.exp(3.0), 100.0], rtol=1e-5)
    assert float(jax.grad(lambda a: jnp.sum(advantage_weights(a, 3.0, 100.0)))(adv).sum()) == 0


# ----------------------------------------------------------------------------------------- CQL

def test_cql_penalty_equals_the_closed_form():
    # One Q network, two states, one sample of each kind; act_dim 2: log q_uniform = 2 log 0.5.
    q_rand = jnp.array([[[1.0], [0.0]]])
    q_cur, logp_cur = jnp.array([[[2.0], [1.0]]]), jnp.array([[0.0], [-1.0]])
    q_next, logp_next = jnp.array([[[0.0], [3.0]]]), jnp.array([[-1.0], [0.5]])
    q_data = jnp.array([[0.5, 1.5]])
    got = cql_penalty(q_rand, q_cur, logp_cur, q_next, logp_next, q_data, act_dim=2)
    lse0 = np.log(np.exp(1.0 + 2 * np.log(2)) + np.exp(0.0 + 1.0) + np.exp(2.0 - 0.0))
    lse1 = np.log(np.exp(0.0 + 2 * np.log(2)) + np.exp(3.0 - 0.5) + np.exp(1.0 + 1.0))
    np.testing.assert_allclose(got, [(lse0 + lse1) / 2 - 1.0], rtol=1e-6)


def test_cql_penalty_pushes_out_of_distribution_q_down(key):
    """Minimising the penalty alone: Q at the data action rises above Q at other actions."""
    q = QEnsemble((32, 32), num=1)
    s = jax.random.normal(key, (64, 3))
    a_data = jnp.full((64, 2), 0.5)
    params = q.init(key, s, a_data)
    opt = optax.adam(1e-2)
    opt_state = opt.init(params)

    def gap(params, k):
        a_other = jax.random.uniform(k, (64, 8, 2), minval=-1, maxval=1)
        q_other = q.apply(params, jnp.broadcast_to(s[:, None], (64, 8, 3)), a_other)
        return jnp.mean(q.apply(params, s, a_data)) - jnp.mean(q_other)

    def loss(params, k):
        k1, k2, k3 = jax.random.split(k, 3)
        sample = lambda kk: jax.random.uniform(kk, (64, 4, 2), minval=-1, maxval=1)
        qa = lambda a: q.apply(params, jnp.broadcast_to(s[:, None], (64, 4, 3)), a)
        zeros = jnp.zeros((64, 4))
        # "policy" samples are uniform too here, with their log density log 0.25
        return jnp.sum(cql_penalty(qa(sample(k1)), qa(sample(k2)), zeros + np.log(0.25),
                                   qa(sample(k3)), zeros + np.log(0.25),
                                   q.apply(params, s, a_data), 2))

    @jax.jit
    def step(params, opt_state, k):
        grads = jax.grad(loss)(params, k)
        updates, opt_state = opt.update(grads, opt_state)
        return optax.apply_updates(params, updates), opt_state

    before = float(gap(params, key))
    for i in range(150):
        params, opt_state = step(params, opt_state, jax.random.fold_in(key, i))
    after = float(gap(params, jax.random.PRNGKey(7)))
    assert after > before + 1.0 and after > 1.0, (before, after)


# ------------------------------------------------------------------------------------------ DT

def _dt_net(k=5, obs_dim=3, act_dim=2):
    net = DecisionTransformerNet(act_dim=act_dim, hidden=16, num_layers=2, num_heads=2,
                                 dropout=0.0, max_timestep=50)
    rng = np.random.default_rng(0)
    inputs = dict(returns_to_go=jnp.asarray(rng.normal(size=(1, k)), jnp.float32),
                  observations=jnp.asarray(rng.normal(size=(1, k, obs_dim)), jnp.float32),
                  actions=jnp.asarray(rng.uniform(-1, 1, (1, k, act_dim)), jnp.float32),
                  timesteps=jnp.arange(k, dtype=jnp.int32)[None] + 3,
                  valid=jnp.ones((1, k), bool))
    params = net.init(jax.random.PRNGKey(0), **inputs)
    return net, params, inputs


def test_dt_causal_mask_future_tokens_do_not_change_earlier_actions():
    net, params, inputs = _dt_net()
    apply = jax.jit(lambda p, **kw: net.apply(p, **kw))
    base = np.asarray(apply(params, **inputs))[0]
    j = 2
    changed = dict(inputs)
    # a_j and everything after position j: predictions at positions <= j must not move.
    changed["actions"] = inputs["actions"].at[:, j:].set(0.9)
    changed["observations"] = inputs["observations"].at[:, j + 1:].add(5.0)
    changed["returns_to_go"] = inputs["returns_to_go"].at[:, j + 1:].add(5.0)
    out = np.asarray(apply(params, **changed))[0]
    np.testing.assert_allclose(out[:j + 1], base[:j + 1], atol=1e-6)
    assert np.abs(out[j + 1:] - base[j + 1:]).max() > 1e-3  # later positions do see them
    # Masked (invalid) positions behave as absent: valid outputs do not depend on them.
    masked = dict(changed, valid=jnp.arange(5)[None] <= j)
    np.testing.assert_allclose(np.asarray(apply(params, **masked))[0, :j + 1], base[:j + 1],
                               atol=1e-6)


def test_dt_return_to_go_conditions_the_action_and_decrements_by_the_reward():
    net, params, inputs = _dt_net()
    apply = jax.jit(lambda p, **kw: net.apply(p, **kw))
    high = dict(inputs, returns_to_go=inputs["returns_to_go"] + 3.0)
    assert np.abs(np.asarray(apply(params, **high)) - np.asarray(apply(params, **inputs))
                  ).max() > 1e-3
    episodes = synthetic_episodes(obs_dim=3, act_dim=2)
    normalizers = fit_data_normalizers(episodes, "gaussian")
    k, target, scale = 5, 2.0, 10.0
    policy = dt_policy(net, params, normalizers, k, target, scale)
    act = jax.jit(policy.act)
    obs = jnp.asarray(episodes.observations[:8])
    state = policy.init(obs[0], jnp.zeros(1), jax.random.PRNGKey(0))
    rewards = [0.0, 3.0, -1.0, 2.0, 4.0, 1.0, 0.5]
    for t in range(7):
        _, state = act(state, obs[t], jnp.zeros(1), jax.random.PRNGKey(t),
                       jnp.float32(rewards[t]))
    # Each step's return-to-go is the previous one minus the previous reward / scale.
    expected = target - np.cumsum([0.0] + rewards[1:]) / scale  # R at t = 0..6
    np.testing.assert_allclose(state.returns_to_go, expected[-k:], rtol=1e-6)
    np.testing.assert_array_equal(state.timesteps, np.arange(2, 7))  # the last K steps
    np.testing.assert_allclose(state.observations[-1], normalizers.observations.normalize(obs[6]),
                               rtol=1e-6)
    # The targeted return changes the policy's actions.
    other = dt_policy(net, params, normalizers, k, target + 5.0, scale)
    a1, _ = policy.act(policy.init(obs[0], jnp.zeros(1), None), obs[0], jnp.zeros(1), None, 0.0)
    a2, _ = other.act(other.init(obs[0], jnp.zeros(1), None), obs[0], jnp.zeros(1), None, 0.0)
    assert np.abs(np.asarray(a1) - np.asarray(a2)).max() > 1e-4


def test_returns_to_go_sum_to_each_episode_end():
    episodes = Episodes.from_flat(np.zeros((5, 1)), np.zeros((5, 1)), [1.0, 2.0, 3.0, 4.0, 5.0],
                                  [False] * 5, [False, True, False, False, True])
    np.testing.assert_allclose(returns_to_go(episodes), [3.0, 2.0, 12.0, 9.0, 5.0])


# --------------------------------------------------------------------------------- transitions

def test_hindsight_transitions_reward_reaching_the_relabelled_goal(key):
    n, length = 200, 20
    xy = np.cumsum(np.full((n, 2), 0.1), axis=0) % 5.0
    obs = np.concatenate([xy, np.zeros((n, 2))], axis=1).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1::length] = True
    episodes = Episodes.from_flat(obs, np.zeros((n, 2), np.float32), np.zeros(n), np.zeros(n, bool),
                                  timeouts)
    normalizers = fit_data_normalizers(episodes, "gaussian", goal_obs_dims=(0, 1))
    table = make_transitions(episodes, normalizers, "hindsight")
    assert table.rows.shape == (n - n // length,)  # time-limited episode ends have no o'
    b = sample_transitions(table, key, 4096, horizon=3, radius=0.05)
    # Goals are 0-2 steps ahead of o (0.14 per step): reached from o' exactly when 1 step ahead.
    goal = normalizers.goal_normalizer().unnormalize(b.observations[:, 4:])
    nxt_xy = normalizers.observations.unnormalize(b.next_observations[:, :4])[:, :2]
    dist = np.linalg.norm(np.asarray(nxt_xy - goal), axis=-1)
    np.testing.assert_array_equal(np.asarray(b.rewards), (dist <= 0.05).astype(np.float32))
    np.testing.assert_array_equal(np.asarray(b.dones), np.asarray(b.rewards))
    assert 0.2 < float(b.rewards.mean()) < 0.5
    with pytest.raises(ConfigError, match="goal dims"):
        make_transitions(episodes, fit_data_normalizers(episodes, "gaussian"), "hindsight")


def test_unregistered_method_and_bad_goal_source_fail_clearly():
    with pytest.raises(ConfigError, match="method 'nope' is not registered"):
        get_method("nope")
    episodes = synthetic_episodes(obs_dim=3, act_dim=2)
    data = MethodData(episodes, None, fit_data_normalizers(episodes, "gaussian"), "hopper-medium",
                      "return", 0.99, 1.0, 1.0)
    spec = get_method("iql")
    with pytest.raises(ConfigError, match="goal_source"):
        spec.make_method(spec.config_type(goal_source="hindsight"), data)
    with pytest.raises(ConfigError, match="expectile"):
        spec.make_method(spec.config_type(expectile=1.5), data)
    for method, field, value, message in (
            ("cql", "hidden_sizes", (), "hidden_sizes must be positive"),
            ("cql", "tau", 1.5, r"tau must be in \[0, 1\]"),
            ("cql", "min_q_weight", -1.0, "min_q_weight must be >= 0"),
            ("iql", "learning_rate", 0.0, "learning_rate must be > 0"),
            ("bc", "goal_source", "hindsight", "goal_source='hindsight' needs a positional"),
            ("dt", "num_heads", 0, "num_heads must be >= 1")):
        spec = get_method(method)
        with pytest.raises(ConfigError, match=f"method_config.{message}"):
            spec.make_method(spec.config_type(**{field: value}), data)


def test_recipe_config_takes_every_default_from_the_recipe():
    from dstacks_jax.baselines import recipes

    @recipes.recipe_config({"width": 8, "sizes": (2, 2)})
    class Small:
        width: int
        sizes: tuple[int, ...]
        name: str = "own"

    assert Small() == Small(width=8, sizes=(2, 2), name="own")
    with pytest.raises(dataclasses.FrozenInstanceError):
        Small().width = 3
    for n in ("bc", "dt", "iql", "cql"):  # the registered configs are the recipes
        config_type = get_method(n).config_type
        assert {k: getattr(config_type(), k) for k in recipes.PAPER[n]} == recipes.PAPER[n]
    with pytest.raises(TypeError, match=r"\['depth'\] are not fields"):
        recipes.recipe_config({"width": 8, "depth": 2})(type("Bad", (), {
            "__annotations__": {"width": "int"}}))
    with pytest.raises(TypeError, match="no default"):
        recipes.recipe_config({})(type("Bad", (), {"__annotations__": {"width": "int"}}))
