"""The benchmark scripts run end to end at tiny sizes and record sane numbers; the timing helpers
catch recompilation."""

import json
import math
import os

import jax
import jax.numpy as jnp
import pytest
from absl import flags

from benchmarks import common, sampler, train
from benchmarks import evaluate as bench_evaluate
from dstacks_jax.nets.conv import resolve_conv_impl

FLAGS = flags.FLAGS

SMALL = ["--preset=tiny", "--repeats=2", "--matmul_size=64", "--copy_mb=1", "--diffusion_steps=4"]


@pytest.fixture
def parse_flags():
    """Parses the given command line into absl's FLAGS, restoring the defaults afterwards."""
    def parse(args):
        FLAGS.unparse_flags()
        FLAGS(["benchmark"] + args)
    yield parse
    FLAGS.unparse_flags()


def _positive_finite(value, where):
    assert isinstance(value, (int, float)) and math.isfinite(value) and value > 0, (where, value)


def _check_timing(timing, where):
    for name in ("warmup_s", "median_s", "min_s", "max_s"):
        _positive_finite(timing[name], f"{where}.{name}")
    assert timing["min_s"] <= timing["median_s"] <= timing["max_s"], where
    assert timing["compiles"] >= 1, f"{where}: the warm-up compiled nothing (watch broken?)"
    assert timing["compiles_after_warmup"] == 0, where
    assert timing["traces_after_warmup"] == 0, where


def _check_record(record, script):
    assert record["script"] == script
    for name in ("platform", "device_kind"):
        assert record["device"][name]
    assert record["versions"]["jax"] == jax.__version__
    assert record["options"]["preset"] == "tiny"
    assert record["recompiled_after_warmup"] == 0
    for name, rate in record["ceilings"]["matmul_flops_per_s"].items():
        _positive_finite(rate, name)
    _positive_finite(record["ceilings"]["copy_bytes_per_s"], "copy")


@pytest.mark.parametrize("script", [sampler, train, bench_evaluate])
def test_benchmark_main_needs_out(parse_flags, script):
    """Every benchmark refuses to run (and measure for minutes) without a record to write."""
    from absl import app

    parse_flags(SMALL)
    with pytest.raises(app.UsageError, match="--out"):
        script.main([])


@pytest.mark.slow
def test_sampler_main_records_every_combination(tmp_path, parse_flags):
    out = tmp_path / "sampler.json"
    parse_flags(SMALL + [f"--out={out}", "--batch_sizes=2", "--samplers=ddim2,warm2",
                         "--dtypes=float32,bfloat16", "--act_samplers=ddim2", "--act_batch=3"])
    sampler.main([])
    record = json.loads(out.read_text())
    _check_record(record, "sampler")
    assert record["options"]["diffusion_steps"] == 4  # the flag overrides the preset
    combos = {(r["dtype"], r["sampler"], r["batch"]) for r in record["plans"]}
    assert combos == {(d, s, 2) for d in ("float32", "bfloat16") for s in ("ddim2", "warm2")}
    for row in record["plans"]:
        where = f"plan {row['dtype']} {row['sampler']}"
        for name in ("latency_ms", "plans_per_s", "floor_ms", "ratio_to_floor", "forward_flops",
                     "param_bytes"):
            _positive_finite(row[name], f"{where}.{name}")
        _check_timing(row["timing"], where)
        assert row["denoising_steps"] == 2
        assert row["forward_batch"] == 4  # guidance: conditional + unconditional in one forward
        # "auto" resolved as the module resolves it (on this CPU: lax convolutions).
        assert row["conv_impl"] == resolve_conv_impl("auto", dtype=jnp.dtype(row["dtype"]))
        assert row["plans_per_s"] == pytest.approx(2 / (row["latency_ms"] / 1e3))
    (act,) = record["act"]
    assert (act["sampler"], act["batch"]) == ("ddim2", 3)
    for name in ("step_ms", "env_steps_per_s", "plan_floor_ms", "ratio_to_plan_floor"):
        _positive_finite(act[name], f"act.{name}")
    _check_timing(act["timing"], "act")
    _positive_finite(record["unet_batch1"]["flops"], "unet flops")


@pytest.mark.slow
def test_train_main_records_fused_and_sequential(tmp_path, parse_flags):
    out = tmp_path / "train.json"
    parse_flags(SMALL + [f"--out={out}", "--train_batch_sizes=4", "--num_episodes=4",
                         "--episode_length=24", f"--trace_dir={tmp_path / 'trace'}"])
    train.main([])
    record = json.loads(out.read_text())
    _check_record(record, "train")
    # One more fused step was traced after timing, per batch size.
    assert list((tmp_path / "trace" / "batch4").rglob("perfetto_trace.json.gz"))
    (row,) = record["rows"]
    assert row["batch"] == 4
    for name in ("fused_ms", "fused_steps_per_s", "sequential_ms", "sequential_steps_per_s",
                 "speedup", "floor_ms", "ratio_to_floor", "observation_ms", "reward_ms",
                 "action_ms", "pipelined_ms", "pipelined_steps_per_s"):
        _positive_finite(row[name], name)
    assert row["pipelined_timing"] == dict(per_call_s=pytest.approx(row["pipelined_ms"] / 1e3),
                                           calls=10, compiles=0)
    assert row["sequential_ms"] == pytest.approx(
        row["observation_ms"] + row["reward_ms"] + row["action_ms"])
    _positive_finite(row["floor"]["step_flops"], "step flops")
    _check_timing(row["fused_timing"], "fused")
    for role in ("observation", "reward", "action"):
        _check_timing(row["separate_timing"][role], role)


def test_measure_reports_recompilation_after_warmup():
    traces = common.TraceCounter()
    double = jax.jit(traces.wrap(lambda x: 2 * x))
    # A new shape every call: each one traces and compiles again.
    timing = common.measure(lambda i: double(jnp.ones((i + 1,))), repeats=2, traces=traces)
    assert timing.compiles >= 1
    assert timing.traces_after_warmup == 2
    assert timing.compiles_after_warmup >= 2
    steady = common.measure(lambda i: double(jnp.ones((7,))), repeats=3, traces=traces)
    assert steady.traces_after_warmup == 0 and steady.compiles_after_warmup == 0


def test_unet_cost_and_floor(parse_flags):
    parse_flags(["--preset=tiny"])
    cfg = common.stack_config()
    one, four = common.unet_forward_cost(cfg, 1), common.unet_forward_cost(cfg, 4)
    assert one["param_bytes"] == 4 * one["param_count"] > 0
    # Convolution FLOPs grow with the batch (almost linearly).
    assert 3.0 * one["flops"] < four["flops"] <= 4.0 * one["flops"] * 1.01
    # The backend-free count (used where XLA gives none, as on the H200) agrees with XLA's count
    # of the same program: dots and convolutions are nearly all of the U-Net's FLOPs.
    net, args = common.observation_unet(cfg, 1)
    params = jax.eval_shape(lambda key: net.init(key, *args), jax.random.PRNGKey(0))
    counted = common.jaxpr_matmul_flops(net.apply, params, *args)
    assert 0.85 * one["flops"] < counted <= one["flops"]
    gemm = common.jaxpr_matmul_flops(net.clone(conv_impl="matmul").apply, params, *args)
    assert gemm == pytest.approx(counted, rel=0.05)
    floor = common.step_floor_s(flops=2e9, weight_bytes=1e6, flop_rate=1e12, bandwidth=1e12)
    assert floor["floor_s"] == pytest.approx(2e-3) and floor["bound"] == "compute"
    floor = common.step_floor_s(flops=1e6, weight_bytes=4e9, flop_rate=1e12, bandwidth=1e12)
    assert floor["floor_s"] == pytest.approx(4e-3) and floor["bound"] == "memory"


def test_bad_options_have_clear_errors(parse_flags):
    parse_flags(["--preset=tiny"])
    with pytest.raises(ValueError, match="batch_sizes"):
        common.int_list("1,x", "batch_sizes")
    with pytest.raises(ValueError, match="diffusion_steps"):
        common.diffusion_variant("ddim50", 10)
    with pytest.raises(ValueError, match="unknown sampler"):
        common.diffusion_variant("euler", 10)
    with pytest.raises(ValueError, match="--out"):
        common.write_json("", "x", {}, {})
    with pytest.raises(ValueError):
        common.write_json("/tmp/never_written.json", "x", {}, {"bad": float("nan")})


@pytest.mark.slow
def test_retention_rows_compare_samplers_on_the_same_seeds():
    from benchmarks import retention
    from dstacks_jax.envs import make
    from dstacks_jax.stack import DecisionStack
    from dstacks_jax.testing import tiny_dataset, tiny_stack_config

    cfg = tiny_stack_config("diffusion", "mlp", "mlp", obs_dim=4, goal_dim=2,
                            goal_kind="hindsight", goal_obs_dims=(0, 1), goal_inpaint=True,
                            obs_history=0)
    dataset = tiny_dataset(cfg)
    stack = DecisionStack(cfg, dataset.normalizers)
    params = stack.init_params(jax.random.PRNGKey(0))
    steps = cfg.observation.diffusion.num_steps
    rows = retention.retention_rows(stack, params, make("maze2d-umaze"), 2, 0,
                                    ["ddpm", "ddim2", "ddpm"], 0.0, max_steps=6)
    assert [r["denoiser_calls"] for r in rows] == [steps, 2, steps]
    assert rows[0]["score_ratio"] == 1.0
    # Same seeds and sampler: the repeated reference gives the same score.
    assert rows[2]["score_mean"] == rows[0]["score_mean"]
    for row in rows:
        _positive_finite(row["eval_s"], "eval_s")
        assert math.isfinite(row["score_mean"])
    assert retention.with_sampler(stack, "warm3").config.observation.diffusion.warm_start_steps == 3


def test_cost_analysis_counts_the_jaxpr_where_xla_reports_nothing():
    class NoCosts:  # what jax 0.11.2 on the H200 gave: no cost analysis at any stage
        def cost_analysis(self):
            return None

        def lower(self, **kwargs):
            return self

    class Jitted:
        def __init__(self, fn):
            self.fn = jax.jit(fn)

        def __call__(self, *args):
            return self.fn(*args)

        def lower(self, *args):
            return NoCosts()

        def trace(self, *args):
            return NoCosts()

    a, b = jnp.ones((8, 16)), jnp.ones((16, 4))
    costs = common.cost_analysis(Jitted(lambda x, y: jnp.tanh(x @ y)), a, b, compile=False)
    assert costs["source"] == "jaxpr dots + convs"
    assert costs["flops"] == 2 * 8 * 16 * 4


@pytest.mark.slow
def test_bench_envs_writes_every_row_as_it_goes(tmp_path, monkeypatch):
    from benchmarks import bench_envs

    out = tmp_path / "envs.json"
    argv = ["--envs", "maze2d-umaze", "--backends", "cpu", "--num-envs", "1,2", "--steps", "5",
            "--repeats", "1", "--out", str(out)]
    report = bench_envs.main(argv)
    assert [r["num_envs"] for r in report["results"]] == [1, 2]
    for row in report["results"]:
        _positive_finite(row["env_steps_per_s"], "env_steps_per_s")
    assert json.loads(out.read_text())["results"] == report["results"]

    # A run stopped during its second row (a device call's time limit) keeps the first.
    measure = bench_envs.bench_one
    calls = []

    def stopped_at_second_row(*args):
        calls.append(args)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return measure(*args)

    monkeypatch.setattr(bench_envs, "bench_one", stopped_at_second_row)
    out.unlink()
    with pytest.raises(KeyboardInterrupt):
        bench_envs.main(argv)
    assert [r["num_envs"] for r in json.loads(out.read_text())["results"]] == [1]


def test_kernel_census_counts_the_sampling_loop_body(parse_flags):
    parse_flags(SMALL + ["--samplers=ddpm", "--batch_sizes=1"])
    text = sampler.plan_hlo(common.stack_config("ddpm", "float32"), 1, jax.random.PRNGKey(0))
    census = sampler.kernel_census(text)
    top = census["computations"][0]
    assert top["instructions"] == sum(top["by_opcode"].values()) > 20
    # The loop body holds the U-Net: its convolutions (or their GEMMs) and fused elementwise ops.
    assert top["by_opcode"].get("fusion", 0) > 0
    assert top["by_opcode"].get("convolution", 0) + top["by_opcode"].get("dot", 0) > 0
    assert not any(c["name"].startswith("fused") for c in census["computations"])


MULTI_DEVICE_TRAIN = '''
import os, json, sys
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
sys.path.insert(0, {root!r})
import jax
from absl import flags
from benchmarks import train
flags.FLAGS(["train", "--preset=tiny", "--repeats=2", "--matmul_size=64", "--copy_mb=1",
             "--diffusion_steps=4", "--train_batch_sizes=4", "--num_episodes=4",
             "--episode_length=24", "--train_devices=1,all", "--out={out}"])
train.main([])
record = json.load(open({out!r}))
assert record["device_count"] == 4 and record["recompiled_after_warmup"] == 0, record
(row,) = record["rows"]
assert row["num_devices"] == 4
for name in ("fused_ms", "data_parallel_ms", "data_parallel_scaling", "module_parallel_ms",
             "module_parallel_scaling"):
    assert row[name] > 0, (name, row[name])
assert abs(row["data_parallel_efficiency"] - row["data_parallel_scaling"] / 4) < 1e-9
for name in ("data_parallel_timing", "module_parallel_timing"):
    assert row[name]["compiles_after_warmup"] == 0, name
print("MULTI DEVICE TRAIN OK")
'''


@pytest.mark.slow
def test_train_benchmark_on_several_devices(tmp_path):
    """The multi-device rows (data- and module-parallel over 4 simulated CPU devices) are measured."""
    import os

    from dstacks_jax.testing import run_python_script

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    script = MULTI_DEVICE_TRAIN.format(root=root, out=str(tmp_path / "train.json"))
    run_python_script(script, "MULTI DEVICE TRAIN OK")


@pytest.mark.slow
def test_train_main_without_the_sequential_baseline(tmp_path, parse_flags):
    out = tmp_path / "train.json"
    parse_flags(SMALL + [f"--out={out}", "--train_batch_sizes=4", "--num_episodes=4",
                         "--episode_length=24", "--nosequential", "--pipeline_calls=0"])
    train.main([])
    (row,) = json.loads(out.read_text())["rows"]
    _positive_finite(row["fused_ms"], "fused_ms")
    assert "sequential_ms" not in row and "pipelined_ms" not in row


def test_pipelined_timing_waits_for_the_last_call():
    import time

    calls = []

    def run(i):
        calls.append(i)
        return jnp.ones(3) * i

    timing = common.measure_pipelined(run, calls=4, first=2)
    assert calls == [2, 3, 4, 5] and timing["calls"] == 4 and timing["per_call_s"] > 0
    slow = common.measure_pipelined(lambda i: time.sleep(0.01), calls=3)
    assert slow["per_call_s"] >= 0.01
    with pytest.raises(ValueError, match="calls"):
        common.measure_pipelined(run, calls=0)


def test_train_devices_flag_is_checked(parse_flags):
    parse_flags(SMALL + ["--train_devices=2"])
    with pytest.raises(ValueError, match="train_devices"):
        train.train_devices()


def test_exclusive_device_makes_a_second_holder_wait(tmp_path):
    """Two holders of one --device_lock path never overlap: the second enters only after the
    first leaves (benchmark processes sharing a GPU time one at a time)."""
    import threading
    import time

    lock_path = str(tmp_path / "device.lock")
    events = []

    def hold(name, seconds):
        with common.exclusive_device(lock_path):
            events.append(("enter", name))
            time.sleep(seconds)
            events.append(("leave", name))

    first = threading.Thread(target=hold, args=("first", 0.5))
    first.start()
    while not events:
        time.sleep(0.01)
    second = threading.Thread(target=hold, args=("second", 0.0))
    second.start()
    first.join()
    second.join()
    assert events == [("enter", "first"), ("leave", "first"), ("enter", "second"),
                      ("leave", "second")]
    with common.exclusive_device(""):  # no path: no lock, no file
        pass
