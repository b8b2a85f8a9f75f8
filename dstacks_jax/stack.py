"""DecisionStack: the three modules chained into a planner (observation plan -> rewards -> action).

Ordering. `stack.ordering = "sra"` (the paper's) plans observations, then rewards along them, then
the action. "rsa" (the paper's ordering ablation) plans the rewards first from the real history and
the goal, then observations conditioned on those rewards, then the action from both (the action
module is the same under both orderings).

Embedding contract. `act` is a pure function

    action, state = stack.act(params, state, observation, goal, key, previous_reward)

of arrays only, with no Python side effects: it works under `jax.jit`, and `jax.vmap` over a batch
of environments (vmap `state`, `observation`, `goal`, `key` and `previous_reward`; share `params`).
Its recurrent state (`PlannerState`: history buffers, the last observation plan for warm starts,
the remaining planned actions) is a pytree made by `stack.init_state(params, observation, goal, key)`.

Units. `observation` and the returned action are in environment units; the stack normalises and
unnormalises with the dataset's normalisers, which it holds as constants. `goal` is the target
return in scaled units ([1], e.g. 0.85 for hopper) for return-conditioned stacks, or the goal in
environment coordinates ([goal_dim], e.g. Maze2D's target (x, y)) for goal-reaching stacks.
`previous_reward` is the environment reward of the previous step (ignored at the first step).

Traced inputs. Everything that changes between checkpoints or runs is an argument, never a
constant of a compiled program: `params`, `goal`, and `controls` (`PlanControls`: the guidance
weight and temperature of every diffusion module; None = the config's values). The config (shapes,
step counts, sampler, use_guidance) is static. `PlannerInputs` bundles params, normalisers,
target return and controls into one pytree for `as_param_policy`, the evaluation path that
compiles once per set of shapes; `with_normalizers` gives a stack view whose normalisers are
traced too.

Window layout (closed loop, `replan_every = 1`): at env step t the context window of the reward and
action modules starts at max(0, t - context_history); the current step sits at position
p = min(t, context_history), real observations / rewards / actions fill the positions before it and
the observation plan fills the positions after it. Open loop (`replan_every = n > 1`) plans n actions
at once and executes them before replanning.
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
from flax import struct

from dstacks_jax.configs import StackConfig, validate_stack
from dstacks_jax.data.normalizers import DataNormalizers
from dstacks_jax.modules import MODULE_NAMES, Context, Window, make_module
from dstacks_jax.modules.observation import goal_mask


@struct.dataclass
class PlannerState:
    """Recurrent state of one environment's planner (all arrays; vmap adds a leading axis)."""

    t: jax.Array  # int32 env step
    observations: jax.Array  # [L, obs_dim] normalised real observations of the context window
    rewards: jax.Array  # [L] scaled real rewards
    actions: jax.Array  # [L, act_dim] normalised executed actions
    plan: jax.Array  # [H, obs_dim] last observation plan (normalised)
    plan_start: jax.Array  # int32 env step at the start of `plan`'s window
    planned_actions: jax.Array  # [replan_every, act_dim] normalised
    plan_age: jax.Array  # int32 actions of `planned_actions` already executed


@struct.dataclass
class PlanControls:
    """Sampling controls of the stack's diffusion modules, traced by the planner.

    guidance_weight, temperature: {role: [] float32} for every diffusion module of the stack
    (`DecisionStack.controls()` fills them from the config). vmapping over a batch of them sweeps
    them in one compiled program. A module without guidance (`use_guidance=False`) ignores its
    guidance weight.
    """

    guidance_weight: dict
    temperature: dict


@struct.dataclass
class PlannerInputs:
    """What a compiled planner reads that differs between checkpoints and runs (one pytree).

    params: {role: module params}; normalizers: the dataset's `DataNormalizers`;
    target_return: [] float32 in scaled units (return-conditioned stacks; ignored by goal-reaching
    ones, which plan for the environment's goal); controls: `PlanControls`.
    """

    params: dict
    normalizers: DataNormalizers
    target_return: jax.Array
    controls: PlanControls


class DecisionStack:
    """Holds the config, the three modules and the normalisers; every method is a pure function.

    `normalizers` are the dataset's (`DataNormalizers`): observation and action normalisers and
    the reward scale, held as constants of the planner.
    """

    def __init__(self, config: StackConfig, normalizers: DataNormalizers):
        self.config = validate_stack(config)
        self.normalizers = normalizers
        roles = MODULE_NAMES if config.use_reward else ("observation", "action")
        self.modules = {role: make_module(role, config) for role in roles}

    # -- training ---------------------------------------------------------------------------

    def init_params(self, key: jax.Array) -> dict:
        keys = jax.random.split(key, len(self.modules))
        return {role: m.init(k) for (role, m), k in zip(self.modules.items(), keys)}

    def losses(self, params: dict, window: Window, key: jax.Array) -> dict:
        """Teacher-forced loss of every module: {role: (loss, metrics)}."""
        keys = jax.random.split(key, len(self.modules))
        return {role: m.loss(params[role], window, k)
                for (role, m), k in zip(self.modules.items(), keys)}

    # -- planning ---------------------------------------------------------------------------

    def controls(self, guidance_weight: float | jax.Array | None = None,
                 temperature: float | jax.Array | None = None,
                 role: str = "observation") -> PlanControls:
        """PlanControls of the config's values, with `role`'s guidance weight and / or
        temperature replaced where given (scalars, traced or not)."""
        roles = self.diffusion_roles
        if (guidance_weight is not None or temperature is not None) and role not in roles:
            raise ValueError(f"role {role!r} is not a diffusion module of this stack; its "
                             f"diffusion modules are {list(roles)}")
        as_scalar = lambda v: jnp.asarray(v, jnp.float32)
        weights = {r: as_scalar(getattr(self.config, r).diffusion.guidance_weight) for r in roles}
        temps = {r: as_scalar(getattr(self.config, r).diffusion.temperature) for r in roles}
        if guidance_weight is not None:
            weights[role] = as_scalar(guidance_weight)
        if temperature is not None:
            temps[role] = as_scalar(temperature)
        return PlanControls(guidance_weight=weights, temperature=temps)

    @property
    def diffusion_roles(self) -> tuple[str, ...]:
        """The roles of the stack's diffusion modules (the keys of its PlanControls)."""
        return tuple(r for r, m in self.modules.items() if m.kind == "diffusion")

    def planner_inputs(self, params: dict, target_return: float | jax.Array | None = None,
                       controls: PlanControls | None = None,
                       normalizers: DataNormalizers | None = None) -> PlannerInputs:
        """PlannerInputs of these params (controls: default the config's; normalisers: default
        the stack's). A return-conditioned stack needs `target_return`."""
        if target_return is None:
            if self.config.goal_kind == "return":
                raise ValueError("a return-conditioned stack needs target_return")
            target_return = 0.0
        return PlannerInputs(params=params,
                             normalizers=self.normalizers if normalizers is None else normalizers,
                             target_return=jnp.asarray(target_return, jnp.float32),
                             controls=self.controls() if controls is None else controls)

    def with_normalizers(self, normalizers: DataNormalizers) -> "DecisionStack":
        """This stack with other normalisers (e.g. traced ones); modules and config are shared."""
        view = copy.copy(self)
        view.normalizers = normalizers
        return view

    def init_state(self, params: dict, observation: jax.Array, goal: jax.Array,
                   key: jax.Array, controls: PlanControls | None = None) -> PlannerState:
        """State before the first step; with warm starts it holds a fully sampled first plan."""
        cfg = self.config
        self._check_inputs(observation, goal)
        self._check_controls(controls)
        state = PlannerState(
            t=jnp.zeros((), jnp.int32),
            observations=jnp.zeros((cfg.context_length, cfg.obs_dim)),
            rewards=jnp.zeros((cfg.context_length,)),
            actions=jnp.zeros((cfg.context_length, cfg.act_dim)),
            plan=jnp.zeros((cfg.obs_horizon, cfg.obs_dim)),
            plan_start=jnp.zeros((), jnp.int32),
            planned_actions=jnp.zeros((cfg.replan_every, cfg.act_dim)),
            plan_age=jnp.full((), cfg.replan_every, jnp.int32))
        if cfg.observation.diffusion.warm_start_steps > 0 and cfg.observation.kind == "diffusion":
            obs = self.normalizers.observations.normalize(observation)
            state = state.replace(observations=state.observations.at[0].set(obs))
            model_goal, rewards = self._model_goal(goal), None
            if cfg.ordering == "rsa":
                reward_key, key = jax.random.split(key)
                rewards = self._reward_plan(params, self._real_context(state, model_goal),
                                            reward_key, controls)[0]
            plan = self._observation_plan(params, state, model_goal, key, warm=False,
                                          hold=self._near_goal(observation, goal),
                                          controls=controls, rewards=rewards)
            state = state.replace(plan=plan)
        return state

    def act(self, params: dict, state: PlannerState, observation: jax.Array, goal: jax.Array,
            key: jax.Array, previous_reward: jax.Array | float = 0.0,
            controls: PlanControls | None = None):
        """One environment step: (action [act_dim], next PlannerState). See the module docstring.

        controls: PlanControls (traced); None samples with the config's values."""
        cfg = self.config
        self._check_inputs(observation, goal)
        self._check_controls(controls)
        state = self._record_step(state, observation, previous_reward)
        model_goal, hold = self._model_goal(goal), self._near_goal(observation, goal)
        if cfg.replan_every == 1:
            state = self._replan(params, state, model_goal, key, hold, controls)
        else:
            # Under vmap this cond becomes a select that plans every step anyway: open loop saves
            # compute only for an unbatched planner (or one whose batch replans in lockstep).
            state = jax.lax.cond(state.plan_age >= cfg.replan_every,
                                 lambda s: self._replan(params, s, model_goal, key, hold,
                                                        controls),
                                 lambda s: s, state)
        action = state.planned_actions[jnp.minimum(state.plan_age, cfg.replan_every - 1)]
        position = jnp.minimum(state.t, cfg.context_history)
        state = state.replace(actions=state.actions.at[position].set(action),
                              plan_age=state.plan_age + 1, t=state.t + 1)
        return self.normalizers.actions.unnormalize(action), state

    def as_param_policy(self):
        """This planner as an `envs.ParamPolicy` whose argument is a `PlannerInputs`.

        `make_evaluate(stack.as_param_policy(), env, n)(key, stack.planner_inputs(params, target))`
        compiles once per set of shapes: other params (checkpoints), normalisers, target returns
        and controls reuse the program, and a batch of inputs is a sweep (`make_sweep_evaluate`).
        The environment's goal is passed through as in `as_policy`.
        """
        from dstacks_jax.envs.evaluate import ParamPolicy

        def to_goal(inputs: PlannerInputs, env_goal):
            if self.config.goal_kind == "return":
                return jnp.reshape(inputs.target_return, (1,)).astype(jnp.float32)
            return env_goal

        def init(inputs: PlannerInputs, observation, env_goal, key):
            view = self.with_normalizers(inputs.normalizers)
            return view.init_state(inputs.params, observation, to_goal(inputs, env_goal), key,
                                   inputs.controls)

        def act(inputs: PlannerInputs, state, observation, env_goal, key, previous_reward):
            view = self.with_normalizers(inputs.normalizers)
            return view.act(inputs.params, state, observation, to_goal(inputs, env_goal), key,
                            previous_reward, inputs.controls)

        return ParamPolicy(init=init, act=act)

    def as_policy(self, params: dict, target_return: float | None = None):
        """This planner as an `envs.Policy` for batched evaluation, params and target return held
        as constants of the compiled rollout (each new value compiles again; `as_param_policy`
        passes them as arguments instead).

        The environment's goal (Maze2D's target, [goal_dim]) is passed through; a
        return-conditioned stack ignores it and plans for `target_return` (scaled units).
        """
        from dstacks_jax.envs.evaluate import Policy

        if self.config.goal_kind == "return":
            if target_return is None:
                raise ValueError("a return-conditioned stack needs target_return")
            to_goal = lambda env_goal: jnp.full((1,), target_return, jnp.float32)
        else:
            to_goal = lambda env_goal: env_goal

        def init(observation, env_goal, key):
            return self.init_state(params, observation, to_goal(env_goal), key)

        def act(state, observation, env_goal, key, previous_reward):
            return self.act(params, state, observation, to_goal(env_goal), key, previous_reward)

        return Policy(init=init, act=act)

    def _check_inputs(self, observation, goal) -> None:
        """Shape errors at trace time, naming what the checkpoint expects."""
        cfg = self.config
        if jnp.shape(observation) != (cfg.obs_dim,):
            raise ValueError(f"observation has shape {jnp.shape(observation)}, this stack expects "
                             f"({cfg.obs_dim},) (vmap over environments for a batch)")
        if jnp.size(goal) != cfg.goal_dim:
            raise ValueError(f"goal has shape {jnp.shape(goal)}, this stack expects "
                             f"({cfg.goal_dim},) ({cfg.goal_kind} goal)")

    def _check_controls(self, controls: PlanControls | None) -> None:
        """Controls must name exactly the stack's diffusion modules, with scalar values."""
        if controls is None:
            return
        roles = sorted(self.diffusion_roles)
        for field in ("guidance_weight", "temperature"):
            values = getattr(controls, field)
            if not isinstance(values, dict) or sorted(values) != roles:
                found = sorted(values) if isinstance(values, dict) else type(values).__name__
                raise ValueError(f"controls.{field} must map this stack's diffusion modules "
                                 f"{roles} to scalars, got {found} (use stack.controls())")
            for role, value in values.items():
                if jnp.ndim(value) != 0:
                    raise ValueError(f"controls.{field}[{role!r}] must be a scalar, got shape "
                                     f"{jnp.shape(value)} (vmap over a batch of controls)")

    @staticmethod
    def _sampling(controls: PlanControls | None, role: str) -> dict:
        """The Context fields of `role`'s controls (None: the module config's values)."""
        if controls is None or role not in controls.guidance_weight:
            return {}
        return dict(guidance_weight=controls.guidance_weight[role],
                    temperature=controls.temperature[role])

    def _model_goal(self, goal: jax.Array) -> jax.Array:
        cfg = self.config
        goal = jnp.asarray(goal, jnp.float32).reshape((cfg.goal_dim,))
        if cfg.goal_kind == "return":
            return goal
        return self.normalizers.observations.select_dims(cfg.goal_obs_dims).normalize(goal)

    def _record_step(self, state: PlannerState, observation, previous_reward) -> PlannerState:
        """Stores r_{t-1}, slides the window once it is full, stores o_t at the current position."""
        cfg = self.config
        h = cfg.context_history
        previous_position = jnp.minimum(state.t - 1, h)
        reward_scale = self.normalizers.reward_scale
        if reward_scale is None or (isinstance(reward_scale, (int, float)) and not reward_scale):
            reward_scale = 1.0
        reward = jnp.asarray(previous_reward, jnp.float32) / reward_scale
        rewards = jnp.where(state.t > 0, state.rewards.at[previous_position].set(reward),
                            state.rewards)
        slide = state.t > h
        roll = lambda x: jnp.where(slide, jnp.roll(x, -1, axis=0), x)
        obs = self.normalizers.observations.normalize(jnp.asarray(observation, jnp.float32))
        position = jnp.minimum(state.t, h)
        return state.replace(observations=roll(state.observations).at[position].set(obs),
                             rewards=roll(rewards), actions=roll(state.actions))

    def _observation_plan(self, params, state: PlannerState, goal, key, warm: bool,
                          hold: jax.Array, controls: PlanControls | None = None,
                          rewards: jax.Array | None = None) -> jax.Array:
        """[H, obs_dim]: the observation module's plan; the first q + 1 entries are real.

        rewards: [L] the context window's rewards (real past ones, then the reward module's
        plan) that an "rsa" observation module is conditioned on; None under "sra"."""
        cfg = self.config
        horizon, p = cfg.obs_horizon, jnp.minimum(state.t, cfg.context_history)
        q = jnp.minimum(state.t, cfg.obs_history)
        # Plan position i <- context position p - q + i (the real history), placeholders after.
        source = jnp.clip(p - q + jnp.arange(horizon), 0, cfg.context_length - 1)
        values = jnp.where((jnp.arange(horizon) <= q)[:, None], state.observations[source], 0.0)
        # The same mapping for the rewards an "rsa" module reads (it masks those it never knows).
        plan_rewards = jnp.zeros((horizon,)) if rewards is None else rewards[source]
        extra_mask = extra_values = None
        if cfg.goal_inpaint:
            count = 1 + jnp.floor(state.t * cfg.progressive_goal_rate).astype(jnp.int32)
            count = jnp.where(hold, horizon, count)
            count = jnp.clip(count, 1, horizon - q - 1)
            extra_mask = goal_mask(cfg, count, cfg.goal_obs_dims + cfg.goal_rest_dims)[None]
            # At rest on the goal (e.g. Maze2D velocities 0, in env units, then normalised).
            target = self.normalizers.observations.normalize(jnp.zeros((cfg.obs_dim,)))
            target = target.at[jnp.asarray(cfg.goal_obs_dims)].set(goal)
            extra_values = jnp.broadcast_to(target, (1, horizon, cfg.obs_dim))
        previous = shift = None
        if warm:
            window_start = jnp.maximum(state.t - cfg.obs_history, 0)
            previous, shift = state.plan[None], window_start - state.plan_start
        context = Context(observations=values[None], rewards=plan_rewards[None],
                          actions=jnp.zeros((1, horizon, cfg.act_dim)), goal=goal[None],
                          position=q, obs_inpaint_mask=extra_mask,
                          obs_inpaint_values=extra_values, previous_plan=previous, shift=shift,
                          **self._sampling(controls, "observation"))
        return self.modules["observation"].sample(params["observation"], context, key)[0]

    def _near_goal(self, observation: jax.Array, goal: jax.Array) -> jax.Array:
        """[] bool: the observation's goal dims lie within goal_hold_radius of the goal (both in
        env units). Then every later plan position is inpainted to the goal: a plan that starts at
        the goal and ends there is otherwise a detour (Maze2D data never rests at a goal)."""
        cfg = self.config
        if cfg.goal_hold_radius <= 0:  # validate_stack: a radius needs goal_inpaint
            return jnp.zeros((), bool)
        here = jnp.asarray(observation, jnp.float32)[jnp.asarray(cfg.goal_obs_dims)]
        target = jnp.asarray(goal, jnp.float32).reshape((cfg.goal_dim,))
        return jnp.linalg.norm(here - target) < cfg.goal_hold_radius

    def _real_context(self, state: PlannerState, goal) -> Context:
        """The context window before any module plans: real observations at positions <= p, real
        rewards and actions before p, zeros after them."""
        cfg = self.config
        p = jnp.minimum(state.t, cfg.context_history)
        index = jnp.arange(cfg.context_length)
        observations = jnp.where((index <= p)[:, None], state.observations, 0.0)
        rewards = jnp.where(index < p, state.rewards, 0.0)
        actions = jnp.where((index < p)[:, None], state.actions, 0.0)
        return Context(observations=observations[None], rewards=rewards[None],
                       actions=actions[None], goal=goal[None], position=p)

    def _reward_plan(self, params, context: Context, key,
                     controls: PlanControls | None = None) -> jax.Array:
        """[1, L]: the reward module's rewards over the context window (real before p)."""
        return self.modules["reward"].sample(
            params["reward"], context.replace(**self._sampling(controls, "reward")), key)

    def _replan(self, params, state: PlannerState, goal, key, hold,
                controls: PlanControls | None = None) -> PlannerState:
        cfg = self.config
        obs_key, reward_key, action_key = jax.random.split(key, 3)
        rewards_first = cfg.ordering == "rsa"
        context = self._real_context(state, goal)
        if rewards_first:
            context = context.replace(rewards=self._reward_plan(params, context, reward_key,
                                                                controls))
        warm = cfg.observation.diffusion.warm_start_steps > 0
        plan = self._observation_plan(params, state, goal, obs_key, warm=warm, hold=hold,
                                      controls=controls,
                                      rewards=context.rewards[0] if rewards_first else None)
        length, p = cfg.context_length, jnp.minimum(state.t, cfg.context_history)
        q = jnp.minimum(state.t, cfg.obs_history)
        index = jnp.arange(length)
        planned = plan[jnp.clip(q + index - p, 0, cfg.obs_horizon - 1)]
        observations = jnp.where((index <= p)[:, None], state.observations, planned)
        context = context.replace(observations=observations[None])
        if "reward" in self.modules and not rewards_first:
            context = context.replace(rewards=self._reward_plan(params, context, reward_key,
                                                                controls))
        planned_actions = self.modules["action"].sample(
            params["action"], context.replace(**self._sampling(controls, "action")),
            action_key)[0]
        return state.replace(plan=plan, plan_start=jnp.maximum(state.t - cfg.obs_history, 0),
                             planned_actions=planned_actions, plan_age=jnp.zeros((), jnp.int32))
