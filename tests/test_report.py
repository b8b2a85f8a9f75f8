"""`dstacks_jax.report` on fabricated run directories: grouping, mean / standard error across
seeds, provenance columns, outputs and errors."""

import json
import math
import os

import numpy as np
import pytest

from dstacks_jax import report


def _config(seed, data="hopper-medium", pomdp="", reward="", transform="", env="",
            kinds=("diffusion", "transformer", "transformer"), use_reward=True, steps=20000):
    module = lambda kind: {"kind": kind, "unet": {"dim": 32, "dim_mults": [1, 2, 4]}}
    return {"seed": seed, "data": {"name": data, "path": ""},
            "env": {"name": env, "pomdp": pomdp, "reward": reward, "action_transform": transform,
                    "multi_goal": False},
            "train": {"steps": steps, "batch_size": 32},
            "stack": {"observation": module(kinds[0]), "reward": module(kinds[1]),
                      "action": module(kinds[2]), "use_reward": use_reward}}


def _run(root, name, config, scores, **extra):
    directory = root / name
    directory.mkdir(parents=True)
    (directory / "config.json").write_text(json.dumps(config))
    evaluation = {"score_mean": float(np.mean(scores)), "num_episodes": len(scores),
                  "scores": scores, "eval_seed": 1000, "step": config["train"]["steps"],
                  "device": "cpu", "versions": {"jax": "0.0.test"}, **extra}
    (directory / "eval.json").write_text(json.dumps(evaluation))
    return directory


def test_groups_by_table_dataset_method_with_mean_and_stderr_across_seeds(tmp_path):
    # hopper-medium MDP, three seeds whose episode means are 50, 60 and 80.
    for seed, scores in [(0, [40.0, 60.0]), (1, [60.0, 60.0]), (2, [70.0, 90.0])]:
        _run(tmp_path / "mdp", f"seed_{seed}", _config(seed), scores)
    # The same data with an occluded env is another table; a no-reward stack another method.
    for seed in (0, 1):
        _run(tmp_path / "pomdp", f"seed_{seed}", _config(seed, pomdp="last2_velocity"),
             [10.0 + seed])
        _run(tmp_path / "ablation", f"seed_{seed}", _config(seed, use_reward=False), [5.0])
    _run(tmp_path, "maze", _config(4, data="maze2d-umaze-dense", env="maze2d-umaze",
                                   reward="dense", transform="rotate30", steps=100), [99.0])

    record = report.write_report([str(tmp_path)], str(tmp_path / "out"))
    rows = {(r["table"], r["dataset"], r["method"]): r for r in record["rows"]}
    assert record["runs"] == 8 and len(rows) == 4
    mdp = rows[("locomotion-mdp", "hopper-medium", "diffusion/transformer/transformer")]
    assert mdp["seeds"] == [0, 1, 2] and mdp["seed_scores"] == [50.0, 60.0, 80.0]
    assert mdp["score_mean"] == pytest.approx(190.0 / 3)
    # sample std of (50, 60, 80) = sqrt(((-13.33)^2 + (-3.33)^2 + 16.67^2) / 2) = 15.275;
    # / sqrt(3) = 8.819
    assert mdp["score_stderr"] == pytest.approx(math.sqrt(700.0 / 3) / math.sqrt(3))
    assert mdp["episodes_per_seed"] == [2] and mdp["devices"] == ["cpu"]
    assert mdp["budget"] == ["20000 steps x batch 32, U-Net 32x(1, 2, 4)"]
    assert mdp["versions"] == [{"jax": "0.0.test"}]
    pomdp = rows[("locomotion-pomdp", "hopper-medium [pomdp=last2_velocity]",
                  "diffusion/transformer/transformer")]
    assert pomdp["score_mean"] == pytest.approx(10.5)
    assert pomdp["score_stderr"] == pytest.approx(0.5)  # std 0.7071 / sqrt(2)
    assert rows[("locomotion-mdp", "hopper-medium", "diffusion/-/transformer")]["score_stderr"] \
        == pytest.approx(0.0)
    maze = rows[("compositional", "maze2d-umaze-dense [dense] [rotate30]",
                 "diffusion/transformer/transformer")]
    assert maze["num_seeds"] == 1 and maze["score_stderr"] is None  # undefined for one seed

    text = (tmp_path / "out" / "report.md").read_text()
    assert "| hopper-medium | diffusion/transformer/transformer | 63.3 +- 8.8 | 3 (0, 1, 2) | 2 |" \
        in text
    assert "99.0 +- n/a" in text and "jax 0.0.test" in text
    assert text.index("## locomotion-mdp") < text.index("## locomotion-pomdp")
    assert json.loads((tmp_path / "out" / "report.json").read_text())["rows"] == \
        json.loads(json.dumps(record["rows"]))
    for table in ("compositional", "locomotion-mdp", "locomotion-pomdp"):
        assert os.path.getsize(tmp_path / "out" / f"{table}.png") > 1000


def test_bad_inputs_are_named(tmp_path):
    with pytest.raises(report.ReportError, match="is not a directory"):
        report.find_runs([str(tmp_path / "missing")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(report.ReportError, match="no run"):
        report.find_runs([str(tmp_path / "empty")])
    _run(tmp_path / "a", "x", _config(0), [1.0])
    _run(tmp_path / "b", "x", _config(0), [2.0])
    with pytest.raises(report.ReportError, match="training seed listed twice"):
        report.write_report([str(tmp_path / "a"), str(tmp_path / "b")], str(tmp_path / "o"))
    _run(tmp_path / "c", "x", _config(0, data="ant-medium"), [1.0], score_mean=float("nan"))
    with pytest.raises(report.ReportError, match="score_mean is nan"):
        report.load_run(str(tmp_path / "c" / "x"))
    (tmp_path / "a" / "x" / "eval.json").write_text("{not json")
    with pytest.raises(report.ReportError, match="cannot read"):
        report.load_run(str(tmp_path / "a" / "x"))
    assert report.main([str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2


def test_mean_and_stderr():
    assert report.mean_and_stderr([1.0, 2.0, 3.0, 4.0]) == (
        pytest.approx(2.5), pytest.approx(np.std([1, 2, 3, 4], ddof=1) / 2))
    assert report.mean_and_stderr([7.0]) == (7.0, None)
    with pytest.raises(ValueError):
        report.mean_and_stderr([])


def test_dstacks_report_command(tmp_path):
    import subprocess
    import sys

    for seed in (0, 1):
        _run(tmp_path / "runs", f"seed_{seed}", _config(seed), [10.0 * (seed + 1)])
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run([sys.executable, "-m", "dstacks_jax.cli", "report",
                           str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--no-plots"],
                          capture_output=True, text=True, cwd=root, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "2 runs, 1 rows" in done.stdout
    assert "15.0 +- 5.0" in (tmp_path / "out" / "report.md").read_text()
    bad = subprocess.run([sys.executable, "-m", "dstacks_jax.cli", "report",
                          str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, cwd=root, timeout=300)
    assert bad.returncode == 2 and "is not a directory" in bad.stderr


def test_rsa_ordering_is_another_method(tmp_path):
    rsa = _config(0)
    rsa["stack"]["ordering"] = "rsa"
    sra = _config(1)
    sra["stack"]["ordering"] = "sra"
    _run(tmp_path, "rsa", rsa, [30.0])
    _run(tmp_path, "sra", sra, [40.0])
    _run(tmp_path, "before_the_option", _config(2), [50.0])
    record = report.write_report([str(tmp_path)], str(tmp_path / "out"))
    methods = {r["method"]: r["seeds"] for r in record["rows"]}
    assert methods == {"diffusion/transformer/transformer [order RSA]": [0],
                       "diffusion/transformer/transformer": [1, 2]}


def test_method_is_labelled_by_the_planner_settings_the_evaluation_used(tmp_path):
    # A checkpoint trained with progressive conditioning and evaluated without it (dstacks
    # evaluate with --config.stack.progressive_goal_rate=0.0) is not a progressive run.
    trained = _config(0)
    trained["stack"].update(goal_inpaint=True, progressive_goal_rate=0.5, goal_hold_radius=0.5)
    _run(tmp_path, "as_trained", trained, [30.0])
    _run(tmp_path, "evaluated_without_schedule", trained, [20.0],
         planner={"goal_inpaint": True, "progressive_goal_rate": 0.0, "goal_hold_radius": 0.0})
    _run(tmp_path, "evaluated_without_hold", trained, [25.0],
         planner={"goal_hold_radius": 0.0})
    methods = {os.path.basename(r["dir"]): r["method"]
               for r in map(report.load_run, report.find_runs([str(tmp_path)]))}
    assert methods == {"as_trained": "diffusion/transformer/transformer [progressive, goal hold]",
                       "evaluated_without_schedule": "diffusion/transformer/transformer",
                       "evaluated_without_hold": "diffusion/transformer/transformer "
                                                 "[progressive]"}


def test_locomotion_rows_say_how_many_episodes_lasted_and_the_return_per_step(tmp_path):
    # Seed 0: one episode stands for all 1,000 steps (return 1,000), one falls at step 100
    # (return 300); seed 1: both fall. A Maze2D run gets no such numbers.
    _run(tmp_path, "seed_0", _config(0), [31.0, 9.0], lengths=[1000, 100],
         returns=[1000.0, 300.0])
    _run(tmp_path, "seed_1", _config(1), [5.0, 5.0], lengths=[50, 50], returns=[100.0, 150.0])
    _run(tmp_path, "maze", _config(2, data="maze2d-umaze"), [50.0], lengths=[300],
         returns=[10.0])
    rows = {r["table"]: r for r in report.write_report([str(tmp_path)], str(tmp_path / "out"),
                                                        plots=False)["rows"]}
    hopper = rows["locomotion-mdp"]
    assert hopper["full_length_fraction"] == pytest.approx((0.5 + 0.0) / 2)
    assert hopper["return_per_step"] == pytest.approx(((1.0 + 3.0) / 2 + (2.0 + 3.0) / 2) / 2)
    assert rows["maze2d"]["full_length_fraction"] is None


def test_compute_minutes_count_a_multi_seed_program_once(tmp_path):
    # Two seeds trained and evaluated in one program (each records the program's clock) and a
    # third run alone; a fourth cell's seed has no metrics.jsonl, so its minutes are unknown.
    metrics = lambda seconds: "".join(json.dumps(r) + "\n" for r in [
        {"step": 100, "steps_per_second": 1.0, "elapsed_s": seconds / 2},
        {"step": 200, "steps_per_second": 1.0, "elapsed_s": seconds}])
    for seed in (0, 1):
        d = _run(tmp_path / "shared", f"seed_{seed}", _config(seed), [10.0],
                 wall_time_s=300.0, seeds_in_rollout=2)
        (d / "metrics.jsonl").write_text(metrics(1200.0))
    d = _run(tmp_path / "shared", "seed_2", _config(2), [10.0], wall_time_s=60.0)
    (d / "metrics.jsonl").write_text(metrics(600.0))
    _run(tmp_path / "unknown", "seed_0", _config(0, data="walker2d-medium"), [1.0],
         wall_time_s=60.0)
    rows = {r["dataset"]: r for r in report.write_report([str(tmp_path)], str(tmp_path / "o"),
                                                          plots=False)["rows"]}
    assert rows["hopper-medium"]["train_minutes"] == pytest.approx((1200 + 600) / 60)
    assert rows["hopper-medium"]["eval_minutes"] == pytest.approx((300 + 60) / 60)
    assert rows["walker2d-medium"]["train_minutes"] is None
    assert rows["walker2d-medium"]["eval_minutes"] == pytest.approx(1.0)


def test_an_unreadable_training_time_is_named(tmp_path):
    d = _run(tmp_path, "seed_0", _config(0), [10.0], wall_time_s=60.0)
    (d / "metrics.jsonl").write_text(json.dumps({"step": 100}) + "\n")  # no steps_per_second
    with pytest.raises(report.ReportError, match="seed_0: cannot read its training time"):
        report.load_run(str(d))
