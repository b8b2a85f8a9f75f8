"""Conservative Q-Learning (Kumar, Zhou, Tucker & Levine 2020), CQL(H) on SAC, as "cql".

Per step, on a batch of dataset transitions:
  actor:   L_pi = E[ alpha_ent log pi(a~|s) - min_i Q_i(s, a~) ],  a~ ~ pi(.|s) (tanh Gaussian);
  entropy: L_alpha = -E[ log alpha_ent (log pi(a~|s) + target_entropy) ]  (automatic tuning);
  critic:  sum_i E[(Q_i(s, a) - y)^2] + alpha * sum_i (E_s[logsumexp_a Q_i(s, a)] - E[Q_i(s, a)]),
           y = r + gamma (1 - d) min_i Q_target_i(s', a'),  a' ~ pi(.|s'),
  where the logsumexp over actions is estimated by importance sampling from N uniform actions
  (density 0.5^act_dim on [-1, 1]^act_dim), N policy actions at s and N at s' (density pi):
      logsumexp_j [ Q(s, a_j) - log q(a_j) ]   over the 3N samples (`cql_penalty`).
  The penalty pushes Q down on actions the policy or chance proposes and up on the data's.
Target Q networks follow by Polyak averaging. Hyper-parameters: `recipes.CQL`.
"""

from __future__ import annotations

import math

import flax.struct
import jax
import jax.numpy as jnp
import optax

from dstacks_jax.baselines import recipes
from dstacks_jax.baselines.method import (MethodData, MethodSpec, OfflineMethod, check_fields,
                                          register)
from dstacks_jax.baselines.networks import (QEnsemble, TanhGaussianActor, deterministic_policy,
                                            gradient_step, init_critic, polyak,
                                            q_learning_data, scanned_train_steps,
                                            tanh_gaussian_sample)
from dstacks_jax.baselines.transitions import TransitionTable, sample_transitions
from dstacks_jax.envs.evaluate import Policy


@recipes.recipe_config(recipes.CQL)
class CQLConfig:
    hidden_sizes: tuple[int, ...]
    critic_learning_rate: float
    actor_learning_rate: float
    alpha_learning_rate: float
    batch_size: int
    discount: float
    tau: float
    min_q_weight: float
    num_sampled_actions: int
    target_entropy_per_dim: float
    backup_entropy: bool
    reward_transform: str
    goal_source: str
    hindsight_horizon: int
    goal_radius: float
    steps_per_call: int


def validate_cql(cfg: CQLConfig) -> CQLConfig:
    check_fields(cfg, sizes=("hidden_sizes",),
                 at_least_one=("batch_size", "steps_per_call", "num_sampled_actions",
                               "hindsight_horizon"),
                 positive=("critic_learning_rate", "actor_learning_rate", "alpha_learning_rate",
                           "goal_radius"),
                 unit_interval=("discount", "tau"), non_negative=("min_q_weight",))
    return cfg


def cql_penalty(q_random: jax.Array, q_current: jax.Array, logp_current: jax.Array,
                q_next: jax.Array, logp_next: jax.Array, q_data: jax.Array,
                act_dim: int) -> jax.Array:
    """The CQL(H) regulariser of each Q network, before the min-Q weight.

    q_random: [E, B, N] Q(s, a) at uniform actions on [-1, 1]^act_dim;
    q_current / q_next: [E, B, N] Q(s, a) at actions sampled from pi(.|s) / pi(.|s');
    logp_current / logp_next: [B, N] their log densities; q_data: [E, B] Q at the data action.
    Returns [E]: E_s[logsumexp_j (Q(s, a_j) - log q(a_j))] - E[Q(s, a_data)], the logsumexp
    over the 3N importance-weighted samples.
    """
    log_uniform = act_dim * math.log(0.5)
    cat = jnp.concatenate([q_random - log_uniform, q_next - logp_next[None],
                           q_current - logp_current[None]], axis=-1)  # [E, B, 3N]
    lse = jax.nn.logsumexp(cat, axis=-1)  # [E, B]
    return jnp.mean(lse, axis=-1) - jnp.mean(q_data, axis=-1)


@flax.struct.dataclass
class CQLState:
    critic: dict
    target_critic: dict
    actor: dict
    log_alpha: jax.Array
    critic_opt: tuple
    actor_opt: tuple
    alpha_opt: tuple


def make_cql(cfg: CQLConfig, data: MethodData) -> OfflineMethod:
    validate_cql(cfg)
    table, transform, act_dim, in_dim = q_learning_data(data, cfg.goal_source,
                                                        cfg.reward_transform)
    target_entropy = cfg.target_entropy_per_dim * act_dim
    n = cfg.num_sampled_actions
    critic = QEnsemble(cfg.hidden_sizes, num=2)
    actor = TanhGaussianActor(cfg.hidden_sizes, act_dim)
    critic_opt = optax.adam(cfg.critic_learning_rate)
    actor_opt = optax.adam(cfg.actor_learning_rate)
    alpha_opt = optax.adam(cfg.alpha_learning_rate)

    def init(key: jax.Array) -> CQLState:
        kq, ka = jax.random.split(key)
        q_params, target = init_critic(critic, kq, in_dim, act_dim)
        a_params = actor.init(ka, jnp.zeros((1, in_dim)))
        log_alpha = jnp.zeros((), jnp.float32)
        return CQLState(critic=q_params, target_critic=target, actor=a_params,
                        log_alpha=log_alpha, critic_opt=critic_opt.init(q_params),
                        actor_opt=actor_opt.init(a_params), alpha_opt=alpha_opt.init(log_alpha))

    def sample_actions(params, x, key, num):
        """x: [B, in] -> (actions [B, num, act], log densities [B, num])."""
        mu, log_std = actor.apply(params, x)
        mu = jnp.broadcast_to(mu[:, None], (mu.shape[0], num, act_dim))
        log_std = jnp.broadcast_to(log_std[:, None], mu.shape)
        return tanh_gaussian_sample(mu, log_std, key)

    def q_at(params, x, actions):
        """x: [B, in], actions: [B, N, act] -> [E, B, N]."""
        xs = jnp.broadcast_to(x[:, None], actions.shape[:2] + x.shape[-1:])
        return critic.apply(params, xs, actions)

    def one_step(state: CQLState, key: jax.Array, table: TransitionTable):
        k_batch, k_pi, k_next, k_rand, k_cur, k_nxt = jax.random.split(key, 6)
        b = sample_transitions(table, k_batch, cfg.batch_size, horizon=cfg.hindsight_horizon,
                               radius=cfg.goal_radius)
        rewards = transform(b.rewards)
        alpha = jnp.exp(state.log_alpha)

        def actor_loss(params):
            a_pi, logp = sample_actions(params, b.observations, k_pi, 1)
            q_pi = jnp.min(q_at(state.critic, b.observations, a_pi), axis=0)[:, 0]
            return jnp.mean(alpha * logp[:, 0] - q_pi), logp[:, 0]

        (pi_loss, logp), actor_params, pi_opt = gradient_step(actor_loss, state.actor, actor_opt,
                                                              state.actor_opt, has_aux=True)

        def alpha_loss(log_alpha):
            return -jnp.mean(log_alpha * jax.lax.stop_gradient(logp + target_entropy))

        al_loss, log_alpha, al_opt = gradient_step(alpha_loss, state.log_alpha, alpha_opt,
                                                   state.alpha_opt)

        # The critic's targets and sampled actions come from the actor before this step's update.
        a_next, logp_next = sample_actions(state.actor, b.next_observations, k_next, 1)
        target_q = jnp.min(q_at(state.target_critic, b.next_observations, a_next), axis=0)[:, 0]
        if cfg.backup_entropy:
            target_q = target_q - alpha * logp_next[:, 0]
        backup = jax.lax.stop_gradient(rewards + cfg.discount * (1.0 - b.dones) * target_q)
        a_rand = jax.random.uniform(k_rand, (cfg.batch_size, n, act_dim), minval=-1.0,
                                    maxval=1.0)
        a_cur, logp_cur = jax.lax.stop_gradient(sample_actions(state.actor, b.observations,
                                                               k_cur, n))
        a_nxt, logp_nxt = jax.lax.stop_gradient(sample_actions(state.actor,
                                                               b.next_observations, k_nxt, n))

        def critic_loss(params):
            q_data = critic.apply(params, b.observations, b.actions)  # [E, B]
            bellman = jnp.sum(jnp.mean(jnp.square(q_data - backup[None]), axis=1))
            penalty = cql_penalty(q_at(params, b.observations, a_rand),
                                  q_at(params, b.observations, a_cur), logp_cur,
                                  q_at(params, b.observations, a_nxt), logp_nxt, q_data, act_dim)
            total = bellman + cfg.min_q_weight * jnp.sum(penalty)
            return total, (bellman, jnp.mean(penalty), jnp.mean(q_data))

        (q_loss, (bellman, penalty, q_mean)), critic_params, q_opt = gradient_step(
            critic_loss, state.critic, critic_opt, state.critic_opt, has_aux=True)
        new = CQLState(critic=critic_params,
                       target_critic=polyak(state.target_critic, critic_params, cfg.tau),
                       actor=actor_params, log_alpha=log_alpha, critic_opt=q_opt,
                       actor_opt=pi_opt, alpha_opt=al_opt)
        metrics = {"critic/loss": q_loss, "critic/bellman": bellman, "critic/cql_penalty": penalty,
                   "critic/q_mean": q_mean, "actor/loss": pi_loss, "alpha/loss": al_loss,
                   "alpha/value": alpha, "actor/entropy": -jnp.mean(logp)}
        return new, metrics

    def policy(state: CQLState) -> Policy:
        params = state.actor
        return deterministic_policy(lambda x: jnp.tanh(actor.apply(params, x)[0]), data,
                                    cfg.goal_source)

    return OfflineMethod(init=init, train_steps=scanned_train_steps(one_step, cfg.steps_per_call,
                                                                    table),
                         policy=policy)


SPEC = register(MethodSpec(name="cql", config_type=CQLConfig, make_method=make_cql))
