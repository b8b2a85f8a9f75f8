"""How good are a trained stack's first plans and actions on states of its own dataset?

    python tools/plan_quality.py --config experiments/locomotion.py:walker2d-medium,budget=cpu \
        --workdir RUN_DIR [--states 32] [--seed 0] [--out plan_quality.json] \
        [--set stack.observation.diffusion.temperature=1.0 ...]

From `--states` dataset states (drawn with `--seed` among steps with at least a plan horizon of
the same episode after them), the stack plans as at the start of an evaluation episode
(`init_state`, then one `act` with the dataset's target return), and the tool compares, in the
observation normaliser's units:

- plan_step: the mean distance between consecutive planned observations over the first
  `context_history` steps, against data_step, the same for the episode's real observations. A
  plan much shorter than the data moves less than the behaviour did;
- first_step_error: the distance between the planned and the real next observation;
- action_error: the mean absolute difference between the stack's first action and the dataset's
  action at that state (env units), against mean_action_error, that of always taking the
  dataset's mean action. An action module that is not better than the mean ignores its inputs;
- oracle_plan_action_error: the same with the observation module's plan replaced by the
  episode's real observations (the reward and action modules still run). Far below
  action_error, it says the plans, not the action module, lose the actions.

The checkpoint is the work dir's latest (EMA weights, as evaluation uses). `--set KEY=VALUE`
overrides a config entry; planner settings (the goal schedule, the observation sampler's
guidance, temperature, warm start) then apply to the trained stack as `dstacks evaluate` applies
them, and the record lists what changed.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from dstacks_jax import paper_recipes


def plan_quality(stack, params: dict, episodes, target_return: float | None,
                 num_states: int = 32, seed: int = 0) -> dict:
    """The statistics of the module docstring for `stack` with `params` on `episodes`."""
    cfg = stack.config
    if cfg.goal_kind != "return":
        raise ValueError("plan_quality needs a return-conditioned stack (goal_kind 'return')")
    horizon, history = cfg.obs_horizon, max(cfg.context_history, 1)
    # A state qualifies when its episode continues for a whole plan horizon after it.
    ends = episodes.episode_starts + episodes.episode_lengths
    spans = [np.arange(s, e - horizon) for s, e in zip(episodes.episode_starts, ends)
             if e - s > horizon]
    if not spans:
        raise ValueError(f"no episode is longer than the plan horizon {horizon}")
    rows = np.concatenate(spans)
    rows = np.random.default_rng(seed).choice(rows, min(num_states, rows.size), replace=False)
    goal = jnp.asarray([target_return], jnp.float32)
    normalize = stack.normalizers.observations.normalize

    def first_step(planner, observation, key):
        state = planner.init_state(params, observation, goal, key)
        return planner.act(params, state, observation, goal, jax.random.fold_in(key, 1), 0.0)

    first_plan = jax.jit(lambda o, k: first_step(stack, o, k))
    oracle_action = jax.jit(lambda o, k, real: first_step(_with_plan(stack, real), o, k)[0])
    plan_step, data_step, first_error, action_error, oracle_error = [], [], [], [], []
    for i, row in enumerate(rows):
        observation = jnp.asarray(episodes.observations[row])
        action, state = first_plan(observation, jax.random.PRNGKey(i))
        plan = np.asarray(state.plan)
        real = np.asarray(normalize(jnp.asarray(episodes.observations[row:row + horizon])))
        oracle = oracle_action(observation, jax.random.PRNGKey(i), jnp.asarray(real))
        oracle_error.append(float(np.abs(np.asarray(oracle) - episodes.actions[row]).mean()))
        plan_step.append(np.linalg.norm(np.diff(plan[:history + 1], axis=0), axis=-1).mean())
        data_step.append(np.linalg.norm(np.diff(real[:history + 1], axis=0), axis=-1).mean())
        first_error.append(float(np.linalg.norm(plan[1] - real[1])))
        action_error.append(float(np.abs(np.asarray(action) - episodes.actions[row]).mean()))
    mean_action = episodes.actions.mean(axis=0)
    mean_action_error = np.abs(episodes.actions[rows] - mean_action).mean()
    return {"states": int(len(rows)), "seed": seed, "target_return": target_return,
            "plan_step": float(np.mean(plan_step)), "data_step": float(np.mean(data_step)),
            "first_step_error": float(np.mean(first_error)),
            "action_error": float(np.mean(action_error)),
            "oracle_plan_action_error": float(np.mean(oracle_error)),
            "mean_action_error": float(mean_action_error)}


def _with_plan(stack, plan: jax.Array):
    """A shallow copy of `stack` whose observation module "plans" `plan` ([H, obs_dim],
    normalised): every other module and the planner's bookkeeping are the stack's own."""
    oracle = copy.copy(stack)
    oracle._observation_plan = lambda *args, **kwargs: plan  # instance attribute wins
    return oracle


def apply_settings(config, settings: list[str]) -> None:
    """`KEY=VALUE` entries (dotted keys into the experiment ConfigDict) onto `config`, in place,
    each value cast to the type of the entry it replaces; an unknown key is an error."""
    for setting in settings:
        key, sep, text = setting.partition("=")
        if not sep:
            raise ValueError(f"--set expects KEY=VALUE, got {setting!r}")
        parts = key.split(".")
        parent, node = None, config
        for part in parts:
            # A leaf has no entries (and `in` on a string would test for a substring).
            if not isinstance(node, ml_collections.ConfigDict) or part not in node:
                raise ValueError(f"--set {key}: no such entry in the config")
            parent, node = node, node[part]
        parent[parts[-1]] = paper_recipes.cast_like(f"--set {key}", text, node)


def stack_episodes(experiment):
    """The experiment's dataset as its stack trained on it: a POMDP experiment's observations
    without the dims its env hides, a compositional one's actions mapped (as `dstacks run`)."""
    from dstacks_jax.experiment.datasets import adapt_dataset_to_env, load_experiment_episodes
    return adapt_dataset_to_env(load_experiment_episodes(experiment.data), experiment)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True, help="experiment spec, as for dstacks run")
    parser.add_argument("--workdir", required=True, help="a run directory with checkpoints/")
    parser.add_argument("--states", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="", help="JSON file to write (default: print only)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config entry (planner settings apply to the stack)")
    args = parser.parse_args(argv)
    from dstacks_jax.checkpoints import load_checkpoint, stack_params
    from dstacks_jax.experiment.evaluation import with_planner_settings, with_resolved_target
    from dstacks_jax.experiment.spec import load_experiment_config, parse_experiment

    config = load_experiment_config(args.config)
    apply_settings(config, args.set)
    experiment, stack_fields = parse_experiment(config)
    stack, state, _, meta = load_checkpoint(os.path.join(args.workdir, "checkpoints"))
    stack, changed, _ = with_planner_settings(stack, stack_fields)
    episodes = stack_episodes(experiment)
    experiment = with_resolved_target(experiment, stack, episodes)
    record = plan_quality(stack, stack_params(state, experiment.eval.use_ema), episodes,
                          experiment.eval.target_return, args.states, args.seed)
    record = {"command": " ".join(["python", "tools/plan_quality.py", *(argv or sys.argv[1:])]),
              "config": args.config, "step": meta["step"], "device": jax.devices()[0].device_kind,
              "planner_changes": changed, **record}
    print(json.dumps(record, indent=2))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(record, f, indent=2)
    return record


if __name__ == "__main__":
    main()
