"""Shared pieces of the benchmark scripts: presets and size flags, honest timing, compile
watching, hardware ceilings, U-Net cost, the floor, tables and the JSON record.

Timing discipline (every script): a warm-up call compiles and is timed on its own; then `repeats`
calls, each ended by `jax.block_until_ready`, give the median / min / max. XLA compilations are
counted (through `jax.monitoring`) during the warm-up and during the repeats, and every benchmarked
function carries a trace counter, so a recompilation after warm-up shows in the JSON
(`compiles_after_warmup`, `traces_after_warmup`), and the tests require both to be 0.

The floor of one denoising step is max(FLOPs of the U-Net forward actually run / matmul rate,
parameter bytes / memory bandwidth): with classifier-free guidance the conditional and the
unconditional passes are one forward at batch 2B, so guidance doubles the FLOPs but not the weight
reads. A plan's floor is that times the number of denoising steps.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import functools
import json
import math
import os
import platform
import statistics
import sys
import time
from importlib import metadata
from typing import Any, Callable, Sequence

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from dstacks_jax.configs import (DiffusionConfig, ModuleConfig, StackConfig, TransformerConfig,
                                 UnetConfig)
from dstacks_jax.modules.base import dtype_from_name, pad_length
from dstacks_jax.nets import TemporalUnet

# ---------------------------------------------------------------------------------------------
# Presets and the flags shared by every script (defined once: the scripts share absl's registry)

PRESETS: dict[str, dict[str, Any]] = {
    # The paper's hopper settings (docs/hyperparameters.md), batch sizes up to 1,024.
    "paper": dict(
        obs_dim=11, act_dim=3, goal_dim=1, unet_dim=128, unet_mults="1,4,8", unet_kernel=5,
        horizon=100, diffusion_steps=200, guidance=True, guidance_weight=1.8, temperature=0.1,
        context_history=50, context_future=20,
        reward_hidden=64, reward_heads=1, reward_layers=3, reward_ffn=128,
        action_hidden=128, action_heads=4, action_layers=3, action_ffn=1024,
        repeats=10, matmul_size=8192, copy_mb=1024,
        batch_sizes="1,15,64,256,1024", samplers="ddpm,ddim10,ddim20,ddim50,warm20",
        dtypes="float32,bfloat16", act_samplers="ddpm,ddim20,warm20", act_batch=15,
        act_dtype="float32",
        train_batch_sizes="32,64,128,256", steps_per_call=1, num_episodes=100,
        episode_length=1000, train_dtype="float32"),
    # CPU-sized: every benchmark runs in seconds.
    "tiny": dict(
        obs_dim=11, act_dim=3, goal_dim=1, unet_dim=8, unet_mults="1,2", unet_kernel=3,
        horizon=16, diffusion_steps=10, guidance=True, guidance_weight=1.8, temperature=0.1,
        context_history=4, context_future=3,
        reward_hidden=16, reward_heads=1, reward_layers=1, reward_ffn=32,
        action_hidden=16, action_heads=2, action_layers=1, action_ffn=32,
        repeats=3, matmul_size=256, copy_mb=8,
        batch_sizes="1,4", samplers="ddpm,ddim2,ddim5,warm3",
        dtypes="float32,bfloat16", act_samplers="ddpm,warm3", act_batch=15,
        act_dtype="float32",
        train_batch_sizes="4,8", steps_per_call=1, num_episodes=8, episode_length=40,
        train_dtype="float32"),
}

flags.DEFINE_enum("preset", "tiny", sorted(PRESETS), "Size preset; every size flag overrides it.")
flags.DEFINE_string("out", None, "Path of the JSON record to write (required).")
flags.DEFINE_string("trace_dir", "", "Record a jax.profiler Perfetto trace of one more run here "
                    "(train: a fused step per batch size, under batchB/); open it in "
                    "Perfetto or TensorBoard's profiler.")
flags.DEFINE_string("device_lock", "", "Path of a lock file: several benchmark processes on one "
                    "device prepare (dataset, initial state) at the same time, and each holds the "
                    "lock from its ceilings to its end, so no two ever time at once.")
flags.DEFINE_integer("warmup", 1, "Untimed warm-up calls (the first one compiles).")
flags.DEFINE_enum("matmul_precision", None, ["default", "high", "highest", "bfloat16",
                                             "tensorfloat32", "float32"],
                  "jax_default_matmul_precision to set; unset = JAX's default (TF32 on H100).")
flags.DEFINE_integer("repeats", None, "Timed calls per measurement.")
flags.DEFINE_integer("matmul_size", None, "n of the n x n x n matmul measuring the FLOP rate.")
flags.DEFINE_integer("copy_mb", None, "MiB of the float32 array copied to measure bandwidth.")
for _name, _help in [("obs_dim", "Observation dim."), ("act_dim", "Action dim."),
                     ("goal_dim", "Goal dim."), ("unet_dim", "U-Net base channels."),
                     ("unet_kernel", "U-Net kernel size."), ("horizon", "Observation plan H."),
                     ("diffusion_steps", "K denoising steps of DDPM."),
                     ("context_history", "Real past steps in the context window."),
                     ("context_future", "Planned steps in the context window."),
                     ("reward_hidden", "Reward transformer width."),
                     ("reward_heads", "Reward transformer heads."),
                     ("reward_layers", "Reward transformer encoder = decoder layers."),
                     ("reward_ffn", "Reward transformer FFN width."),
                     ("action_hidden", "Action transformer width."),
                     ("action_heads", "Action transformer heads."),
                     ("action_layers", "Action transformer encoder = decoder layers."),
                     ("action_ffn", "Action transformer FFN width.")]:
    flags.DEFINE_integer(_name, None, _help)
flags.DEFINE_string("unet_mults", None, "U-Net dim_mults, comma separated.")
flags.DEFINE_enum("conv_impl", "auto", ["auto", "xla", "matmul", "shift"],
                  "U-Net convolutions: lax convs, im2col GEMMs, or auto (see nets/conv.py).")
flags.DEFINE_bool("step_tables", True, "Diffusion sampling computes the U-Net's level / "
                  "condition embeddings once per plan (DiffusionConfig.step_tables).")
flags.DEFINE_bool("guidance", None, "Classifier-free guidance (2B-batch forward per step).")
flags.DEFINE_float("guidance_weight", None, "Guidance weight w.")
flags.DEFINE_float("temperature", None, "Sampling noise temperature.")

FLAGS = flags.FLAGS


def option(name: str) -> Any:
    """The flag `name` if given, else the preset's value."""
    value = getattr(FLAGS, name)
    return PRESETS[FLAGS.preset][name] if value is None else value


def int_list(text: str, name: str) -> list[int]:
    """'1,15,64' -> [1, 15, 64]; ValueError naming the flag otherwise."""
    try:
        values = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--{name} must be comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise ValueError(f"--{name} must list integers >= 1, got {text!r}")
    return values


def str_list(text: str) -> list[str]:
    return [v.strip() for v in str(text).split(",") if v.strip()]


def resolved_options(names: Sequence[str]) -> dict[str, Any]:
    """{name: value} of the shared size options plus `names`, for the JSON record."""
    shared = ["preset", "warmup", "matmul_precision", "conv_impl", "step_tables"]
    sized = ["repeats", "matmul_size", "copy_mb", "obs_dim", "act_dim", "goal_dim", "unet_dim",
             "unet_mults", "unet_kernel", "horizon", "diffusion_steps", "guidance",
             "guidance_weight", "temperature", "context_history", "context_future",
             "reward_hidden", "reward_heads", "reward_layers", "reward_ffn", "action_hidden",
             "action_heads", "action_layers", "action_ffn"]
    out = {n: getattr(FLAGS, n) for n in shared}
    out.update({n: option(n) for n in sized + list(names)})
    return out


def apply_matmul_precision() -> str:
    """Sets --matmul_precision if given; returns the precision in force ('default' if unset)."""
    if FLAGS.matmul_precision is not None:
        jax.config.update("jax_default_matmul_precision", FLAGS.matmul_precision)
    return str(jax.config.jax_default_matmul_precision or "default")


def start_main(argv) -> str:
    """The opening of every benchmark's main: --out required, --matmul_precision applied, the
    device printed. Returns the matmul precision in force."""
    del argv
    if not FLAGS.out:
        raise app.UsageError("--out is required")
    precision = apply_matmul_precision()
    print(f"device: {device_info()}  matmul precision: {precision}")
    return precision


# ---------------------------------------------------------------------------------------------
# Configurations built from the options


def diffusion_variant(method: str, num_steps: int) -> dict[str, Any]:
    """DiffusionConfig fields of a sampler name: 'ddpm', 'ddimN' (N DDIM steps) or 'warmK'
    (K DDPM steps from the previous plan re-noised to level K)."""
    if method == "ddpm":
        return dict(sampler="ddpm", warm_start_steps=0)
    for prefix, build in (("ddim", lambda n: dict(sampler="ddim", ddim_steps=n,
                                                   warm_start_steps=0)),
                          ("warm", lambda n: dict(sampler="ddpm", warm_start_steps=n))):
        if method.startswith(prefix) and method[len(prefix):].isdigit():
            n = int(method[len(prefix):])
            if not 1 <= n <= num_steps:
                raise ValueError(f"sampler {method!r}: step count must be in [1, "
                                 f"--diffusion_steps={num_steps}], got {n}")
            return build(n)
    raise ValueError(f"unknown sampler {method!r}: expected 'ddpm', 'ddimN' or 'warmK'")


def stack_config(method: str = "ddpm", dtype: str = "float32",
                 all_modules_dtype: bool = False) -> StackConfig:
    """The stack of the current options: diffusion observation module (sampler `method`, compute
    `dtype`), reward and action encoder-decoder transformers."""
    steps = option("diffusion_steps")
    diffusion = DiffusionConfig(num_steps=steps, use_guidance=option("guidance"),
                                guidance_weight=option("guidance_weight"),
                                temperature=option("temperature"),
                                step_tables=FLAGS.step_tables,
                                **diffusion_variant(method, steps))
    unet = UnetConfig(dim=option("unet_dim"),
                      dim_mults=tuple(int_list(option("unet_mults"), "unet_mults")),
                      kernel_size=option("unet_kernel"), conv_impl=FLAGS.conv_impl)
    other_dtype = dtype if all_modules_dtype else "float32"

    def transformer(prefix: str) -> ModuleConfig:
        layers = option(f"{prefix}_layers")
        return ModuleConfig(kind="transformer", compute_dtype=other_dtype,
                            transformer=TransformerConfig(
                                hidden=option(f"{prefix}_hidden"),
                                num_heads=option(f"{prefix}_heads"), num_layers=layers,
                                num_decoder_layers=layers, ffn_dim=option(f"{prefix}_ffn")))

    return StackConfig(
        obs_dim=option("obs_dim"), act_dim=option("act_dim"), goal_dim=option("goal_dim"),
        observation=ModuleConfig(kind="diffusion", unet=unet, diffusion=diffusion,
                                 compute_dtype=dtype),
        reward=transformer("reward"), action=transformer("action"),
        obs_horizon=option("horizon"), context_history=option("context_history"),
        context_future=option("context_future"))


# ---------------------------------------------------------------------------------------------
# Device and versions


def device_info() -> dict[str, Any]:
    device = jax.devices()[0]
    return {"platform": device.platform, "device_kind": device.device_kind,
            "num_devices": jax.device_count(), "host": platform.node(),
            "cpu_count": os.cpu_count()}


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for package in ("jax", "jaxlib", "flax", "optax", "chex", "numpy"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            out[package] = "absent"
    return out


# ---------------------------------------------------------------------------------------------
# Compile watching, trace counting and timing


class CompileWatch:
    """Counts XLA backend compilations (and their seconds) while active; a context manager."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.count = 0
        self.seconds = 0.0

    def _listener(self, event: str, duration: float, **kwargs) -> None:
        if event == self.EVENT:
            self.count += 1
            self.seconds += duration

    def __enter__(self) -> "CompileWatch":
        jax.monitoring.register_event_duration_secs_listener(self._listener)
        return self

    def __exit__(self, *exc) -> None:
        jax.monitoring.unregister_event_duration_listener(self._listener)


class TraceCounter:
    """Wraps Python functions before `jax.jit`: `count` is how many times they were traced."""

    def __init__(self):
        self.count = 0

    def wrap(self, fn: Callable) -> Callable:
        @functools.wraps(fn)
        def traced(*args, **kwargs):
            self.count += 1
            return fn(*args, **kwargs)
        return traced


@dataclasses.dataclass(frozen=True)
class Timing:
    """Seconds of one call: warm-up (trace + compile + run), then median / min / max of repeats."""

    warmup_s: float
    compile_s: float  # XLA backend compile seconds seen during the warm-up
    compiles: int  # backend compilations during the warm-up
    median_s: float
    min_s: float
    max_s: float
    repeats: int
    compiles_after_warmup: int
    traces_after_warmup: int

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def measure(run: Callable[[int], Any], repeats: int, warmup: int = 1,
            traces: TraceCounter | None = None) -> Timing:
    """Times `run(i)` (i = call index; it returns the arrays to wait for).

    Calls 0..warmup-1 are the warm-up; each timed call ends with `jax.block_until_ready`.
    """
    if repeats < 1 or warmup < 1:
        raise ValueError(f"repeats and warmup must be >= 1, got repeats={repeats}, warmup={warmup}")
    with CompileWatch() as watch:
        start = time.perf_counter()
        for i in range(warmup):
            jax.block_until_ready(run(i))
        warmup_s = time.perf_counter() - start
    compiles, compile_s = watch.count, watch.seconds
    traced_before = traces.count if traces else 0
    times = []
    with CompileWatch() as watch:
        for i in range(warmup, warmup + repeats):
            start = time.perf_counter()
            jax.block_until_ready(run(i))
            times.append(time.perf_counter() - start)
    return Timing(warmup_s=warmup_s, compile_s=compile_s, compiles=compiles,
                  median_s=statistics.median(times), min_s=min(times), max_s=max(times),
                  repeats=repeats, compiles_after_warmup=watch.count,
                  traces_after_warmup=(traces.count - traced_before) if traces else 0)


def measure_pipelined(run: Callable[[int], Any], calls: int, first: int = 0) -> dict[str, Any]:
    """Seconds per call of `calls` back-to-back calls of an already warm `run` (indices from
    `first`), waiting only after the last: what an asynchronously dispatching loop (a training
    loop that logs now and then) gets, where the host's dispatch of a call overlaps the device's
    work on the one before. `compiles` must be 0."""
    if calls < 1:
        raise ValueError(f"calls must be >= 1, got {calls}")
    with CompileWatch() as watch:
        start = time.perf_counter()
        out = None
        for i in range(first, first + calls):
            out = run(i)
        jax.block_until_ready(out)
        seconds = time.perf_counter() - start
    return {"per_call_s": seconds / calls, "calls": calls, "compiles": watch.count}


@contextlib.contextmanager
def exclusive_device(lock_path: str):
    """Holds an exclusive lock on `lock_path` (created if absent) for the block; a no-op for
    "". Processes that time on the same device take turns: flock waits for the holder."""
    if not lock_path:
        yield
        return
    with open(lock_path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


# ---------------------------------------------------------------------------------------------
# Hardware ceilings, costs and the floor


def measure_ceilings(matmul_size: int, copy_mb: int, repeats: int) -> dict[str, Any]:
    """Measured matmul rates (FLOP/s) and device-copy bandwidth (bytes moved, read + write, /s).

    float32_default uses the precision in force (TF32 on Ampere/Hopper GPUs unless changed),
    float32_highest forces full float32, bfloat16 multiplies bfloat16 inputs.
    """
    n = matmul_size
    key_a, key_b = jax.random.split(jax.random.PRNGKey(0))
    rates = {}
    for name, dtype, precision in (("float32_default", jnp.float32, None),
                                   ("float32_highest", jnp.float32, jax.lax.Precision.HIGHEST),
                                   ("bfloat16", jnp.bfloat16, None)):
        a = jax.random.normal(key_a, (n, n), dtype)
        b = jax.random.normal(key_b, (n, n), dtype)
        matmul = jax.jit(functools.partial(jnp.matmul, precision=precision))
        timing = measure(lambda i: matmul(a, b), repeats)
        rates[name] = 2.0 * n ** 3 / timing.median_s
    count = copy_mb * 2 ** 20 // 4
    x = jnp.ones((count,), jnp.float32)
    scale = jnp.asarray(1.0, jnp.float32)  # traced, so XLA cannot drop the copy
    copy = jax.jit(lambda x, s: x * s)
    timing = measure(lambda i: copy(x, scale), repeats)
    return {"matmul_flops_per_s": rates, "copy_bytes_per_s": 2.0 * x.nbytes / timing.median_s,
            "matmul_size": n, "copy_bytes": int(x.nbytes)}


def cost_analysis(jitted: Callable, *args, compile: bool = True) -> dict[str, float]:
    """{'flops', 'bytes_accessed', 'source'} of `jitted(*args)` from XLA's cost analysis of the
    compiled program (or of the lowered one if `compile` is False or the compiled one has none)."""
    lowered = jitted.lower(*args)
    costs, source = None, "lowered"
    if compile:
        costs, source = lowered.compile().cost_analysis(), "compiled"
        if isinstance(costs, (list, tuple)):
            costs = costs[0] if costs else None
        if not costs or not costs.get("flops"):
            costs, source = None, "lowered"
    if costs is None:
        costs = _first(lowered.cost_analysis())
    if not costs:
        # jax 0.11.2 on the GPU machine returned no cost analysis for the lowered program (H100,
        # 2026-12-13): count the same program lowered for the CPU, whose HLO before optimisation
        # has the same dots and convolutions.
        costs = _first(jitted.trace(*args).lower(lowering_platforms=("cpu",)).cost_analysis())
        source = "lowered for cpu"
    if not costs:
        # Also None there (H200, jax 0.11.2, 2026-12-13): count the dots and convolutions of
        # the jaxpr instead, which needs no backend.
        costs, source = {"flops": jaxpr_matmul_flops(jitted, *args)}, "jaxpr dots + convs"
    return {"flops": float(costs.get("flops", 0.0)),
            "bytes_accessed": float(costs.get("bytes accessed", 0.0)), "source": source}


def jaxpr_matmul_flops(fn: Callable, *args) -> float:
    """FLOPs (2 per multiply-add) of the dot_general and conv_general_dilated ops in
    `fn(*args)`'s jaxpr, sub-jaxprs included (scan bodies times their length). Elementwise ops
    are left out: in the U-Net they are < 1% of the total."""
    return _jaxpr_flops(jax.make_jaxpr(fn)(*args).jaxpr)


def _jaxpr_flops(jaxpr) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lhs_contract, _), _ = eqn.params["dimension_numbers"]
            lhs_shape = eqn.invars[0].aval.shape
            contracted = math.prod(lhs_shape[d] for d in lhs_contract)
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * contracted
        elif name == "conv_general_dilated":
            rhs_shape = eqn.invars[1].aval.shape
            out_features = rhs_shape[eqn.params["dimension_numbers"].rhs_spec[0]]
            per_output = math.prod(rhs_shape) // out_features  # in-channels/group x kernel
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * per_output
        repeat = eqn.params.get("length", 1) if name == "scan" else 1
        for sub in _sub_jaxprs(eqn.params):
            total += repeat * _jaxpr_flops(sub)
    return total


def _sub_jaxprs(params: dict):
    for value in params.values():
        for item in value if isinstance(value, (list, tuple)) else (value,):
            if isinstance(item, jax.extend.core.ClosedJaxpr):
                yield item.jaxpr
            elif isinstance(item, jax.extend.core.Jaxpr):
                yield item


def _first(costs):
    """cost_analysis() gives a dict, a list of dicts (one per program) or None."""
    if isinstance(costs, (list, tuple)):
        return costs[0] if costs else None
    return costs


def random_params(init: Callable[[jax.Array], Any], seed: int = 0) -> Any:
    """Parameters of `init`'s structure drawn on the host: weights ~ N(0, 1 / fan_in), 1-D
    leaves named 'scale' are ones, other 1-D leaves zeros.

    Timings do not depend on the values, and compiling a jitted flax init of the U-Net takes
    10+ s on the CPU, longer than the tiny benchmark itself.
    """
    rng = np.random.default_rng(seed)

    def draw(path, shape):
        if len(shape.shape) >= 2:
            fan_in = math.prod(shape.shape[:-1])
            return jnp.asarray(rng.normal(0.0, fan_in ** -0.5, shape.shape), shape.dtype)
        fill = 1.0 if "scale" in jax.tree_util.keystr(path) else 0.0
        return jnp.full(shape.shape, fill, shape.dtype)

    return jax.tree_util.tree_map_with_path(draw, jax.eval_shape(init, jax.random.PRNGKey(seed)))


def tree_bytes(tree: Any) -> int:
    return int(sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree_util.tree_leaves(tree)))


def tree_count(tree: Any) -> int:
    return int(sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(tree)))


def observation_unet(cfg: StackConfig, batch: int) -> tuple[TemporalUnet, tuple]:
    """(net, example args) of the observation module's U-Net at `batch`: obs_dim channels, plan
    length padded to the U-Net's multiple, goal conditioning."""
    module = cfg.observation
    net = TemporalUnet(out_dim=cfg.obs_dim, dim=module.unet.dim,
                       dim_mults=tuple(module.unet.dim_mults), kernel_size=module.unet.kernel_size,
                       cond_dim=cfg.goal_dim,
                       dtype=dtype_from_name(module.compute_dtype))
    length = pad_length(cfg.obs_horizon, 2 ** (len(module.unet.dim_mults) - 1))
    args = (jnp.zeros((batch, length, cfg.obs_dim)), jnp.zeros((batch,), jnp.int32),
            jnp.zeros((batch, cfg.goal_dim)), jnp.ones((batch,), bool))
    return net, args


def unet_forward_cost(cfg: StackConfig, batch: int) -> dict[str, Any]:
    """Cost of one observation U-Net forward at `batch` (the net the observation module builds)."""
    net, args = observation_unet(cfg, batch)
    params = random_params(lambda key: net.init(key, *args))
    # FLOPs from the lowered (pre-optimisation) program: on GPU the compiled HLO hides the
    # convolutions in cuDNN custom calls, and its cost analysis reported 0.011 GFLOP per forward
    # for the 3.2 GFLOP paper U-Net (H200, results/bench/sampler_f32_h200.json).
    costs = cost_analysis(jax.jit(net.apply), params, *args, compile=False)
    costs.update(batch=batch, param_count=tree_count(params), param_bytes=tree_bytes(params))
    return costs


def step_floor_s(flops: float, weight_bytes: float, flop_rate: float,
                 bandwidth: float) -> dict[str, float]:
    """Lower bound of one step: compute-bound and weight-read-bound times and their max."""
    compute, memory = flops / flop_rate, weight_bytes / bandwidth
    return {"compute_s": compute, "memory_s": memory, "floor_s": max(compute, memory),
            "bound": "compute" if compute >= memory else "memory"}


def matmul_rate_for(ceilings: dict[str, Any], dtype: str) -> tuple[str, float]:
    """(name, FLOP/s) of the matmul rate that bounds `dtype` compute."""
    name = "bfloat16" if dtype == "bfloat16" else "float32_default"
    return name, ceilings["matmul_flops_per_s"][name]


# ---------------------------------------------------------------------------------------------
# Output


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    """A fixed-width text table of `columns` of `rows` (floats with 4 significant digits)."""
    def cell(value):
        if isinstance(value, float):
            return f"{value:.4g}"
        return str(value)

    cells = [[cell(row.get(c, "")) for c in columns] for row in rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(columns)]
    line = lambda values: "  ".join(v.rjust(w) for v, w in zip(values, widths))
    return "\n".join([line(columns), line(["-" * w for w in widths])] + [line(r) for r in cells])


def format_ceilings(ceilings: dict[str, Any]) -> str:
    rates = ", ".join(f"{k} {v / 1e12:.4g} TFLOP/s"
                      for k, v in ceilings["matmul_flops_per_s"].items())
    return (f"matmul {ceilings['matmul_size']}^3: {rates}; copy "
            f"{ceilings['copy_bytes_per_s'] / 1e9:.4g} GB/s (read + write)")


def write_json(path: str, script: str, options: dict[str, Any], payload: dict[str, Any]) -> dict:
    """Writes the record (command, device, versions, options, payload) to `path`; returns it.

    NaN or infinity anywhere raises ValueError (a benchmark must not record them silently).
    """
    if not path:
        raise ValueError("--out is required: the path of the JSON record to write")
    record = {"script": script, "command": " ".join([sys.executable] + sys.argv),
              "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "device": device_info(), "versions": versions(),
              "xla_flags": os.environ.get("XLA_FLAGS", ""), "options": options, **payload}
    text = json.dumps(record, indent=2, allow_nan=False)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    with open(path, "w") as f:
        f.write(text + "\n")
    return record


# ---------------------------------------------------------------------------------------------
# Stacks with random weights (benchmarks/evaluate.py)


def synthetic_normalizers(cfg: StackConfig, num_episodes: int = 4, length: int = 50):
    """Normalisers fitted on synthetic episodes of `cfg`'s dims (as the act benchmark of
    benchmarks/sampler.py fits them): timings do not depend on their values."""
    from dstacks_jax.data.normalizers import fit_data_normalizers
    from dstacks_jax.testing import synthetic_episodes

    episodes = synthetic_episodes(num_episodes=num_episodes, length=length, obs_dim=cfg.obs_dim,
                                  act_dim=cfg.act_dim)
    return fit_data_normalizers(episodes, "cdf", num_quantiles=64, reward_scale=10.0,
                                returns_scale=400.0)
