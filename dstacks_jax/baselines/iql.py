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

import flax.struct
import jax
import jax.numpy as jnp
import optax

from dstacks_jax.baselines import recipes
from dstacks_jax.baselines.method import (MethodData, MethodSpec, OfflineMethod, check_fields,
                                          register)
from dstacks_jax.baselines.networks import (QEnsemble, TanhMeanGaussianActor, ValueMLP,
                                            deterministic_policy, gaussian_log_prob,
                                            gradient_step, init_critic, polyak,
                                            q_learning_data, scanned_train_steps)
from dstacks_jax.baselines.transitions import TransitionTable, sample_transitions
from dstacks_jax.configs import ConfigError
from dstacks_jax.envs.evaluate import Policy


@recipes.recipe_config(recipes.IQL)
class IQLConfig:
    hidden_sizes: tuple[int, ...]
    learning_rate: float
    actor_cosine_decay: bool
    # Length of the actor's cosine decay (0: the run's train.steps, set by the experiment file).
    decay_steps: int = 0
    batch_size: int
    discount: float
    tau: float
    expectile: float
    temperature: float
    max_weight: float
    reward_transform: str
    goal_source: str  # none | dataset | hindsight (transitions.py)
    hindsight_horizon: int
    goal_radius: float
    steps_per_call: int


def validate_iql(cfg: IQLConfig) -> IQLConfig:
    check_fields(cfg, sizes=("hidden_sizes",),
                 at_least_one=("batch_size", "steps_per_call", "hindsight_horizon"))
    if not 0.0 < cfg.expectile < 1.0:
        raise ConfigError(f"method_config.expectile must be in (0, 1), got {cfg.expectile}")
    check_fields(cfg, unit_interval=("discount", "tau"),
                 positive=("learning_rate", "max_weight", "goal_radius"),
                 non_negative=("temperature",))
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
    table, transform, act_dim, in_dim = q_learning_data(data, cfg.goal_source,
                                                        cfg.reward_transform)
    critic = QEnsemble(cfg.hidden_sizes, num=2)
    value = ValueMLP(cfg.hidden_sizes)
    actor = TanhMeanGaussianActor(cfg.hidden_sizes, act_dim)
    actor_lr = (optax.cosine_decay_schedule(cfg.learning_rate, cfg.decay_steps)
                if cfg.actor_cosine_decay and cfg.decay_steps > 0 else cfg.learning_rate)
    critic_opt, value_opt = optax.adam(cfg.learning_rate), optax.adam(cfg.learning_rate)
    actor_opt = optax.adam(actor_lr)

    def init(key: jax.Array) -> IQLState:
        kq, kv, ka = jax.random.split(key, 3)
        x = jnp.zeros((1, in_dim))
        q_params, target = init_critic(critic, kq, in_dim, act_dim)
        v_params, a_params = value.init(kv, x), actor.init(ka, x)
        return IQLState(critic=q_params, target_critic=target, value=v_params, actor=a_params,
                        critic_opt=critic_opt.init(q_params), value_opt=value_opt.init(v_params),
                        actor_opt=actor_opt.init(a_params))

    def one_step(state: IQLState, key: jax.Array, table: TransitionTable):
        b = sample_transitions(table, key, cfg.batch_size, horizon=cfg.hindsight_horizon,
                               radius=cfg.goal_radius)
        rewards = transform(b.rewards)
        q_target = jnp.min(critic.apply(state.target_critic, b.observations, b.actions), axis=0)

        def value_loss(params):
            v = value.apply(params, b.observations)
            return jnp.mean(expectile_loss(q_target - v, cfg.expectile)), v

        (v_loss, v), value_params, v_opt = gradient_step(value_loss, state.value, value_opt,
                                                         state.value_opt, has_aux=True)

        # The actor's advantage uses the value just updated (the reference implementation's order:
        # V, then the actor, then Q against the new V).
        new_v = value.apply(value_params, b.observations)
        weights = advantage_weights(q_target - new_v, cfg.temperature, cfg.max_weight)

        def actor_loss(params):
            mean, log_std = actor.apply(params, b.observations)
            return -jnp.mean(weights * gaussian_log_prob(b.actions, mean, log_std))

        a_loss, actor_params, a_opt = gradient_step(actor_loss, state.actor, actor_opt,
                                                    state.actor_opt)

        next_v = value.apply(value_params, b.next_observations)
        backup = jax.lax.stop_gradient(rewards + cfg.discount * (1.0 - b.dones) * next_v)

        def critic_loss(params):
            q = critic.apply(params, b.observations, b.actions)  # [2, B]
            return jnp.sum(jnp.mean(jnp.square(q - backup[None]), axis=1)), q

        (q_loss, q), critic_params, q_opt = gradient_step(critic_loss, state.critic, critic_opt,
                                                          state.critic_opt, has_aux=True)
        new = IQLState(critic=critic_params,
                       target_critic=polyak(state.target_critic, critic_params, cfg.tau),
                       value=value_params, actor=actor_params, critic_opt=q_opt,
                       value_opt=v_opt, actor_opt=a_opt)
        metrics = {"value/loss": v_loss, "critic/loss": q_loss, "actor/loss": a_loss,
                   "critic/q_mean": jnp.mean(q), "value/v_mean": jnp.mean(v),
                   "actor/weight_mean": jnp.mean(weights)}
        return new, metrics

    def policy(state: IQLState) -> Policy:
        params = state.actor
        return deterministic_policy(lambda x: actor.apply(params, x)[0], data, cfg.goal_source)

    return OfflineMethod(init=init, train_steps=scanned_train_steps(one_step, cfg.steps_per_call,
                                                                    table),
                         policy=policy)


SPEC = register(MethodSpec(name="iql", config_type=IQLConfig, make_method=make_iql))
