"""tools/quickstart_record.py on fabricated run directories: the per-seed rows, the summary and
the median wall time, and errors that name the file."""

import importlib.util
import json
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _tool(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "tools", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


quickstart_record, readme_tables = _tool("quickstart_record"), _tool("readme_tables")


def _run_dir(root, seed, stack_scores, bc_scores):
    d = root / f"seed_{seed}"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"seed": seed, "train": {"steps": 1500}}))
    evaluation = {"scores": stack_scores, "score_mean": sum(stack_scores) / len(stack_scores),
                  "score_stderr": 1.0, "num_episodes": len(stack_scores), "eval_seed": 1000,
                  "wall_time_s": 60.0, "device": "cpu", "versions": {"jax": "0.test"},
                  "goal_reaching": {"arrived_fraction": 1.0}}
    (d / "eval.json").write_text(json.dumps(evaluation))
    score = lambda s: {"score_mean": sum(s) / len(s), "score_stderr": 0.5, "scores": s}
    (d / "baselines.json").write_text(json.dumps({
        "stack": {"scores": stack_scores}, "stack_train_wall_time_s": 400.0,
        "num_episodes": len(stack_scores), "eval_seed": 1000,
        "bc": {**score(bc_scores), "train_steps": 9000, "train_wall_time_s": 400.0,
               "config": {"hidden_sizes": [256, 256]}},
        "random": score([0.0, 1.0])}))
    (d / "metrics.jsonl").write_text("\n".join(json.dumps(m) for m in (
        {"step": 100, "steps_per_second": 1.0}, {"step": 200, "steps_per_second": 4.0},
        {"step": 300, "steps_per_second": 5.0}, {"step": 300, "val/action": 0.1})))
    return str(d)


def test_record_has_seed_rows_summary_and_median_wall_time(tmp_path):
    dirs = [_run_dir(tmp_path, 0, [100.0, 120.0], [50.0, 60.0]),
            _run_dir(tmp_path, 1, [40.0, 40.0], [50.0, 50.0])]
    record = quickstart_record.build_record(dirs, [500.0, 580.0])
    assert record["total_wall_time_s"] == 540.0
    first = record["seeds"][0]
    assert first["seed"] == 0 and first["stack"]["score_mean"] == 110.0
    assert first["bc"]["score_mean"] == 55.0 and first["bc"]["train_steps"] == 9000
    assert first["train_steps_per_second_median"] == 4.5  # the compile interval left out
    summary = record["summary"]
    assert summary["stack_mean"] == 75.0 and summary["bc_mean"] == 52.5
    assert summary["stack_beats_bc_on_every_seed"] is False  # seed 1: 40 < 50
    assert record["versions"] == {"jax": "0.test"}
    # The README's table reads the record.
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "quickstart_cpu.json").write_text(json.dumps(record))
    table = readme_tables.quickstart(str(tmp_path))
    assert "| 0 | 110.0 +- 1.0 | 55.0 +- 0.5 |" in table
    assert "9 min 0 s (median of 2 runs" in table and "1.43x BC" in table
    assert "beats BC on 1 of 2 seeds" in table and "training ran at 4.5-4.5 steps/s" in table


def test_bad_run_directories_are_named(tmp_path):
    good = _run_dir(tmp_path, 0, [100.0], [50.0])
    os.remove(os.path.join(good, "baselines.json"))
    assert quickstart_record.main([good, "--out", str(tmp_path / "out.json")]) == 2
    other = _run_dir(tmp_path, 1, [100.0], [50.0])
    evaluation = json.loads(open(os.path.join(other, "eval.json")).read())
    evaluation["eval_seed"] = 2000
    open(os.path.join(other, "eval.json"), "w").write(json.dumps(evaluation))
    with pytest.raises(quickstart_record.RecordError, match="eval_seed 1000, eval.json 2000"):
        quickstart_record.build_record([other], [])
