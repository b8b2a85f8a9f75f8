"""tools/reproduction_tables.py: cells from run directories, the claims' verdicts, up-to-date
committed tables."""

import json
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tools"))

import reproduction_tables as rt  # noqa: E402


def _stack_config(progressive: float, hold: float) -> dict:
    module = lambda kind: {"kind": kind, "unet": {"dim": 32, "dim_mults": [1, 2, 4]}}
    return {"stack": {"observation": module("diffusion"), "reward": module("transformer"),
                      "action": module("transformer"), "use_reward": True, "goal_inpaint": True,
                      "progressive_goal_rate": progressive, "goal_hold_radius": hold},
            "train": {"steps": 1500, "batch_size": 32},
            "data": {"name": "maze2d-umaze"}, "env": {"name": "maze2d-umaze"}}


def _write_run(path: str, config: dict, seed: int, score: float, left: float | None) -> None:
    os.makedirs(path)
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump(dict(config, seed=seed), f)
    evaluation = {"score_mean": score, "num_episodes": 15, "eval_seed": 1000, "device": "cpu",
                  "versions": {"jax": "0.10.2"}}
    if left is not None:
        evaluation["goal_reaching"] = {"arrived_fraction": 1.0, "left_fraction": left}
    with open(os.path.join(path, "eval.json"), "w") as f:
        json.dump(evaluation, f)


def _cells(tmp_path, scores: dict[str, tuple[list[float], float | None]]) -> str:
    runs = tmp_path / "runs"
    configs = {"stack": _stack_config(0.1, 0.5),
               "stack_progressive_only": _stack_config(0.1, 0.0),
               "stack_no_goal_schedule": _stack_config(0.0, 0.0),
               "bc": {"method": "bc", "method_config": {"batch_size": 256},
                      "train": {"steps": 1500}, "data": {"name": "maze2d-umaze"},
                      "env": {"name": "maze2d-umaze"}}}
    for key, (values, left) in scores.items():
        for seed, value in enumerate(values):
            _write_run(str(runs / "maze2d" / "maze2d-umaze" / key / f"seed_{seed}"),
                       configs[key], seed, value, left)
    return str(runs)


def _claims(record: dict) -> dict:
    return {c["claim"]: c["status"] for c in record["claims"]}


def test_claims_held_and_not_held(tmp_path):
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                             "stack_progressive_only": ([70.0, 80.0, 90.0], 0.5),
                             "stack_no_goal_schedule": ([60.0, 70.0, 80.0], 0.6),
                             "bc": ([60.0, 62.0, 64.0], 0.2)})
    table = rt.TABLES[0]
    text, record = rt.render(table, rt.table_cells(table, runs))
    claims = _claims(record)
    assert claims["Decision Stacks beats BC on every dataset"] == "held"
    assert claims["progressive conditioning removes the Maze2D detour"] == "did not hold"
    assert claims["goal hold (ours) removes the Maze2D detour"] == "held"
    assert "| maze2d-umaze | 100.0 +- 5.8 | 80.0 +- 5.8 | 70.0 +- 5.8 | 62.0 +- 1.2 |" in text
    assert "not run" not in text.split("## The paper's claims")[0]


def test_claim_fails_when_bc_wins_and_missing_columns_are_not_run(tmp_path):
    runs = _cells(tmp_path, {"stack": ([50.0, 55.0, 52.0], 0.0), "bc": ([60.0, 62.0, 61.0], None)})
    table = rt.TABLES[0]
    _, record = rt.render(table, rt.table_cells(table, runs))
    claims = _claims(record)
    assert claims["Decision Stacks beats BC on every dataset"] == "did not hold"
    assert claims["progressive conditioning removes the Maze2D detour"] == "not run"


def test_collect_copies_small_files_only(tmp_path):
    work = tmp_path / "work"
    seed_dir = work / "maze2d" / "maze2d-umaze" / "bc" / "seed_0"
    _write_run(str(seed_dir), {"method": "bc", "env": {"name": "maze2d-umaze"},
                               "data": {"name": "maze2d-umaze"}}, 0, 60.0, None)
    (seed_dir / "checkpoints").mkdir()
    (seed_dir / "metrics.jsonl").write_text("{}\n")
    unfinished = work / "maze2d" / "maze2d-umaze" / "dd" / "seed_0"
    unfinished.mkdir(parents=True)
    runs = tmp_path / "runs"
    copied = rt.collect(str(work), str(runs))
    assert copied == [str(runs / "maze2d" / "maze2d-umaze" / "bc")]
    assert sorted(os.listdir(runs / "maze2d" / "maze2d-umaze" / "bc" / "seed_0")) == [
        "config.json", "eval.json", "metrics.jsonl"]
    cell = json.loads((runs / "maze2d" / "maze2d-umaze" / "bc" / "cell.json").read_text())
    assert "experiments/baselines.py:bc,maze2d-umaze,budget=cpu" in cell["command"]
    assert cell["devices"] == ["cpu"]  # where the run evaluated, from its eval.json
    # Collecting again leaves an unchanged cell alone; a changed run is copied again.
    assert rt.collect(str(work), str(runs)) == []
    (seed_dir / "metrics.jsonl").write_text("{}\n{}\n")
    assert rt.collect(str(work), str(runs)) == [str(runs / "maze2d" / "maze2d-umaze" / "bc")]
    assert (runs / "maze2d" / "maze2d-umaze" / "bc" / "seed_0" / "metrics.jsonl").read_text() \
        == "{}\n{}\n"


def test_committed_tables_are_up_to_date():
    runs_dir = os.path.join(ROOT, rt.RUNS_DIR)
    if not os.path.isdir(runs_dir):
        pytest.skip("no committed reproduction runs")
    assert rt.check(runs_dir, os.path.join(ROOT, rt.OUT_DIR)) == []


def test_cells_with_too_few_seeds_are_marked_and_test_no_claim(tmp_path):
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0), "bc": ([95.0], None)})
    table = rt.TABLES[0]
    text, record = rt.render(table, rt.table_cells(table, runs))
    assert "95.0 +- n/a (1 seed: too few)" in text
    assert _claims(record)["Decision Stacks beats BC on every dataset"] == "not run"


def test_leaving_the_goal_fails_the_detour_claim_without_a_comparison_cell(tmp_path):
    runs = _cells(tmp_path, {"stack_progressive_only": ([70.0, 80.0, 90.0], 1.0)})
    table = rt.TABLES[0]
    _, record = rt.render(table, rt.table_cells(table, runs))
    assert _claims(record)["progressive conditioning removes the Maze2D detour"] == "did not hold"


def _cell(score: float, sha256: str | None = "a" * 64, device: str = "cpu",
          arrays: str | None = None) -> dict:
    files = [] if sha256 is None else [{"sha256": sha256, "episodes": 100,
                                        "arrays_sha256": arrays}]
    return {"score_mean": score, "score_stderr": 1.0, "num_seeds": 3, "data_files": files,
            "data_unrecorded": 0 if files else 3, "devices": [device]}


def test_baseline_checks_compare_with_the_behaviour_policy_and_bc():
    names = {"bc": "BC", "iql": "IQL"}
    near = rt.near_behaviour("bc", "-medium", names, behaviour=lambda d: 24.9)
    assert near({("hopper-medium", "bc"): _cell(30.0)})[0] == "held"
    assert near({("hopper-medium", "bc"): _cell(40.0)})[0] == "did not hold"
    # A replay dataset (many policies) is not checked.
    assert near({("hopper-medium", "bc"): _cell(30.0),
                 ("hopper-medium-replay", "bc"): _cell(60.0)})[0] == "held"
    assert rt.near_behaviour("bc", "-medium", names, behaviour=lambda d: None)(
        {("hopper-medium", "bc"): _cell(30.0)})[0] == "not run"
    at_least = rt.at_least_on("iql", "bc", "-medium-replay", names)
    replay = {("hopper-medium-replay", "bc"): _cell(10.0)}
    assert at_least({**replay, ("hopper-medium-replay", "iql"): _cell(10.0)})[0] == "held"
    assert at_least({**replay, ("hopper-medium-replay", "iql"): _cell(9.0)})[0] \
        == "did not hold"
    # Only medium-replay datasets count.
    assert at_least({("hopper-medium", "bc"): _cell(10.0),
                     ("hopper-medium", "iql"): _cell(1.0)})[0] == "not run"


def test_behaviour_score_reads_the_committed_dataset_summary():
    score = rt.behaviour_score("hopper-medium")
    if score is None:
        pytest.skip("no committed hopper-medium summary")
    assert 0.0 < score < 100.0
    assert rt.behaviour_score("no-such-dataset") is None


def _record_data(runs: str, key: str, seed: int, sha256: str, episodes: int) -> None:
    path = os.path.join(runs, "maze2d", "maze2d-umaze", key, f"seed_{seed}", "data.json")
    with open(path, "w") as f:
        json.dump({"sha256": sha256, "episodes": episodes, "steps": 1000}, f)


def test_the_training_data_of_each_cell_is_shown_and_mixed_files_are_flagged(tmp_path,
                                                                            monkeypatch):
    monkeypatch.setattr(rt, "summarised_file_hashes",
                        lambda: frozenset({"a" * 12, "b" * 12}))
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                             "bc": ([60.0, 62.0, 64.0], 0.2)})
    for seed in range(3):
        _record_data(runs, "stack", seed, "a" * 64, 100)
    table = rt.TABLES[0]
    text, _ = rt.render(table, rt.table_cells(table, runs))
    assert "| maze2d-umaze | aaaaaaaaaaaa (100 episodes) | not recorded |" in text
    assert "different files" not in text
    for seed in range(3):
        _record_data(runs, "bc", seed, "b" * 64, 101)
    text, _ = rt.render(table, rt.table_cells(table, runs))
    assert "maze2d-umaze: its cells trained on different data" in text
    for seed in range(3):
        _record_data(runs, "bc", seed, "b" * 64, 100)  # same episodes, other bytes
    text, _ = rt.render(table, rt.table_cells(table, runs))
    assert "different data" not in text and "2 files with the same number of episodes" in text
    _record_data(runs, "bc", 0, "a" * 64, 100)  # one cell whose seeds used different files
    os.remove(os.path.join(runs, "maze2d", "maze2d-umaze", "bc", "seed_2", "data.json"))
    text, _ = rt.render(table, rt.table_cells(table, runs))
    assert ("| maze2d-umaze | aaaaaaaaaaaa (100 episodes) | aaaaaaaaaaaa (100 episodes); "
            "bbbbbbbbbbbb (100 episodes); 1 seed(s) not recorded |") in text


def test_files_without_a_committed_summary_are_marked(tmp_path):
    summaries = os.path.join(ROOT, rt.TABLE_DATASET_SUMMARIES)
    name = sorted(n for n in os.listdir(summaries) if n.endswith(".json"))[0]
    with open(os.path.join(summaries, name)) as f:
        summarised = json.load(f)["sha256"]
    assert summarised[:12] in rt.summarised_file_hashes()
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                             "bc": ([60.0, 62.0, 64.0], 0.2)})
    for seed in range(3):
        _record_data(runs, "stack", seed, summarised, 100)
        _record_data(runs, "bc", seed, "c" * 64, 100)
    table = rt.TABLES[0]
    text, _ = rt.render(table, rt.table_cells(table, runs))
    assert (f"| maze2d-umaze | {summarised[:12]} (100 episodes) | "
            "cccccccccccc (100 episodes; no summary) |") in text


def test_each_cell_states_its_compute_minutes_and_devices(tmp_path):
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                             "bc": ([60.0, 62.0, 64.0], 0.2)})
    for key, seconds, wall, sharing in (("stack", 1800.0, 600.0, 3), ("bc", 30.0, 6.0, 1)):
        for seed in range(3):
            run = os.path.join(runs, "maze2d", "maze2d-umaze", key, f"seed_{seed}")
            with open(os.path.join(run, "metrics.jsonl"), "w") as f:
                f.write(json.dumps({"step": 1500, "steps_per_second": 1.0,
                                    "elapsed_s": seconds}) + "\n")
            with open(os.path.join(run, "eval.json")) as f:
                evaluation = json.load(f)
            evaluation.update(wall_time_s=wall, seeds_in_rollout=sharing,
                              device="NVIDIA H100 80GB HBM3" if key == "stack" else "cpu")
            with open(os.path.join(run, "eval.json"), "w") as f:
                json.dump(evaluation, f)
    table = rt.TABLES[0]
    text, _ = rt.render(table, rt.table_cells(table, runs))
    # the stack: one 3-seed program of 30 + 10 minutes; BC: three runs of 0.5 + 0.1 minutes
    assert "| maze2d-umaze | 30 + 10 min (H100) | 1.5 + 0.3 min (CPU) |" in text


def test_the_ordering_ablation_compares_the_papers_order_with_rewards_first():
    table = next(t for t in rt.TABLES if t.name == "locomotion-mdp")
    assert "ordering=rsa" in next(c for c in table.columns if c.key == "stack_rsa").command
    claim = next(c for c in table.claims if c.text.startswith("ordering S, R, A"))
    assert claim.check({("hopper-medium", "stack"): _cell(20.0)})[0] == "not run"
    cells = {("hopper-medium", "stack"): _cell(20.0), ("hopper-medium", "stack_rsa"): _cell(25.0)}
    assert claim.check(cells)[0] == "did not hold"
    cells[("hopper-medium", "stack_rsa")] = _cell(15.0)
    assert claim.check(cells) == ("held", "average over hopper-medium: 20.0 vs 15.0; "
                                  "difference +5.0 +- 1.4")
    cells[("hopper-medium", "stack_rsa")] = _cell(19.0)  # 1.0 apart: within 1.4
    assert claim.check(cells) == ("held", "average over hopper-medium: 20.0 vs 19.0; difference "
                                  "+1.0 +- 1.4 (within one standard error: a weak verdict)")


@pytest.mark.parametrize("table_name", ["locomotion-mdp", "locomotion-pomdp"])
def test_the_ablation_claims_compare_only_cells_trained_on_the_same_data(table_name):
    table = next(t for t in rt.TABLES if t.name == table_name)
    claim = next(c for c in table.claims if c.text == "reward modelling helps")
    cells = {("hopper-medium", "stack"): _cell(20.0),
             ("hopper-medium", "stack_no_reward"): _cell(10.0),
             # another file (another machine generated it): left out, though it would flip it
             ("walker2d-medium", "stack"): _cell(0.0),
             ("walker2d-medium", "stack_no_reward"): _cell(50.0, sha256="b" * 64)}
    status, why = claim.check(cells)
    assert status == "held"
    assert why.startswith("average over hopper-medium: 20.0 vs 10.0")
    assert why.endswith("left out, trained on different files or devices: walker2d-medium")
    # A file unrecorded: counted when both cells trained on one device, and said so.
    cells[("walker2d-medium", "stack")] = _cell(0.0, sha256=None)
    cells[("walker2d-medium", "stack_no_reward")] = _cell(50.0)
    status, why = claim.check(cells)
    assert status == "did not hold" and "hopper-medium, walker2d-medium: 10.0 vs 30.0" in why
    assert why.endswith("a file unrecorded but both trained on the same device: walker2d-medium")
    cells[("walker2d-medium", "stack_no_reward")] = _cell(50.0, device="NVIDIA H200")
    assert claim.check(cells)[0] == "held"
    del cells[("hopper-medium", "stack_no_reward")]
    assert claim.check(cells)[0] == "not run"


def test_files_holding_the_same_arrays_count_as_the_same_data(tmp_path):
    table = next(t for t in rt.TABLES if t.name == "locomotion-mdp")
    claim = next(c for c in table.claims if c.text == "reward modelling helps")
    # two files of other bytes but the same arrays (metadata rewritten): compared
    cells = {("hopper-medium", "stack"): _cell(20.0, arrays="c" * 12),
             ("hopper-medium", "stack_no_reward"): _cell(10.0, sha256="b" * 64,
                                                         arrays="c" * 12)}
    assert claim.check(cells)[0] == "held"
    # other arrays, or a record without the arrays' hash and another file: left out
    for arrays in ("d" * 12, None):
        cells[("hopper-medium", "stack_no_reward")] = _cell(10.0, sha256="b" * 64, arrays=arrays)
        assert claim.check(cells)[0] == "not run"
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                             "bc": ([60.0, 62.0, 64.0], 0.2)})
    for key, sha in (("stack", "a"), ("bc", "b")):
        for seed in range(3):
            path = os.path.join(runs, "maze2d", "maze2d-umaze", key, f"seed_{seed}", "data.json")
            with open(path, "w") as f:
                json.dump({"sha256": sha * 64, "episodes": 100, "arrays_sha256": "e" * 64}, f)
    maze = rt.TABLES[0]
    text, _ = rt.render(maze, rt.table_cells(maze, runs))
    assert "hold the same arrays (arrays sha256 eeeeeeeeeeee): only their metadata" in text


def test_goal_schedule_variants_evaluate_copies_of_the_stack_cell():
    maze = next(t for t in rt.TABLES if t.name == "maze2d")
    columns = {c.key: c for c in maze.columns}
    for key in ("stack_progressive_only", "stack_no_goal_schedule"):
        command = maze.command(columns[key], "maze2d-medium", "W")
        assert "cp -r W/maze2d-medium/stack/seed_$s/checkpoints" in command
        assert "dstacks evaluate" in command and "dstacks run" not in command
        assert command.endswith(f"--workdir W/maze2d-medium/{key}")


def _missing(tmp_path, runs: str, work: str) -> list[str]:
    return rt.missing_commands(work, runs, only_tables=("maze2d",), only_datasets=("maze2d-umaze",))


def test_missing_lists_cells_with_too_few_seeds_one_job_per_line(tmp_path):
    # stack (3 seeds) and its variants are complete; bc has 2 seeds, so it is not.
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                             "stack_progressive_only": ([70.0, 80.0, 90.0], 0.5),
                             "stack_no_goal_schedule": ([60.0, 70.0, 80.0], 0.6),
                             "bc": ([60.0, 62.0], None)})
    work = str(tmp_path / "work")
    lines = _missing(tmp_path, runs, work)
    keys = [line.split("--workdir ")[-1] for line in lines]
    assert not any(k.endswith("/stack") or "/stack_progressive_only" in k
                   or "/stack_no_goal_schedule" in k for k in keys)
    # a baseline's seeds are separate jobs, each with its own seed and work dir
    bc = [line for line in lines if "baselines.py:bc," in line]
    assert bc == [f"dstacks run --config experiments/baselines.py:bc,maze2d-umaze,budget=cpu "
                  f"--config.seed={s} --workdir {work}/maze2d/maze2d-umaze/bc/seed_{s}"
                  for s in range(3)]
    # the MLP-action stack is missing with its variants: one line trains it, then evaluates them
    mlp = [line for line in lines if "--workdir " + work + "/maze2d/maze2d-umaze/stack_mlp " in line]
    assert len(mlp) == 1 and mlp[0].index("stack_mlp_progressive_only") < \
        mlp[0].index("stack_mlp_no_goal_schedule")
    assert not any("stack_mlp_progressive_only" in line for line in lines if line not in mlp)


def test_a_missing_variant_retrains_its_source_unless_the_work_root_holds_checkpoints(tmp_path):
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                             "bc": ([60.0, 62.0, 61.0], None)})
    work = tmp_path / "work"
    lines = _missing(tmp_path, runs, str(work))
    chained = [line for line in lines if "stack_progressive_only" in line]
    assert len(chained) == 1 and chained[0].startswith(
        "dstacks run --config experiments/maze2d.py:umaze,budget=cpu --seeds 0,1,2 --workdir")
    assert "stack_no_goal_schedule" in chained[0]
    for seed in range(3):
        run = work / "maze2d" / "maze2d-umaze" / "stack" / f"seed_{seed}"
        (run / "checkpoints").mkdir(parents=True)
        lines = _missing(tmp_path, runs, str(work))  # seeds without eval.json are not finished
        assert len([line for line in lines if "stack_progressive_only" in line]) == 1
        (run / "eval.json").write_text("{}")
    lines = _missing(tmp_path, runs, str(work))
    variants = [line for line in lines if "stack_progressive_only" in line
                or "stack_no_goal_schedule" in line]
    assert len(variants) == 2 and not any(line.startswith("dstacks run") for line in variants)


def _write_training_log(run_dir, loss: float, seconds: float = 1.0) -> None:
    with open(os.path.join(run_dir, "metrics.jsonl"), "w") as f:
        for step in (100, 200):
            f.write(json.dumps({"step": step, "train/observation/loss": loss / step,
                                "elapsed_s": seconds * step, "steps_per_second": 1 / seconds})
                    + "\n")


def _stack_lines(lines: list[str]) -> list[str]:
    """The lines that run the (transformer-action) stack cell or its goal-schedule variants."""
    marks = ("maze2d-umaze/stack ", "maze2d-umaze/stack/", "maze2d-umaze/stack_progressive_only",
             "maze2d-umaze/stack_no_goal_schedule")
    return [line for line in lines if any(mark in line for mark in marks)]


def test_a_retrained_source_takes_every_variant_along_committed_ones_too(tmp_path):
    # stack_progressive_only is committed, stack_no_goal_schedule is not: the stack retrains
    # (work holds no checkpoints of it), so both variants must follow the new training.
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                             "stack_progressive_only": ([70.0, 80.0, 90.0], 0.5),
                             "bc": ([60.0, 62.0, 61.0], None)})
    lines = _missing(tmp_path, runs, str(tmp_path / "work"))
    chained = _stack_lines(lines)
    assert len(chained) == 1 and chained[0].startswith("dstacks run")
    assert "stack_progressive_only" in chained[0] and "stack_no_goal_schedule" in chained[0]


def test_a_variant_evaluated_from_another_training_is_rejected_and_listed(tmp_path):
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                             "stack_progressive_only": ([70.0, 80.0, 90.0], 0.5),
                             "stack_no_goal_schedule": ([60.0, 70.0, 80.0], 0.6)})
    cell = os.path.join(runs, "maze2d", "maze2d-umaze")
    for seed in range(3):
        # the same training logged at other speeds (another machine, a resumed run) is the same
        _write_training_log(os.path.join(cell, "stack", f"seed_{seed}"), 1.0, seconds=1.0)
        for key in ("stack_progressive_only", "stack_no_goal_schedule"):
            _write_training_log(os.path.join(cell, key, f"seed_{seed}"), 1.0, seconds=3.0)
    maze = rt.TABLES[0]
    rt.table_cells(maze, runs)
    assert not _stack_lines(_missing(tmp_path, runs, str(tmp_path / "work")))
    # the stack cell retrained and collected alone: its variants are stale
    _write_training_log(os.path.join(cell, "stack", "seed_1"), 2.0)
    with pytest.raises(rt.report.ReportError, match=r"stack_progressive_only: seed_1 evaluated "
                                                    r"another training than stack/"):
        rt.table_cells(maze, runs)
    chained = _stack_lines(_missing(tmp_path, runs, str(tmp_path / "work")))
    assert len(chained) == 1 and chained[0].startswith("dstacks run")
    assert "stack_progressive_only" in chained[0] and "stack_no_goal_schedule" in chained[0]


def test_the_command_reports_a_run_that_does_not_belong_without_a_traceback(tmp_path, capsys):
    runs = tmp_path / "root" / rt.RUNS_DIR / "maze2d"
    os.makedirs(runs.parent)
    _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                      "stack_progressive_only": ([70.0, 80.0, 90.0], 0.5)})
    os.rename(tmp_path / "runs" / "maze2d", runs)
    cell = runs / "maze2d-umaze"
    _write_training_log(str(cell / "stack" / "seed_0"), 1.0)
    _write_training_log(str(cell / "stack_progressive_only" / "seed_0"), 2.0)
    assert rt.main(["--root", str(tmp_path / "root")]) == 2
    assert "seed_0 evaluated another training than stack/" in capsys.readouterr().err


def test_a_source_finished_in_the_work_root_reruns_its_committed_variants_until_collected(
        tmp_path):
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                             "stack_progressive_only": ([70.0, 80.0, 90.0], 0.5),
                             "stack_no_goal_schedule": ([60.0, 70.0, 80.0], 0.6)})
    work = tmp_path / "work"
    new_stack = work / "maze2d" / "maze2d-umaze" / "stack"
    for seed in range(3):
        _write_run(str(new_stack / f"seed_{seed}"), _stack_config(0.1, 0.5), seed, 95.0, 0.0)
        (new_stack / f"seed_{seed}" / "checkpoints").mkdir()
    variants = _stack_lines(_missing(tmp_path, runs, str(work)))
    # evaluation only, from the new training's checkpoints
    assert len(variants) == 2 and not any("dstacks run" in line for line in variants)
    rt.collect(str(work), runs, rt.TABLES[:1])
    assert not _stack_lines(_missing(tmp_path, runs, str(work)))


def test_collect_refuses_to_split_a_source_from_its_variants(tmp_path):
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0),
                             "stack_progressive_only": ([70.0, 80.0, 90.0], 0.5)})
    committed = os.path.join(runs, "maze2d", "maze2d-umaze")
    work = tmp_path / "work"
    retrained = work / "maze2d" / "maze2d-umaze"
    for seed in range(3):
        for key in ("stack", "stack_progressive_only"):
            _write_training_log(os.path.join(committed, key, f"seed_{seed}"), 1.0)
        _write_run(str(retrained / "stack" / f"seed_{seed}"), _stack_config(0.1, 0.5), seed,
                   95.0, 0.0)
        _write_training_log(str(retrained / "stack" / f"seed_{seed}"), 2.0)
    before = open(os.path.join(committed, "stack", "seed_0", "eval.json")).read()
    with pytest.raises(rt.report.ReportError, match="stack_progressive_only .* nothing was copied"):
        rt.collect(str(work), runs, rt.TABLES[:1])
    assert open(os.path.join(committed, "stack", "seed_0", "eval.json")).read() == before
    for seed in range(3):  # the variant evaluated from the new training: both are collected
        _write_run(str(retrained / "stack_progressive_only" / f"seed_{seed}"),
                   _stack_config(0.1, 0.0), seed, 85.0, 0.4)
        _write_training_log(str(retrained / "stack_progressive_only" / f"seed_{seed}"), 2.0)
    assert len(rt.collect(str(work), runs, rt.TABLES[:1])) == 2
    rt.table_cells(rt.TABLES[0], runs)


def test_collect_refuses_a_retrained_grid_source_without_its_assembled_cells(tmp_path):
    grid = next(t for t in rt.TABLES if t.name == "arch-grid")
    by_sources = {c.key: rt._source_columns(c, grid.columns) for c in grid.columns}
    assembled = next(key for key, sources in by_sources.items() if len(sources) > 1)
    source = by_sources[assembled][0].key
    runs, work = tmp_path / "runs", tmp_path / "work"
    for seed in range(3):
        _finished_run(runs / "arch-grid" / "hopper-medium" / assembled / f"seed_{seed}")
        _finished_run(work / "arch-grid" / "hopper-medium" / source / f"seed_{seed}")
    with pytest.raises(rt.report.ReportError, match=f"keep {assembled}, assembled"):
        rt.collect(str(work), str(runs), [grid])
    assert not (runs / "arch-grid" / "hopper-medium" / source).exists()
    for seed in range(3):  # re-assembled from the new source: both are collected
        run = work / "arch-grid" / "hopper-medium" / assembled / f"seed_{seed}"
        _finished_run(run)
        (run / "eval.json").write_text('{"score_mean": 1.0}')  # not the committed run's bytes
    assert len(rt.collect(str(work), str(runs), [grid])) == 2


def test_missing_rejects_an_unknown_table_or_dataset(capsys):
    for flag in (["--table", "maze3d"], ["--dataset", "hopper-easy"]):
        with pytest.raises(SystemExit):
            rt.main(["--missing", "/tmp/work", *flag])
        assert "unknown table or dataset" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        rt.main(["--table", "maze2d"])


def test_the_architecture_grid_claims_and_its_grid_view():
    table = next(t for t in rt.TABLES if t.name == "arch-grid")
    assert len(table.columns) == 18 and len({c.key for c in table.columns}) == 18
    mixed, mlp = table.claims
    key = rt.grid_key
    cells = {("hopper-medium", key("diffusion", "diffusion", "diffusion")): _cell(50.0),
             ("hopper-medium", key("transformer", "transformer", "transformer")): _cell(40.0)}
    assert mixed.check(cells)[0] == "not run"  # no mixed stack yet
    cells[("hopper-medium", key("diffusion", "transformer", "diffusion"))] = _cell(55.0)
    status, why = mixed.check(cells)
    assert status == "held" and "diffusion / transformer / diffusion 55.0" in why
    cells[("hopper-medium", key("transformer", "transformer", "transformer"))] = _cell(60.0)
    assert mixed.check(cells)[0] == "did not hold"
    assert mlp.check(cells)[0] == "not run"  # no pair has all three action kinds
    for action, score in (("diffusion", 30.0), ("transformer", 35.0), ("mlp", 20.0)):
        cells[("hopper-medium", key("transformer", "mlp", action))] = _cell(score)
    assert mlp.check(cells) == ("held", "average over 1 (observation, reward) pair(s): "
                                "diffusion action 30.0, transformer action 35.0, mlp action 20.0")
    cells[("hopper-medium", key("transformer", "mlp", "mlp"))] = _cell(32.0)
    assert mlp.check(cells)[0] == "did not hold"
    view = table.view(cells)
    assert "| transformer / mlp | 30.0 +- 1.0 | 35.0 +- 1.0 | 32.0 +- 1.0 |" in view
    assert "| diffusion / mlp | not run | not run | not run |" in view


def test_the_architecture_grid_trains_three_stacks_and_assembles_the_other_cells():
    table = next(t for t in rt.TABLES if t.name == "arch-grid")
    columns = {c.key: c for c in table.columns}
    trained = [k for k, c in columns.items() if c.command.startswith("dstacks run")]
    assert trained == ["diffusion_diffusion_diffusion", "diffusion_mlp_mlp",
                       "transformer_transformer_transformer"]
    assert table.command(columns["diffusion_mlp_mlp"], "hopper-medium", "W") == (
        "dstacks run --config experiments/arch_grid.py:diffusion,mlp,mlp,budget=cpu "
        "--seeds 0,1,2 --workdir W/hopper-medium/diffusion_mlp_mlp")
    # Every other cell reads each role's module from a trained cell with that role's kind.
    for key, column in columns.items():
        if key in trained:
            continue
        command = table.command(column, "hopper-medium", "W")
        assert command.count("dstacks evaluate") == 1 and "dstacks run" not in command
        assert f"experiments/arch_grid.py:{key.replace('_', ',')},budget=cpu" in command
        for role, kind in zip(("observation", "reward", "action"), key.split("_")):
            source = next(t for t in trained if t.split("_")[("observation", "reward",
                                                                "action").index(role)] == kind)
            assert f"--{role}_checkpoint W/hopper-medium/{source}/seed_$s/checkpoints" in command


def _finished_run(path, checkpoints: bool = True) -> None:
    os.makedirs(path / "checkpoints" if checkpoints else path)
    (path / "eval.json").write_text("{}")


def test_missing_assembled_cells_wait_until_the_work_root_holds_all_their_sources(tmp_path):
    work = tmp_path / "work"
    grid = work / "arch-grid" / "hopper-medium"
    waiting: list[str] = []
    lines = rt.missing_commands(str(work), str(tmp_path / "runs"), only_tables=("arch-grid",),
                                waiting=waiting)
    assert len(lines) == 3 and all(line.startswith("dstacks run") for line in lines)
    assert len(waiting) == 15  # nothing committed under this runs folder
    for seed in range(3):  # two of the three sources finish
        for source in ("diffusion_diffusion_diffusion", "diffusion_mlp_mlp"):
            _finished_run(grid / source / f"seed_{seed}")
    waiting.clear()
    lines = rt.missing_commands(str(work), str(tmp_path / "runs"), only_tables=("arch-grid",),
                                waiting=waiting)
    # The cells with diffusion observations and no transformer module assemble now, seed by
    # seed; the rest still wait for the all-transformer stack, whose training is printed.
    ready = [line for line in lines if "dstacks evaluate" in line]
    # diffusion / {diffusion, mlp} / {diffusion, mlp} less the two trained: 2 cells x 3 seeds
    assert len(ready) == 2 * 3
    assert {line.split("--workdir ")[-1].split("/")[-2] for line in ready} == {
        "diffusion_diffusion_mlp", "diffusion_mlp_diffusion"}
    training = [line for line in lines if line.startswith("dstacks run")]
    assert len(training) == 1 and "transformer_transformer_transformer" in training[0]
    assert len(lines) == len(ready) + 1 and len(waiting) == 15 - 2
    for seed in range(3):
        _finished_run(grid / "transformer_transformer_transformer" / f"seed_{seed}")
    waiting.clear()
    lines = rt.missing_commands(str(work), str(tmp_path / "runs"), only_tables=("arch-grid",),
                                waiting=waiting)
    assert len(lines) == 15 * 3 and not waiting
    # An assembled cell evaluated in the work root (no checkpoints of its own) is done.
    for seed in range(3):
        _finished_run(grid / "diffusion_diffusion_mlp" / f"seed_{seed}", checkpoints=False)
    lines = rt.missing_commands(str(work), str(tmp_path / "runs"), only_tables=("arch-grid",))
    assert len(lines) == 14 * 3 and not any("/diffusion_diffusion_mlp/" in line for line in lines)


def test_a_grid_cell_with_other_module_kinds_is_rejected(tmp_path):
    table = next(t for t in rt.TABLES if t.name == "arch-grid")
    run = tmp_path / "runs" / "arch-grid" / "hopper-medium" / "diffusion_mlp_mlp"
    for seed in range(3):
        config = {"stack": {"observation": {"kind": "diffusion"}, "reward": {"kind": "mlp"},
                            "action": {"kind": "transformer"}},
                  "train": {"steps": 3000}, "data": {"name": "hopper-medium"},
                  "env": {"name": "hopper", "pomdp": "last2_velocity"}}
        _write_run(str(run / f"seed_{seed}"), config, seed, 10.0, None)
    with pytest.raises(rt.report.ReportError, match="not the column's"):
        rt.table_cells(table, str(tmp_path / "runs"))


def test_the_architecture_grid_table_covers_the_experiment_files_combinations():
    from dstacks_jax.experiment.spec import load_experiment_module

    grid = load_experiment_module(os.path.join(ROOT, "experiments", "arch_grid.py"))
    table = next(t for t in rt.TABLES if t.name == "arch-grid")
    assert [c.key for c in table.columns] == [rt.grid_key(*arg.split(","))
                                              for arg in grid.combinations()]


def test_the_pomdp_average_compares_methods_not_evaluation_settings():
    table = next(t for t in rt.TABLES if t.name == "locomotion-pomdp")
    claim = next(c for c in table.claims if c.text.endswith("best on the POMDP average"))
    cells = {(d, k): _cell(v) for d in ("hopper-medium", "walker2d-medium")
             for k, v in (("stack", 30.0), ("bc", 20.0), ("dd", 10.0))}
    # A re-evaluation of DD's checkpoints on one dataset neither competes nor narrows the average.
    cells[("walker2d-medium", "dd_release_target")] = _cell(90.0)
    status, why = claim.check(cells)
    assert status == "held"
    assert why.startswith("average over hopper-medium, walker2d-medium: DS 30.0, BC 20.0, DD 10.0")
    cells[("hopper-medium", "iql")] = _cell(50.0)
    cells[("walker2d-medium", "iql")] = _cell(40.0)
    assert claim.check(cells)[0] == "did not hold"


def test_a_per_seed_variant_follows_its_per_seed_source_seed_by_seed():
    table = next(t for t in rt.TABLES if t.name == "locomotion-mdp")
    lines = rt.missing_commands("W", "/nonexistent", tables=[table],
                                only_datasets=["walker2d-medium"])
    dd = [line for line in lines if "/dd/" in line or "/dd_release_target/" in line]
    assert len(dd) == 3  # DD's seed s, then its release-target evaluation of seed s
    for seed, line in enumerate(dd):
        train, evaluate = line.split(" && mkdir -p ")
        assert train == ("dstacks run --config experiments/baselines.py:dd,walker2d-medium,"
                         f"budget=cpu --config.seed={seed} --workdir "
                         f"W/locomotion-mdp/walker2d-medium/dd/seed_{seed}")
        assert "$s" not in evaluate and "for s in" not in evaluate
        assert evaluate.endswith(f"--workdir W/locomotion-mdp/walker2d-medium/"
                                 f"dd_release_target/seed_{seed}")
    # The stack's variants evaluate its three seeds of one program: one line with it.
    assert len([line for line in lines if "/stack_paper_target" in line]) == 1


def test_every_table_has_a_gpu_budget_twin_that_differs_only_in_budget():
    from dstacks_jax import paper_recipes

    assert rt.GPU_STEPS_FACTOR == paper_recipes.GPU_STEPS_FACTOR
    by_name = {t.name: t for t in rt.TABLES}
    for table in rt.CPU_TABLES:
        twin = by_name[f"{table.name}-gpu"]
        assert (twin.datasets, twin.columns, twin.claims) == (
            table.datasets, table.columns, table.claims)
        for dataset in table.datasets:
            for column in table.columns:
                cpu = table.command(column, dataset, "W")
                gpu = twin.command(column, dataset, "W")
                assert "budget=cpu" in cpu and "budget=gpu" not in cpu
                assert gpu == cpu.replace("budget=cpu", "budget=gpu")
    # Its cells go to their own folders, so collecting one budget never replaces the other's.
    lines = rt.missing_commands("W", "/nonexistent", only_tables=("maze2d-gpu",),
                                only_datasets=("maze2d-umaze",))
    assert lines and all("W/maze2d-gpu/maze2d-umaze/" in line and "budget=gpu" in line
                         and "budget=cpu" not in line for line in lines)


def test_the_multi_goal_table_evaluates_every_method_on_drawn_goals_and_rejects_other_runs(
        tmp_path):
    table = next(t for t in rt.TABLES if t.name == "maze2d-multigoal")
    assert [c.key for c in table.columns] == ["stack", "stack_mlp", "dd", "diffuser", "bc"]
    for column in table.columns:
        command = table.command(column, "maze2d-medium", "W")
        assert ("experiments/maze2d.py:medium,multi_goal=true,budget=cpu" in command
                if column.key.startswith("stack") else "--config.env.multi_goal=true" in command)
    runs = _cells(tmp_path, {"stack": ([90.0, 100.0, 110.0], 0.0), "bc": ([60.0, 62.0, 64.0], 0.2)})
    os.rename(os.path.join(runs, "maze2d"), os.path.join(runs, "maze2d-multigoal"))
    with pytest.raises(rt.report.ReportError, match="multi_goal=False"):
        rt.table_cells(table, runs)  # single-goal runs filed under the multi-goal table
    for path, _, files in os.walk(runs):
        if "config.json" in files:
            with open(os.path.join(path, "config.json")) as f:
                config = json.load(f)
            config["env"]["multi_goal"] = True
            with open(os.path.join(path, "config.json"), "w") as f:
                json.dump(config, f)
    _, record = rt.render(table, rt.table_cells(table, runs))
    assert _claims(record)["Decision Stacks beats BC on every dataset"] == "held"
