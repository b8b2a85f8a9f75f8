"""Cost of one table cell of an experiment configuration, from its FLOPs relative to a
configuration whose CPU time was measured.

For each experiment spec: the matmul / convolution FLOPs (jaxpr count, no compilation) of one
fused train step and of one closed-loop policy step over the cell's evaluation batch (seeds x
episodes), and the cell's minutes extrapolated from the calibration run's measured seconds per
train step and per episode-step of evaluation (FLOPs ratio x measured time). On a CPU, small
programs run below their FLOP rate, so the extrapolation is a lower bound for cheaper
configurations and an estimate for the dearer ones; the calibration's own numbers are measured.

    python -m benchmarks.budget_costs --out=results/bench/budgets_cpu.json
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
from absl import app, flags

from benchmarks import common
from benchmarks.seeds import ROOT, setup
from dstacks_jax.experiment.environment import make_experiment_env
from dstacks_jax.experiment.spec import load_experiment_config, parse_experiment
from dstacks_jax.train import init_train_state, make_fused_step

EXPERIMENTS = "experiments"
flags.DEFINE_string("budget_experiments", ";".join([
    f"{EXPERIMENTS}/maze2d.py:umaze,budget=cpu", f"{EXPERIMENTS}/maze2d.py:medium,budget=cpu",
    f"{EXPERIMENTS}/maze2d.py:large,budget=cpu",
    f"{EXPERIMENTS}/locomotion.py:hopper-medium,budget=cpu",
    f"{EXPERIMENTS}/locomotion.py:walker2d-medium,budget=cpu",
    f"{EXPERIMENTS}/locomotion.py:hopper-medium,pomdp=true,budget=cpu"]),
    "Experiment specs to cost, separated by ';'.")
# The measured experiment: the umaze CPU cell's stack is the quickstart's model before its MLP
# action module (results/quickstart_transformer_action_cpu.json, official run on the idle 2-core
# CPU: 3,500 train steps in 426.08 s; 32 episodes x 300 steps evaluated in 43.68 s); only the run
# length differs, which the per-step costs do not see.
flags.DEFINE_string("calibration", f"{EXPERIMENTS}/maze2d.py:umaze,budget=cpu",
                    "The measured experiment.")
flags.DEFINE_float("calibration_train_step_s", 426.08 / 3500, "Its seconds per train step.")
flags.DEFINE_float("calibration_eval_episode_step_s", 43.68 / (32 * 300),
                   "Its seconds per episode-step of batched evaluation.")
flags.DEFINE_integer("calibration_eval_batch", 32, "Episodes of its measured evaluation.")
flags.DEFINE_integer("cell_seeds", 3, "Training seeds of one cell (one program, one rollout).")
flags.DEFINE_float("seed_speedup", 1.0, "Throughput of cell_seeds seeds in one program over "
                   "separate runs (benchmarks/seeds.py); 1 = none assumed.")

FLAGS = flags.FLAGS


def costs(spec: str, eval_batch: int) -> dict:
    """FLOPs of one train step and of one policy step over `eval_batch` episodes."""
    stack, tcfg, dataset = setup(spec)
    experiment, _ = parse_experiment(load_experiment_config(spec))
    state = jax.eval_shape(lambda k: init_train_state(stack, tcfg, k), jax.random.PRNGKey(0))
    train_flops = common.jaxpr_matmul_flops(make_fused_step(stack, tcfg), state, dataset)
    params = {r: m.ema_params for r, m in state.modules.items()}
    target = experiment.eval.target_return
    env = make_experiment_env(experiment)
    obs = jnp.zeros((eval_batch, env.observation_size))
    goal = jnp.zeros((eval_batch, env.goal_size))
    keys = jax.random.split(jax.random.PRNGKey(0), eval_batch)
    # Parameters as arguments (abstract values cannot be closed over).
    init = lambda p, o, g, k: jax.vmap(stack.as_policy(p, target).init)(o, g, k)
    act = lambda p, st, o, g, k, r: jax.vmap(stack.as_policy(p, target).act)(st, o, g, k, r)
    pstate = jax.eval_shape(init, params, obs, goal, keys)
    act_flops = common.jaxpr_matmul_flops(act, params, pstate, obs, goal, keys,
                                          jnp.zeros((eval_batch,)))
    return {"train_step_flops": train_flops, "policy_step_flops": act_flops,
            "train_steps": experiment.train.steps, "episodes": experiment.eval.num_episodes,
            "episode_length": experiment.eval.max_steps or env.episode_length}


def main(argv) -> None:
    common.start_main(argv)
    base = costs(FLAGS.calibration, FLAGS.calibration_eval_batch)
    base_train = FLAGS.calibration_train_step_s / base["train_step_flops"]
    base_eval = (FLAGS.calibration_eval_episode_step_s * FLAGS.calibration_eval_batch /
                 base["policy_step_flops"])  # seconds per policy-step FLOP of a batch
    seeds, rows = FLAGS.cell_seeds, []
    for spec in [s.strip() for s in FLAGS.budget_experiments.split(";") if s.strip()]:
        batch = 0
        experiment, _ = parse_experiment(load_experiment_config(spec))
        batch = seeds * experiment.eval.num_episodes
        c = costs(spec, batch)
        train_step_s = c["train_step_flops"] * base_train
        train_s = seeds * c["train_steps"] * train_step_s / FLAGS.seed_speedup
        eval_s = c["episode_length"] * c["policy_step_flops"] * base_eval
        rows.append({"experiment": spec, **c, "eval_batch": batch,
                     "train_flops_vs_calibration": c["train_step_flops"] / base["train_step_flops"],
                     "est_train_steps_per_s": 1.0 / train_step_s,
                     "est_train_min": train_s / 60, "est_eval_min": eval_s / 60,
                     "est_cell_min": (train_s + eval_s) / 60})
        print(common.format_table(rows[-1:], ["experiment", "train_flops_vs_calibration",
                                              "est_train_steps_per_s", "est_train_min",
                                              "est_eval_min", "est_cell_min"]), flush=True)
    common.write_json(FLAGS.out, "budget_costs", {
        "calibration": FLAGS.calibration, "cell_seeds": seeds, "seed_speedup": FLAGS.seed_speedup,
        "calibration_train_step_s": FLAGS.calibration_train_step_s,
        "calibration_eval_episode_step_s": FLAGS.calibration_eval_episode_step_s}, {
        "calibration_costs": base, "rows": rows})


if __name__ == "__main__":
    app.run(main)
