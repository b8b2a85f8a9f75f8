"""The benchmark scripts run end to end at tiny sizes and record sane numbers; the timing helpers
catch recompilation."""

import glob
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

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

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


def test_profile_plan_runs_without_a_profiler(parse_flags, capsys):
    from benchmarks import profile_plan

    parse_flags(SMALL + ["--samplers=ddpm", "--batch_sizes=2"])
    profile_plan.main([])
    assert "profiled one plan: ddpm, float32, batch 2" in capsys.readouterr().err


RAW_CSV = '''==PROF== Connected to process 1
"ID","Process ID","Kernel Name","gpu__time_duration.sum"
"","","","nsecond"
"0","1","gemm_a","2,000"
"1","1","fusion_3","500"
"2","1","gemm_a","3,000"
"3","1","fusion_3","700"
==PROF== Disconnected from process 1
'''
DETAILS_CSV = '''"ID","Kernel Name","Section Name","Metric Name","Metric Unit","Metric Value"
"0","gemm_a","Command line profiler metrics","gpu__time_duration.sum","usecond","2.00"
"1","fusion_3","Command line profiler metrics","gpu__time_duration.sum","msecond","0.0005"
'''


def test_ncu_summary_reads_both_csv_pages(tmp_path):
    from benchmarks import ncu_summary

    raw = ncu_summary.kernel_times_us(RAW_CSV)
    assert [name for name, _ in raw] == ["gemm_a", "fusion_3", "gemm_a", "fusion_3"]
    assert [us for _, us in raw] == pytest.approx([2.0, 0.5, 3.0, 0.7])
    details = ncu_summary.kernel_times_us(DETAILS_CSV)
    assert [name for name, _ in details] == ["gemm_a", "fusion_3"]
    assert [us for _, us in details] == pytest.approx([2.0, 0.5])
    summary = ncu_summary.summarise(raw, steps=2)
    assert summary["launches_per_step"] == 2 and summary["us_per_step"] == pytest.approx(3.1)
    top = summary["kernels"][0]
    assert (top["kernel"], top["launches"], top["total_us"]) == ("gemm_a", 2, 5.0)
    assert top["share"] == pytest.approx(5.0 / 6.2)
    path = tmp_path / "ncu.csv"
    path.write_text(RAW_CSV)
    out = tmp_path / "ncu.json"
    ncu_summary.main([str(path), "--steps=2", f"--out={out}"])
    assert json.loads(out.read_text())["launches"] == 4
    with pytest.raises(ValueError, match="no CSV rows"):
        ncu_summary.kernel_times_us("==PROF== nothing\n")
    with pytest.raises(ValueError, match="gpu__time_duration"):
        ncu_summary.kernel_times_us('"ID","Kernel Name","Metric Name","Metric Unit","Metric Value"\n'
                                    '"0","k","other","ns","1"\n')


def _trace(events):
    meta = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "pid": 1, "tid": 7, "name": "thread_name", "args": {"name": "Stream #7"}},
            {"ph": "M", "pid": 1, "tid": 8, "name": "thread_name", "args": {"name": "XLA Ops"}},
            {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/host:CPU"}}]
    return {"traceEvents": meta + events}


def test_trace_summary_counts_stream_kernels_and_idle_time(tmp_path):
    from benchmarks import trace_summary

    kernels = [("gemm", 0.0, 4.0), ("fusion", 3.0, 2.0), ("gemm", 10.0, 4.0)]
    events = [{"ph": "X", "pid": 1, "tid": 7, "ts": s, "dur": d, "name": n} for n, s, d in kernels]
    events += [{"ph": "X", "pid": 1, "tid": 8, "ts": 0.0, "dur": 14.0, "name": "op"},  # derived
               {"ph": "X", "pid": 2, "tid": 1, "ts": 0.0, "dur": 50.0, "name": "host"}]
    found, lines = trace_summary.kernel_events(_trace(events))
    assert found == kernels and lines == ["/device:GPU:0 / Stream #7"]
    summary = trace_summary.summarise_trace(found, steps=2)
    # Kernels overlap on [3, 4): busy 5 + 4 = 9 of a 14 us span.
    assert summary["total_us"] == pytest.approx(10.0) and summary["launches_per_step"] == 1.5
    assert (summary["span_us"], summary["busy_us"], summary["idle_us"]) == pytest.approx((14, 9, 5))
    assert summary["kernels"][0]["kernel"] == "gemm" and summary["kernels"][0]["launches"] == 2
    # "gemm" is a library GEMM, "fusion" no XLA fusion kind: 4 + 4 us and 2 us over 2 steps.
    assert summary["classes"] == [dict(kind="gemm", us_per_step=4.0, launches_per_step=1.0),
                                  dict(kind="other", us_per_step=1.0, launches_per_step=0.5)]
    with pytest.raises(ValueError, match="processes .*/device:GPU:0"):
        trace_summary.kernel_events(_trace(events), threads="Stream #9")
    with pytest.raises(FileNotFoundError, match="perfetto_trace"):
        trace_summary.find_trace(str(tmp_path))


def test_kernel_class_names_gemms_and_fusion_kinds():
    from benchmarks.trace_summary import kernel_class

    assert [kernel_class(n) for n in (
        "sm90_xmma_gemm_f32f32_tf32f32_f32_nn_n_tilesize64x256x32_cublas",
        "void cutlass::Kernel2<cutlass_80_tensorop_s1688gemm_64x64_16x6_nn_align4>(Params)",
        "gemm_fusion_dot_46", "loop_concatenate_fusion_5", "loop_concatenate_fusion",
        "input_add_reduce_fusion_11", "wrapped_slice_7", "memcpy32_post")] == [
        "gemm", "gemm", "gemm", "loop_concatenate", "loop_concatenate", "input_add_reduce",
        "wrapped_slice", "other"]


def test_profile_plan_writes_a_trace_the_summary_reads(parse_flags, tmp_path, capsys):
    from benchmarks import profile_plan, trace_summary

    parse_flags(SMALL + ["--samplers=ddpm", "--batch_sizes=2", f"--trace_dir={tmp_path}"])
    profile_plan.main([])
    out = tmp_path / "summary.json"
    summary = trace_summary.main([str(tmp_path), "--process=/host:CPU", "--threads=tf_XLA",
                                  f"--out={out}"])
    # On the CPU the XLA runtime's events stand in for kernels; the sampling loop is among them.
    assert summary["launches"] > 0 and 0 < summary["busy_us"] <= summary["span_us"]
    assert any(k["kernel"].startswith("while") for k in summary["kernels"])
    assert json.loads(out.read_text())["source"].endswith("perfetto_trace.json.gz")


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


def test_train_benchmark_on_several_devices(tmp_path):
    """The issue-7 rows (data- and module-parallel over 4 simulated CPU devices) are measured."""
    import os

    from dstacks_jax.testing import run_python_script

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    script = MULTI_DEVICE_TRAIN.format(root=root, out=str(tmp_path / "train.json"))
    run_python_script(script, "MULTI DEVICE TRAIN OK")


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


def test_gpu_call_scripts_parse():
    """The one-call GPU scripts run only on the device machine: at least keep them valid bash."""
    import glob
    import os
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    scripts = sorted(glob.glob(os.path.join(root, "benchmarks", "*.sh"))
                     + glob.glob(os.path.join(root, "experiments", "datagen", "*.sh")))
    assert len(scripts) >= 4, scripts
    for script in scripts:
        result = subprocess.run(["bash", "-n", script], capture_output=True, text=True)
        assert result.returncode == 0, (script, result.stderr)


def test_gpu_train_session_runs_its_trees_at_tiny_size(tmp_path):
    """gpu_train_session.sh at CPU size, a baseline tree beside this one, as on the device
    machine, with a variant process (VARIANT_ARGS) beside them: all three finish and write their
    JSON, and the shell itself raises nothing (an arithmetic error there once left the memory
    share unset).
    Only its last step, the GPU trace summary, cannot succeed on a CPU."""
    import os
    import shutil
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    baseline = tmp_path / "ab_tree"
    shutil.copytree(os.path.join(root, "dstacks_jax"), baseline / "dstacks_jax",
                    ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path / "out"
    env = dict(os.environ, PRESET="tiny", BATCHES="4", BASELINE=str(baseline), OUT=str(out),
               VARIANT_ARGS="--conv_impl=shift",
               PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
    env.pop("XLA_FLAGS", None)
    result = subprocess.run(["bash", "benchmarks/gpu_train_session.sh"], cwd=root, env=env,
                            capture_output=True, text=True, timeout=600)
    shell_errors = [line for line in result.stderr.splitlines()
                    if "gpu_train_session.sh: line" in line]
    assert not shell_errors, shell_errors
    assert result.stdout.count("exit 0") == 3, result.stdout[-3000:]
    for name, batches in (("train_new.json", [4]), ("train_baseline_ab_tree.json", [32]),
                          ("train_flags.json", [32])):
        record = json.loads((out / name).read_text())
        assert [row["batch"] for row in record["rows"]] == batches, name
    # The variant process ran with its extra argument (and no stray XLA_FLAGS).
    assert "--conv_impl=shift" in json.loads((out / "train_flags.json").read_text())["command"]


KERNEL_SCOPES_HLO = '''HloModule jit_fused

%fused_reduce.4 (param_0: f32[8,128]) -> f32[128] {
  %param_0 = f32[8,128]{1,0} parameter(0)
  %mul.1 = f32[8,128]{1,0} multiply(%param_0, %param_0), metadata={op_name="jit(fused)/transpose(jvp(EncoderDecoderTransformer))/TransformerBlock_5/LayerNorm_0/mul"}
  ROOT %reduce.2 = f32[128]{0} reduce(%mul.1), metadata={op_name="jit(fused)/transpose(jvp(EncoderDecoderTransformer))/TransformerBlock_5/LayerNorm_0/reduce_sum"}
}

%fused_add (param_0: f32[8,128]) -> f32[8,128] {
  %param_0 = f32[8,128]{1,0} parameter(0)
  ROOT %add.3 = f32[8,128]{1,0} add(%param_0, %param_0), metadata={op_name="jit(fused)/jvp(TemporalUnet)/down_0_res_0/add"}
}

ENTRY %main (p: f32[8,128]) -> f32[128] {
  %p = f32[8,128]{1,0} parameter(0)
  %loop_add_fusion = f32[8,128]{1,0} fusion(%p), kind=kLoop, calls=%fused_add
  ROOT %input_reduce_fusion.4 = f32[128]{0} fusion(%loop_add_fusion), kind=kInput, calls=%fused_reduce.4
}
'''


def test_kernel_scopes_attributes_fusions_to_model_scopes(tmp_path):
    from benchmarks import kernel_scopes

    summary = {"steps": 2, "us_per_step": 30.0, "kernels": [
        {"kernel": "input_reduce_fusion_4", "launches": 4, "total_us": 20.0},
        {"kernel": "loop_add_fusion", "launches": 2, "total_us": 8.0},
        {"kernel": "sm90_xmma_gemm_f32f32_tf32f32", "launches": 2, "total_us": 12.0},
        {"kernel": "memcpy32_post", "launches": 2, "total_us": 2.0}]}
    (tmp_path / "hlo.txt").write_text(KERNEL_SCOPES_HLO)
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    result = kernel_scopes.main([str(tmp_path / "hlo.txt"), str(tmp_path / "summary.json"),
                                 f"--out={tmp_path / 'scopes.json'}"])
    assert result["scopes"] == {
        "transformer": {"us_per_step": 10.0, "launches_per_step": 2.0},
        "unet": {"us_per_step": 4.0, "launches_per_step": 1.0},
        "library gemm": {"us_per_step": 6.0, "launches_per_step": 1.0},
        "not in the HLO": {"us_per_step": 1.0, "launches_per_step": 1.0}}
    assert result["transformer_parts"] == {"LayerNorm": {"us_per_step": 10.0,
                                                         "launches_per_step": 2.0}}
    assert result["listed_us_per_step"] == 21.0
    assert json.loads((tmp_path / "scopes.json").read_text())["scopes"] == result["scopes"]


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


def test_gpu_large_batches_runs_its_rows_at_tiny_size(tmp_path):
    """gpu_large_batches.sh at CPU size: the train rows at its batches and the four sampler
    processes (bf16 shift and matmul convolutions, float32 with DDIM, float32 without command
    buffers) write their rows, and the logs are packed in one tar."""
    import subprocess
    import sys
    import tarfile

    out = tmp_path / "out"
    env = dict(os.environ, PRESET="tiny", TRAIN_BATCHES="4,8", BF16_BATCHES="2,3",
               BF16_MATMUL_BATCHES="2", F32_BATCHES="2", F32_SAMPLERS="ddpm,ddim3",
               NO_GRAPHS_BATCHES="2", NO_GRAPHS_SAMPLERS="ddim2", OUT=str(out),
               TRAIN_LIMIT="400", SAMPLER_LIMIT="300",
               PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
    env.pop("XLA_FLAGS", None)
    result = subprocess.run(["bash", "benchmarks/gpu_large_batches.sh"], cwd=_ROOT, env=env,
                            capture_output=True, text=True, timeout=900)
    assert result.stdout.count("exit 0") == 5, result.stdout[-3000:]
    train = json.loads((out / "train_large.json").read_text())
    assert [row["batch"] for row in train["rows"]] == [4, 8]
    expected = {"sampler_bf16_shift": ("shift", [(2, "ddpm"), (3, "ddpm")]),
                "sampler_bf16_matmul": ("matmul", [(2, "ddpm")]),
                "sampler_f32": ("auto", [(2, "ddpm"), (2, "ddim3")]),
                "sampler_f32_no_graphs": ("auto", [(2, "ddim2")])}
    for name, (conv, rows) in expected.items():
        record = json.loads((out / f"{name}.json").read_text())
        assert [(row["batch"], row["sampler"]) for row in record["plans"]] == rows, name
        assert record["options"]["conv_impl"] == conv, name
        graphs_off = "--xla_gpu_enable_command_buffer=" in record["xla_flags"].split()
        assert graphs_off == (name == "sampler_f32_no_graphs"), (name, record["xla_flags"])
    with tarfile.open(out / "large_batches_logs.tar.gz") as archive:
        assert sorted(archive.getnames()) == [f"{name}.log" for name in sorted(
            ["train_large", *expected])]


def test_gpu_sampler_flags_runs_its_reference_at_tiny_size(tmp_path):
    """gpu_sampler_flags.sh at CPU size: the reference row (no extra flags) and the shift
    convolutions' row are measured and packed with the others' logs; a GPU-only flag may fail
    its own step only."""
    import os
    import subprocess
    import sys
    import tarfile

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = tmp_path / "out"
    env = dict(os.environ, PRESET="tiny", BATCHES="2", LIMIT="300", OUT=str(out),
               PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
    env.pop("XLA_FLAGS", None)
    result = subprocess.run(["bash", "benchmarks/gpu_sampler_flags.sh"], cwd=root, env=env,
                            capture_output=True, text=True, timeout=900)
    assert "sampler_flags_reference_float32" in result.stdout, result.stdout[-3000:]
    with tarfile.open(out / "sampler_flags.tar.gz") as archive:
        names = archive.getnames()
        record = json.load(archive.extractfile("sampler_flags_reference_float32.json"))
        shift = json.load(archive.extractfile("sampler_flags_shift_float32.json"))
    assert "sampler_flags_reference_float32.log" in names
    assert [row["batch"] for row in record["plans"]] == [2]
    assert (record["options"]["conv_impl"], shift["options"]["conv_impl"]) == ("matmul", "shift")


_AB_PATCHES = sorted(glob.glob(os.path.join(_ROOT, "benchmarks", "ab", "*.patch")))


@pytest.mark.parametrize("patch", _AB_PATCHES, ids=os.path.basename)
def test_ab_patch_applies_to_this_tree(patch):
    """A candidate in benchmarks/ab/ (a change waiting for its GPU A/B) still applies to the
    library and tests as they are, so the A/B it describes measures this tree plus that change.
    (Landing one applies it and removes the file.)"""
    import subprocess

    result = subprocess.run(["git", "apply", "--check", patch], cwd=_ROOT, capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stderr
