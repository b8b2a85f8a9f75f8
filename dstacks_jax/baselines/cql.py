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

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp
import optax

from dstacks_jax.baselines import recipes
from dstacks_jax.baselines.method import MethodData, MethodSpec, OfflineMethod, register
from dstacks_jax.baselines.networks import (QEnsemble, TanhGaussianActor, polyak,
                                            tanh_gaussian_sample)
from dstacks_jax.baselines.transitions import (TransitionTable, make_transitions, policy_input,
                                               reward_transform, sample_transitions)
from dstacks_jax.configs import ConfigError
from dstacks_jax.envs.evaluate import Policy

_P = recipes.CQL


@dataclasses.dataclass(frozen=True)
class CQLConfig:
    hidden_sizes: tuple[int, ...] = _P["hidden_sizes"]
    critic_learning_rate: float = _P["critic_learning_rate"]
    actor_learning_rate: float = _P["actor_learning_rate"]
    alpha_learning_rate: float = _P["alpha_learning_rate"]
    batch_size: int = _P["batch_size"]
    discount: float = _P["discount"]
    tau: float = _P["tau"]
    min_q_weight: float = _P["min_q_weight"]
    num_sampled_actions: int = _P["num_sampled_actions"]
    target_entropy_per_dim: float = _P["target_entropy_per_dim"]
    backup_entropy: bool = _P["backup_entropy"]
    reward_transform: str = _P["reward_transform"]
    goal_source: str = _P["goal_source"]
    hindsight_horizon: int = _P["hindsight_horizon"]
    goal_radius: float = _P["goal_radius"]
    steps_per_call: int = _P["steps_per_call"]


def validate_cql(cfg: CQLConfig) -> CQLConfig:
    if not cfg.hidden_sizes or any(int(h) < 1 for h in cfg.hidden_sizes):
        raise ConfigError(f"method_config.hidden_sizes must be positive, got {cfg.hidden_sizes}")
    for name in ("batch_size", "steps_per_call", "num_sampled_actions", "hindsight_horizon"):
        if getattr(cfg, name) < 1:
            raise ConfigError(f"method_config.{name} must be >= 1, got {getattr(cfg, name)}")
    for name in ("critic_learning_rate", "actor_learning_rate", "alpha_learning_rate",
                 "goal_radius"):
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"method_config.{name} must be > 0, got {getattr(cfg, name)}")
    for name in ("discount", "tau"):
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            raise ConfigError(f"method_config.{name} must be in [0, 1], got {getattr(cfg, name)}")
    if cfg.min_q_weight < 0:
        raise ConfigError(f"method_config.min_q_weight must be >= 0, got {cfg.min_q_weight}")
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
    if cfg.goal_source != "none" and data.goal_kind == "return":
        raise ConfigError(f"method_config.goal_source={cfg.goal_source!r} needs a positional "
                          f"goal (Maze2D); {data.env_name} is return-conditioned")
    table = make_transitions(data.train, data.normalizers, cfg.goal_source)
    transform = reward_transform(cfg.reward_transform, data.train)
    act_dim = data.train.act_dim
    in_dim = data.train.obs_dim + table.goal_dim
    target_entropy = cfg.target_entropy_per_dim * act_dim
    n = cfg.num_sampled_actions
    critic = QEnsemble(cfg.hidden_sizes, num=2)
    actor = TanhGaussianActor(cfg.hidden_sizes, act_dim)
    critic_opt = optax.adam(cfg.critic_learning_rate)
    actor_opt = optax.adam(cfg.actor_learning_rate)
    alpha_opt = optax.adam(cfg.alpha_learning_rate)

    def init(key: jax.Array) -> CQLState:
        kq, ka = jax.random.split(key)
        x, a = jnp.zeros((1, in_dim)), jnp.zeros((1, act_dim))
        q_params, a_params = critic.init(kq, x, a), actor.init(ka, x)
        log_alpha = jnp.zeros((), jnp.float32)
        return CQLState(critic=q_params, target_critic=jax.tree_util.tree_map(jnp.copy, q_params),
                        actor=a_params, log_alpha=log_alpha,
                        critic_opt=critic_opt.init(q_params), actor_opt=actor_opt.init(a_params),
                        alpha_opt=alpha_opt.init(log_alpha))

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

        (pi_loss, logp), pi_grads = jax.value_and_grad(actor_loss, has_aux=True)(state.actor)
        pi_updates, pi_opt = actor_opt.update(pi_grads, state.actor_opt)
        actor_params = optax.apply_updates(state.actor, pi_updates)

        def alpha_loss(log_alpha):
            return -jnp.mean(log_alpha * jax.lax.stop_gradient(logp + target_entropy))

        al_loss, al_grad = jax.value_and_grad(alpha_loss)(state.log_alpha)
        al_updates, al_opt = alpha_opt.update(al_grad, state.alpha_opt)
        log_alpha = optax.apply_updates(state.log_alpha, al_updates)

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

        (q_loss, (bellman, penalty, q_mean)), q_grads = jax.value_and_grad(
            critic_loss, has_aux=True)(state.critic)
        q_updates, q_opt = critic_opt.update(q_grads, state.critic_opt)
        critic_params = optax.apply_updates(state.critic, q_updates)
        new = CQLState(critic=critic_params,
                       target_critic=polyak(state.target_critic, critic_params, cfg.tau),
                       actor=actor_params, log_alpha=log_alpha, critic_opt=q_opt,
                       actor_opt=pi_opt, alpha_opt=al_opt)
        metrics = {"critic/loss": q_loss, "critic/bellman": bellman, "critic/cql_penalty": penalty,
                   "critic/q_mean": q_mean, "actor/loss": pi_loss, "alpha/loss": al_loss,
                   "alpha/value": alpha, "actor/entropy": -jnp.mean(logp)}
        return new, metrics

    @jax.jit
    def scanned(state: CQLState, key: jax.Array, table: TransitionTable):
        def body(s, i):
            return one_step(s, jax.random.fold_in(key, i), table)

        state, metrics = jax.lax.scan(body, state, jnp.arange(cfg.steps_per_call))
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    def train_steps(state: CQLState, key: jax.Array):
        return scanned(state, key, table)

    def policy(state: CQLState) -> Policy:
        params = state.actor

        def init_fn(observation, goal, key):
            del observation, goal, key
            return jnp.zeros((), jnp.int32)

        def act(pstate, observation, goal, key, previous_reward):
            del key, previous_reward
            x = policy_input(data.normalizers, cfg.goal_source, observation, goal)
            mu, _ = actor.apply(params, x[None])
            return jnp.tanh(mu[0]), pstate + 1

        return Policy(init=init_fn, act=act)

    return OfflineMethod(init=init, train_steps=train_steps, policy=policy)


SPEC = register(MethodSpec(name="cql", config_type=CQLConfig, make_method=make_cql))
