"""Observation-plan latency and throughput, and the whole stack's `act` per environment step.

Part 1: the observation diffusion module's `sample` (the Context is built as
DecisionStack._observation_plan builds it: the current observation inpainted at position 0, the
target return as goal) for every batch size x sampler (ddpm, ddimN, warmK) x compute dtype.
Part 2: `jax.vmap(stack.act)` over `--act_batch` environments (observation plan, reward
transformer, action transformer) per environment step, for each of `--act_samplers`.
Each row has its floor (see benchmarks/common.py) and measured / floor.

CPU, seconds:
  python -m benchmarks.sampler --preset=tiny --out=results/bench/sampler_cpu_tiny.json
GPU, paper sizes:
  python -m benchmarks.sampler --preset=paper --out=results/bench/sampler_h100.json
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from absl import app, flags

from benchmarks import common
from dstacks_jax.configs import StackConfig
from dstacks_jax.data.normalizers import fit_data_normalizers
from dstacks_jax.modules import Context, make_module
from dstacks_jax.modules.base import dtype_from_name
from dstacks_jax.nets.conv import resolve_conv_impl
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import synthetic_episodes

flags.DEFINE_string("batch_sizes", None, "Observation-plan batch sizes, comma separated.")
flags.DEFINE_string("samplers", None, "Samplers: ddpm, ddimN (N DDIM steps), warmK (K DDPM "
                    "steps from the previous plan), comma separated.")
flags.DEFINE_string("dtypes", None, "Compute dtypes of the U-Net: float32 and/or bfloat16.")
flags.DEFINE_string("act_samplers", None, "Samplers for the whole-stack act benchmark ('' = skip).")
flags.DEFINE_integer("act_batch", None, "Environments act is vmapped over.")
flags.DEFINE_enum("act_dtype", None, ["float32", "bfloat16"], "Compute dtype of all three "
                  "modules in the act benchmark.")

flags.DEFINE_string("hlo_out", "", "Also write the optimised HLO of the first plan configuration "
                    "(first dtype, sampler and batch) here, and print its kernel census.")

FLAGS = flags.FLAGS
OPTIONS = ("batch_sizes", "samplers", "dtypes", "act_samplers", "act_batch", "act_dtype")


def plan_context(cfg: StackConfig, batch: int, key: jax.Array, warm: bool) -> Context:
    """The Context the stack gives its observation module at the first step, for `batch` plans.

    observations: [B, H, obs_dim] with the current observation at position 0 (the rest are
    placeholders); goal: [B, goal_dim]; for warm starts a previous plan shifted by one step.
    """
    horizon = cfg.obs_horizon
    obs_key, plan_key = jax.random.split(key)
    current = jnp.clip(0.3 * jax.random.normal(obs_key, (batch, 1, cfg.obs_dim)), -1.0, 1.0)
    observations = jnp.zeros((batch, horizon, cfg.obs_dim)).at[:, :1].set(current)
    previous = shift = None
    if warm:
        previous = jnp.clip(0.3 * jax.random.normal(plan_key, (batch, horizon, cfg.obs_dim)),
                            -1.0, 1.0)
        shift = jnp.ones((), jnp.int32)
    return Context(observations=observations, rewards=jnp.zeros((batch, horizon)),
                   actions=jnp.zeros((batch, horizon, cfg.act_dim)),
                   goal=jnp.full((batch, cfg.goal_dim), 0.85), position=jnp.zeros((), jnp.int32),
                   previous_plan=previous, shift=shift)


def bench_plan(cfg: StackConfig, params: Any, batch: int, key: jax.Array,
               repeats: int, warmup: int) -> common.Timing:
    """Timing of one jitted observation plan of `batch` trajectories."""
    module = make_module("observation", cfg)
    traces = common.TraceCounter()
    sample = jax.jit(traces.wrap(module.sample))
    warm = cfg.observation.diffusion.warm_start_steps > 0
    context = plan_context(cfg, batch, key, warm)
    keys = jax.random.split(jax.random.fold_in(key, 1), warmup + repeats)
    return common.measure(lambda i: sample(params, context, keys[i]), repeats, warmup, traces)


def plan_floor(ceilings: dict, cfg: StackConfig, batch: int, param_bytes: int) -> dict[str, Any]:
    """Floor of one plan of `batch` trajectories with `cfg`'s sampler and compute dtype."""
    dcfg = cfg.observation.diffusion
    guided = 2 if dcfg.use_guidance else 1
    rate_name, rate = common.matmul_rate_for(ceilings, cfg.observation.compute_dtype)
    forward = common.unet_forward_cost(cfg, guided * batch)
    step = common.step_floor_s(forward["flops"], param_bytes, rate, ceilings["copy_bytes_per_s"])
    # U-Net evaluations per plan (a guided pair is one forward at batch 2B).
    steps = dcfg.warm_start_steps or (dcfg.ddim_steps if dcfg.sampler == "ddim" else dcfg.num_steps)
    return dict(denoising_steps=steps, floor_s=steps * step["floor_s"], bound=step["bound"],
                matmul_rate=rate_name, forward_batch=guided * batch,
                forward_flops=forward["flops"], forward_bytes_accessed=forward["bytes_accessed"],
                cost_source=forward["source"], param_bytes=param_bytes)


def plan_rows(ceilings: dict, key: jax.Array) -> list[dict[str, Any]]:
    """One row per dtype x sampler x batch size, with its floor."""
    repeats, warmup = common.option("repeats"), FLAGS.warmup
    batches = common.int_list(common.option("batch_sizes"), "batch_sizes")
    samplers = common.str_list(common.option("samplers"))
    dtypes = common.str_list(common.option("dtypes"))
    for dtype in dtypes:
        if dtype not in ("float32", "bfloat16"):
            raise ValueError(f"--dtypes entries must be float32 or bfloat16, got {dtype!r}")
    base = common.stack_config()
    # Parameters are float32 whatever the compute dtype, so one tree serves every variant.
    params = common.random_params(make_module("observation", base).init)
    param_bytes = common.tree_bytes(params)
    rows = []
    for dtype in dtypes:
        for batch in batches:
            for method in samplers:
                cfg = common.stack_config(method, dtype)
                floor = plan_floor(ceilings, cfg, batch, param_bytes)
                timing = bench_plan(cfg, params, batch, jax.random.fold_in(key, batch), repeats,
                                    warmup)
                conv = resolve_conv_impl(cfg.observation.unet.conv_impl,
                                         dtype=dtype_from_name(dtype))
                rows.append(dict(
                    dtype=dtype, sampler=method, batch=batch, conv_impl=conv,
                    latency_ms=1e3 * timing.median_s, min_ms=1e3 * timing.min_s,
                    max_ms=1e3 * timing.max_s, plans_per_s=batch / timing.median_s,
                    floor_ms=1e3 * floor["floor_s"],
                    ratio_to_floor=timing.median_s / floor["floor_s"], **floor,
                    timing=timing.to_dict()))
    return rows


def plan_hlo(cfg: StackConfig, batch: int, key: jax.Array) -> str:
    """Optimised HLO text of `cfg`'s jitted observation plan at `batch` (abstract params: only
    compiled, not run)."""
    module = make_module("observation", cfg)
    params = jax.eval_shape(module.init, key)
    context = plan_context(cfg, batch, key, cfg.observation.diffusion.warm_start_steps > 0)
    return jax.jit(module.sample).lower(params, context, key).compile().as_text()


def kernel_census(hlo_text: str) -> dict[str, Any]:
    """Per non-fused computation of an optimised HLO module, its kernel-launching instructions
    (fusions, custom calls such as cuBLAS GEMMs, copies, ...) by opcode. The while body of the
    sampling loop launches its kernels once per denoising step, so at small batch its count
    times a launch's cost bounds the per-step time from below."""
    computations, name = {}, None
    for line in hlo_text.splitlines():
        head = line.strip()
        if head.endswith("{") and not head.startswith("ROOT") and "=" not in head.split("(")[0]:
            name = head.split()[1] if head.startswith("ENTRY") else head.split()[0]
            name = name.lstrip("%")
            computations[name] = {}
        elif head == "}":
            name = None
        elif name is not None and "=" in head:
            rhs = head.split("=", 1)[1].strip()
            # "f32[2,100,11]{2,1,0} fusion(...)": the opcode is the word before the first '('.
            before = rhs.split("(", 1)[0].split()
            if before:
                opcode = before[-1]
                counts = computations[name]
                counts[opcode] = counts.get(opcode, 0) + 1
    skip = ("parameter", "constant", "get-tuple-element", "tuple", "bitcast")
    kernels = {n: {op: c for op, c in ops.items() if op not in skip}
               for n, ops in computations.items() if not n.startswith("fused")}
    totals = sorted(((sum(ops.values()), n) for n, ops in kernels.items()), reverse=True)
    return {"computations": [{"name": n, "instructions": total, "by_opcode": kernels[n]}
                             for total, n in totals[:5]]}


def bench_act(cfg: StackConfig, params: Any, batch: int, key: jax.Array, repeats: int,
              warmup: int) -> common.Timing:
    """Timing of one environment step of `jax.vmap(stack.act)` over `batch` environments."""
    episodes = synthetic_episodes(num_episodes=4, length=50, obs_dim=cfg.obs_dim,
                                  act_dim=cfg.act_dim)
    normalizers = fit_data_normalizers(episodes, "cdf", num_quantiles=64, reward_scale=10.0,
                                       returns_scale=400.0)
    stack = DecisionStack(cfg, normalizers)
    obs = 0.1 * jax.random.normal(jax.random.fold_in(key, 1), (batch, cfg.obs_dim))
    goal = jnp.full((batch, cfg.goal_dim), 0.85)
    init = jax.jit(jax.vmap(stack.init_state, in_axes=(None, 0, 0, 0)))
    state = jax.block_until_ready(init(params, obs, goal, jax.random.split(key, batch)))
    traces = common.TraceCounter()
    act = jax.jit(traces.wrap(jax.vmap(stack.act, in_axes=(None, 0, 0, 0, 0, 0))))
    keys = jax.random.split(jax.random.fold_in(key, 2), (warmup + repeats, batch))
    reward = jnp.full((batch,), 1.0)
    carry = {"state": state}

    def run(i):
        # The planner state is threaded through, as in an episode (t advances every call).
        action, carry["state"] = act(params, carry["state"], obs, goal, keys[i], reward)
        return action, carry["state"]

    return common.measure(run, repeats, warmup, traces)


def act_rows(ceilings: dict, key: jax.Array) -> list[dict[str, Any]]:
    """One row per act sampler; the floor counted is the observation plan's alone (the reward
    and action transformers are far smaller)."""
    methods = common.str_list(common.option("act_samplers"))
    batch, dtype = common.option("act_batch"), common.option("act_dtype")
    repeats, warmup = common.option("repeats"), FLAGS.warmup
    rows = []
    base = common.stack_config(dtype=dtype, all_modules_dtype=True)
    # The sampler does not change the parameters: one tree serves every method.
    params = common.random_params(DecisionStack(base, None).init_params)
    for method in methods:
        cfg = common.stack_config(method, dtype, all_modules_dtype=True)
        timing = bench_act(cfg, params, batch, key, repeats, warmup)
        floor = plan_floor(ceilings, cfg, batch, common.tree_bytes(params["observation"]))
        rows.append(dict(
            sampler=method, dtype=dtype, batch=batch, step_ms=1e3 * timing.median_s,
            min_ms=1e3 * timing.min_s, max_ms=1e3 * timing.max_s,
            env_steps_per_s=batch / timing.median_s, plan_floor_ms=1e3 * floor["floor_s"],
            ratio_to_plan_floor=timing.median_s / floor["floor_s"], **floor,
            timing=timing.to_dict()))
    return rows


def main(argv) -> None:
    precision = common.start_main(argv)
    key = jax.random.PRNGKey(0)
    repeats = common.option("repeats")
    ceilings = common.measure_ceilings(common.option("matmul_size"), common.option("copy_mb"),
                                       repeats)
    print(common.format_ceilings(ceilings))
    base = common.stack_config()
    unet = common.unet_forward_cost(base, 1)
    print(f"U-Net: {unet['param_count'] / 1e6:.4g} M parameters, "
          f"{unet['flops'] / 1e9:.4g} GFLOP per forward at batch 1 ({unet['source']} HLO)")
    payload = {"matmul_precision": precision, "ceilings": ceilings, "unet_batch1": unet,
               "stack_config": dataclasses.asdict(base), "plans": [], "act": [],
               "recompiled_after_warmup": None}
    options = common.resolved_options(OPTIONS)
    plans = plan_rows(ceilings, key)
    print("\nObservation plan (one sample call)")
    print(common.format_table(plans, ["dtype", "sampler", "batch", "denoising_steps",
                                      "latency_ms", "min_ms", "max_ms", "plans_per_s",
                                      "floor_ms", "ratio_to_floor", "bound"]), flush=True)
    if FLAGS.hlo_out:
        first = common.stack_config(common.str_list(common.option("samplers"))[0],
                                    common.str_list(common.option("dtypes"))[0])
        batch = common.int_list(common.option("batch_sizes"), "batch_sizes")[0]
        text = plan_hlo(first, batch, key)
        with open(FLAGS.hlo_out, "w") as f:
            f.write(text)
        payload["kernel_census"] = kernel_census(text)
        print(f"\nKernel census of the first plan (batch {batch}), top computations:")
        for comp in payload["kernel_census"]["computations"]:
            print(f"  {comp['name']}: {comp['instructions']} {comp['by_opcode']}")
    # Written before the whole-stack rows: a device call's time limit keeps the plan rows.
    common.write_json(FLAGS.out, "sampler", options, {**payload, "plans": plans})
    acts = act_rows(ceilings, key)
    if acts:
        print(f"\nWhole stack: vmap(act) over {common.option('act_batch')} envs, per env step")
        print(common.format_table(acts, ["sampler", "dtype", "batch", "step_ms", "min_ms",
                                         "max_ms", "env_steps_per_s", "plan_floor_ms",
                                         "ratio_to_plan_floor"]))
    recompiled = [r for r in plans + acts if r["timing"]["compiles_after_warmup"]
                  or r["timing"]["traces_after_warmup"]]
    if recompiled:
        print(f"WARNING: {len(recompiled)} measurement(s) recompiled after warm-up")
    common.write_json(FLAGS.out, "sampler", options, {
        **payload, "plans": plans, "act": acts, "recompiled_after_warmup": len(recompiled)})
    print(f"\nwrote {FLAGS.out}")


if __name__ == "__main__":
    app.run(main)
