"""The closed-loop evaluation benchmark runs end to end at tiny sizes and records sane numbers."""

import json
import math

import jax
import pytest
from absl import flags

from benchmarks import evaluate as bench_evaluate

FLAGS = flags.FLAGS


@pytest.fixture
def parse_flags():
    """Parses the given command line into absl's FLAGS, restoring the defaults afterwards; the
    persistent compilation cache (set by other test modules) is off so compiles are counted."""
    cache = jax.config.jax_enable_compilation_cache

    def parse(args):
        FLAGS.unparse_flags()
        FLAGS(["benchmark"] + args)
    jax.config.update("jax_enable_compilation_cache", False)
    yield parse
    jax.config.update("jax_enable_compilation_cache", cache)
    FLAGS.unparse_flags()


def _positive_finite(value, where):
    assert isinstance(value, (int, float)) and math.isfinite(value) and value > 0, (where, value)


@pytest.mark.slow
def test_evaluate_main_records_evaluations_and_sweep(tmp_path, parse_flags):
    out = tmp_path / "evaluate.json"
    parse_flags(["--preset=tiny", "--diffusion_steps=4", f"--out={out}",
                 "--eval_samplers=ddim2:3", "--eval_episodes=2", "--eval_max_steps=5",
                 "--eval_seeds=3", "--sweep_sampler=ddim2", "--sweep_max_steps=2"])
    bench_evaluate.main([])
    record = json.loads(out.read_text())
    assert record["script"] == "evaluate" and record["env"] == "hopper"
    assert record["device"]["platform"] and record["versions"]["jax"] == jax.__version__
    assert record["options"]["preset"] == "tiny"
    assert record["options"]["eval_samplers"] == "ddim2:3"  # the flag overrides the preset
    assert record["options"]["eval_backend"] == "cpu"
    assert record["recompiled_after_warmup"] == 0
    (row,) = record["evaluations"]
    (swept,) = record["sweep"]
    assert (row["sampler"], row["episodes"], row["max_steps"]) == ("ddim2", 2, 3)
    assert (swept["sampler"], swept["episodes"], swept["max_steps"]) == ("ddim2", 3, 2)
    for r, where in ((row, "evaluation"), (swept, "sweep")):
        assert (r["devices"], r["backend"], r["padded_episodes"]) == (1, "cpu", r["episodes"])
        for name in ("compile_s", "run_s", "step_ms", "env_steps_per_s", "episodes_per_s",
                     "full_evaluation_s", "full_episodes_per_s", "mean_length"):
            _positive_finite(r[name], f"{where}.{name}")
        assert r["extrapolated"] and r["full_episode_length"] == 1000
        assert r["env_steps_per_s"] == pytest.approx(r["episodes"] * r["max_steps"] / r["run_s"])
        assert r["full_evaluation_s"] == pytest.approx(r["run_s"] * 1000 / r["max_steps"])
        assert 1 <= r["mean_length"] <= r["max_steps"]
        assert math.isfinite(r["mean_return"])
        timing = r["timing"]
        assert timing["compiles"] >= 1, f"{where}: the warm-up compiled nothing"
        assert timing["compiles_after_warmup"] == 0 and timing["traces_after_warmup"] == 0
        assert timing["repeats"] == 2 and timing["min_s"] <= timing["median_s"] <= timing["max_s"]
        assert timing["warmup_s"] == r["compile_s"] and timing["median_s"] == r["run_s"]


def test_bad_options_have_clear_errors():
    assert bench_evaluate.sampler_specs("ddpm:100,warm20", 1000) == [("ddpm", 100),
                                                                      ("warm20", 1000)]
    with pytest.raises(ValueError, match="eval_samplers"):
        bench_evaluate.sampler_specs("ddpm:x", 10)
    with pytest.raises(ValueError, match="eval_samplers"):
        bench_evaluate.sampler_specs("", 10)
    assert bench_evaluate.device_settings("1,all") == [None, "all"]
    with pytest.raises(ValueError, match="eval_devices"):
        bench_evaluate.device_settings("2")
