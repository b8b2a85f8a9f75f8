"""Implicit Q-Learning (Kostrikov, Nair & Levine 2021), pure-functional, registered as "iql".

Three losses per step, on a batch of dataset transitions only (no action is ever queried
outside the data):
  V:      L_V = E[ L2_tau(min_i Q_target_i(s, a) - V(s)) ],  L2_tau(u) = |tau - 1(u < 0)| u^2
          (expectile regression: V approaches an upper expectile of Q over the data's actions);
  Q:      L_Q = sum_i E[ (r + gamma (1 - d) V(s') - Q_i(s, a))^2 ];
  actor:  L_pi = -E[ min(exp(beta (Q_target(s, a) - V(s))), max_weight) log pi(a | s) ]
          (advantage-weighted regression onto the dataset actions);
then Polyak averaging of the target Q networks. Hyper-parameters: `recipes.IQL` (and
`recipes.MAZE2D["iql"]` for the goal-conditioned Maze2D variant).
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import optax

from dstacks_jax.baselines import recipes
from dstacks_jax.baselines.method import MethodData, MethodSpec, OfflineMethod, register
from dstacks_jax.baselines.networks import (QEnsemble, TanhMeanGaussianActor, ValueMLP,
                                            gaussian_log_prob, polyak)
from dstacks_jax.baselines.transitions import (TransitionTable, make_transitions, policy_input,
                                               reward_transform, sample_transitions)
from dstacks_jax.configs import ConfigError
from dstacks_jax.envs.evaluate import Policy

_P = recipes.IQL


@dataclasses.dataclass(frozen=True)
class IQLConfig:
    hidden_sizes: tuple[int, ...] = _P["hidden_sizes"]
    learning_rate: float = _P["learning_rate"]
    actor_cosine_decay: bool = _P["actor_cosine_decay"]
    # Length of the actor's cosine decay (0: the run's train.steps, set by the experiment file).
    decay_steps: int = 0
    batch_size: int = _P["batch_size"]
    discount: float = _P["discount"]
    tau: float = _P["tau"]
    expectile: float = _P["expectile"]
    temperature: float = _P["temperature"]
    max_weight: float = _P["max_weight"]
    reward_transform: str = _P["reward_transform"]
    goal_source: str = _P["goal_source"]  # none | dataset | hindsight (transitions.py)
    hindsight_horizon: int = _P["hindsight_horizon"]
    goal_radius: float = _P["goal_radius"]
    steps_per_call: int = _P["steps_per_call"]


def validate_iql(cfg: IQLConfig) -> IQLConfig:
    if not cfg.hidden_sizes or any(int(h) < 1 for h in cfg.hidden_sizes):
        raise ConfigError(f"method_config.hidden_sizes must be positive, got {cfg.hidden_sizes}")
    for name in ("batch_size", "steps_per_call", "hindsight_horizon"):
        if getattr(cfg, name) < 1:
            raise ConfigError(f"method_config.{name} must be >= 1, got {getattr(cfg, name)}")
    if not 0.0 < cfg.expectile < 1.0:
        raise ConfigError(f"method_config.expectile must be in (0, 1), got {cfg.expectile}")
    for name in ("discount", "tau"):
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            raise ConfigError(f"method_config.{name} must be in [0, 1], got {getattr(cfg, name)}")
    for name in ("learning_rate", "max_weight", "goal_radius"):
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"method_config.{name} must be > 0, got {getattr(cfg, name)}")
    if cfg.temperature < 0:
        raise ConfigError(f"method_config.temperature must be >= 0, got {cfg.temperature}")
    return cfg


def expectile_loss(diff: jax.Array, expectile: float) -> jax.Array:
    """L2_tau(u) = |tau - 1(u < 0)| u^2, elementwise (u = target - prediction)."""
    weight = jnp.where(diff < 0, 1.0 - expectile, expectile)
    return weight * jnp.square(diff)


def advantage_weights(advantage: jax.Array, temperature: float, max_weight: float) -> jax.Array:
    """min(exp(beta A), max_weight), treated as a constant (no gradient)."""
    return jax.lax.stop_gradient(jnp.minimum(jnp.exp(temperature * advantage), max_weight))


@flax.struct.dataclass
class IQLState:
    critic: dict
    target_critic: dict
    value: dict
    actor: dict
    critic_opt: tuple
    value_opt: tuple
    actor_opt: tuple


def make_iql(cfg: IQLConfig, data: MethodData) -> OfflineMethod:
    validate_iql(cfg)
    if cfg.goal_source != "none" and data.goal_kind == "return":
        raise ConfigError(f"method_config.goal_source={cfg.goal_source!r} needs a positional "
                          f"goal (Maze2D); {data.env_name} is return-conditioned")
    table = make_transitions(data.train, data.normalizers, cfg.goal_source)
    transform = reward_transform(cfg.reward_transform, data.train)
    act_dim = data.train.act_dim
    in_dim = data.train.obs_dim + table.goal_dim
    critic = QEnsemble(cfg.hidden_sizes, num=2)
    value = ValueMLP(cfg.hidden_sizes)
    actor = TanhMeanGaussianActor(cfg.hidden_sizes, act_dim)
    actor_lr = (optax.cosine_decay_schedule(cfg.learning_rate, cfg.decay_steps)
                if cfg.actor_cosine_decay and cfg.decay_steps > 0 else cfg.learning_rate)
    critic_opt, value_opt = optax.adam(cfg.learning_rate), optax.adam(cfg.learning_rate)
    actor_opt = optax.adam(actor_lr)

    def init(key: jax.Array) -> IQLState:
        kq, kv, ka = jax.random.split(key, 3)
        x, a = jnp.zeros((1, in_dim)), jnp.zeros((1, act_dim))
        q_params = critic.init(kq, x, a)
        v_params, a_params = value.init(kv, x), actor.init(ka, x)
        return IQLState(critic=q_params, target_critic=jax.tree_util.tree_map(jnp.copy, q_params),
                        value=v_params, actor=a_params, critic_opt=critic_opt.init(q_params),
                        value_opt=value_opt.init(v_params), actor_opt=actor_opt.init(a_params))

    def one_step(state: IQLState, key: jax.Array, table: TransitionTable):
        b = sample_transitions(table, key, cfg.batch_size, horizon=cfg.hindsight_horizon,
                               radius=cfg.goal_radius)
        rewards = transform(b.rewards)
        q_target = jnp.min(critic.apply(state.target_critic, b.observations, b.actions), axis=0)

        def value_loss(params):
            v = value.apply(params, b.observations)
            return jnp.mean(expectile_loss(q_target - v, cfg.expectile)), v

        (v_loss, v), v_grads = jax.value_and_grad(value_loss, has_aux=True)(state.value)
        v_updates, v_opt = value_opt.update(v_grads, state.value_opt)
        value_params = optax.apply_updates(state.value, v_updates)

        # The actor's advantage uses the value just updated (the reference implementation's order:
        # V, then the actor, then Q against the new V).
        new_v = value.apply(value_params, b.observations)
        weights = advantage_weights(q_target - new_v, cfg.temperature, cfg.max_weight)

        def actor_loss(params):
            mean, log_std = actor.apply(params, b.observations)
            return -jnp.mean(weights * gaussian_log_prob(b.actions, mean, log_std))

        a_loss, a_grads = jax.value_and_grad(actor_loss)(state.actor)
        a_updates, a_opt = actor_opt.update(a_grads, state.actor_opt)
        actor_params = optax.apply_updates(state.actor, a_updates)

        next_v = value.apply(value_params, b.next_observations)
        backup = jax.lax.stop_gradient(rewards + cfg.discount * (1.0 - b.dones) * next_v)

        def critic_loss(params):
            q = critic.apply(params, b.observations, b.actions)  # [2, B]
            return jnp.sum(jnp.mean(jnp.square(q - backup[None]), axis=1)), q

        (q_loss, q), q_grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic)
        q_updates, q_opt = critic_opt.update(q_grads, state.critic_opt)
        critic_params = optax.apply_updates(state.critic, q_updates)
        new = IQLState(critic=critic_params,
                       target_critic=polyak(state.target_critic, critic_params, cfg.tau),
                       value=value_params, actor=actor_params, critic_opt=q_opt,
                       value_opt=v_opt, actor_opt=a_opt)
        metrics = {"value/loss": v_loss, "critic/loss": q_loss, "actor/loss": a_loss,
                   "critic/q_mean": jnp.mean(q), "value/v_mean": jnp.mean(v),
                   "actor/weight_mean": jnp.mean(weights)}
        return new, metrics

    @jax.jit
    def scanned(state: IQLState, key: jax.Array, table: TransitionTable):
        def body(s, i):
            return one_step(s, jax.random.fold_in(key, i), table)

        state, metrics = jax.lax.scan(body, state, jnp.arange(cfg.steps_per_call))
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    def train_steps(state: IQLState, key: jax.Array):
        # The table is an argument of the compiled program, not a constant baked into it.
        return scanned(state, key, table)

    def policy(state: IQLState) -> Policy:
        params = state.actor

        def init_fn(observation, goal, key):
            del observation, goal, key
            return jnp.zeros((), jnp.int32)

        def act(pstate, observation, goal, key, previous_reward):
            del key, previous_reward
            x = policy_input(data.normalizers, cfg.goal_source, observation, goal)
            mean, _ = actor.apply(params, x[None])
            return mean[0], pstate + 1

        return Policy(init=init_fn, act=act)

    return OfflineMethod(init=init, train_steps=train_steps, policy=policy)


SPEC = register(MethodSpec(name="iql", config_type=IQLConfig, make_method=make_iql))
