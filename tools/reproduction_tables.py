"""Builds results/reproduction/: the paper's tables at a stated budget, from committed runs.

    python tools/reproduction_tables.py --collect WORK_ROOT   # copy finished runs' small files in
    python tools/reproduction_tables.py                       # rewrite the tables from them
    python tools/reproduction_tables.py --check               # exit 1 if a table is out of date
    python tools/reproduction_tables.py --missing WORK_ROOT   # the commands of the cells not run

Each table cell is a folder of run directories, one per training seed:

    results/reproduction/runs/<table>/<dataset>/<column>/seed_<s>/{config.json, eval.json,
                                                                   metrics.jsonl}

(a multi-seed `dstacks run --seeds` work dir has exactly this layout, and each baseline seed is
run into its own seed_<s>/). `--collect` copies those three files of every finished run under
WORK_ROOT/<dataset>/<column>/ (checkpoints and logs stay behind) and records where they came from
in the cell's cell.json. Per table the tool writes <table>.md (the header gives the budget, the
devices, the library versions and the commands that regenerate every column), <table>.json and
<table>.png, and marks each of the paper's claims that the table can test "held" or "did not
hold" with the numbers (dstacks_jax.report gives the per-cell mean and standard error).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import filecmp
import functools
import glob
import json
import os
import re
import shutil
import sys
from typing import Callable, Iterable, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from dstacks_jax import report  # noqa: E402

OUT_DIR = os.path.join("results", "reproduction")
RUNS_DIR = os.path.join(OUT_DIR, "runs")
RUN_FILES = ("config.json", "data.json", "eval.json", "metrics.jsonl")
CELL_FILE = "cell.json"
# A Maze2D plan "removes the detour" when at most this fraction of the episodes that reached the
# goal left its radius again afterwards.
DETOUR_FREE_LEFT_FRACTION = 0.1
# A cell needs this many training seeds; one with fewer is shown, marked, and tests no claim.
MIN_SEEDS = 3


@dataclasses.dataclass(frozen=True)
class Column:
    key: str        # folder name of the cell
    label: str      # column header
    command: str    # regenerates one cell: {dataset}, {arg} (the experiment file's argument), {root}


@dataclasses.dataclass(frozen=True)
class Claim:
    text: str
    check: Callable[[dict], tuple[str, str]]  # cells -> ("held" | "did not hold" | "not run", why)


@dataclasses.dataclass(frozen=True)
class Table:
    name: str
    title: str
    budget: str
    datasets: tuple[str, ...]
    columns: tuple[Column, ...]
    claims: tuple[Claim, ...]
    arg: Callable[[str], str]  # dataset -> the experiment file's argument
    notes: tuple[str, ...] = ()  # printed under the claims
    # Checks of the baselines themselves (not the paper's claims), printed in their own section.
    checks: tuple[Claim, ...] = ()
    # Extra markdown lines after the main table, from the cells (e.g. a grid layout).
    view: Callable[[dict], list[str]] | None = None
    # What ARG stands for in the table's commands section.
    arg_help: str = ""
    # The experiment files' table budget every command of the table runs at (budget=...).
    budget_name: str = "cpu"
    # (column key, run directories) -> raises report.ReportError for a run that does not belong
    # in that column of this table (a wrong goal mode, other module kinds); None: no check.
    check_runs: Callable[[str, Sequence[str]], None] | None = None

    def command(self, column: Column, dataset: str, root: str, arg: str | None = None) -> str:
        """`column`'s command for one dataset of this table, into `root`; `arg` replaces the
        experiment argument of `dataset` (the commands section's placeholders)."""
        return column.command.format(dataset=dataset, root=root, budget=self.budget_name,
                                     arg=self.arg(dataset) if arg is None else arg)


def _fmt(cell: dict | None) -> str:
    if cell is None:
        return "not run"
    err = "n/a" if cell["score_stderr"] is None else f"{cell['score_stderr']:.1f}"
    seeds = cell["num_seeds"]
    short = f" ({seeds} seed{'s' if seeds > 1 else ''}: too few)" if seeds < MIN_SEEDS else ""
    return f"{cell['score_mean']:.1f} +- {err}{short}"


def _pairs(cells: dict, a: str, b: str) -> list[tuple[str, dict, dict]]:
    datasets = sorted({d for d, _ in cells})
    return [(d, cells[(d, a)], cells[(d, b)]) for d in datasets
            if (d, a) in cells and (d, b) in cells]


def beats_everywhere(a: str, b: str, names: dict) -> Callable[[dict], tuple[str, str]]:
    def check(cells):
        pairs = _pairs(cells, a, b)
        if not pairs:
            return "not run", f"no dataset has both {names[a]} and {names[b]}"
        status = "held" if all(x["score_mean"] > y["score_mean"] for _, x, y in pairs) \
            else "did not hold"
        return status, "; ".join(f"{d}: {_fmt(x)} vs {_fmt(y)}" for d, x, y in pairs)
    return check


def _one_file(cell: dict) -> dict | None:
    """The data record of the one dataset every seed of `cell` trained on, or None (unrecorded
    or mixed)."""
    files = cell.get("data_files") or []
    if len({f.get("arrays_sha256") or f["sha256"] for f in files}) != 1 \
            or cell.get("data_unrecorded"):
        return None
    return files[0]


def _same_data(x: dict, y: dict) -> str | None:
    """Whether cells `x` and `y` trained on the same data: "file" (the same recorded arrays,
    or where a record predates the arrays' hash, the same file), "device" (a file unrecorded,
    both cells trained on one and the same device: counted, and the claim's text names the
    dataset) or None (different or mixed files or devices)."""
    file_x, file_y = _one_file(x), _one_file(y)
    if file_x is not None and file_y is not None:
        if file_x.get("arrays_sha256") and file_y.get("arrays_sha256"):
            return "file" if file_x["arrays_sha256"] == file_y["arrays_sha256"] else None
        return "file" if file_x["sha256"] == file_y["sha256"] else None
    if len(x.get("devices", [])) == 1 and x["devices"] == y.get("devices"):
        return "device"
    return None


def average_at_least(a: str, b: str, names: dict, same_data: bool = False
                     ) -> Callable[[dict], tuple[str, str]]:
    """`a`'s average over the datasets with both cells is at least `b`'s. same_data: only the
    datasets where both cells trained on the same data count (`_same_data`; an ablation
    changes one design choice, and another file or device moves a cell at this budget as far as
    the effects measured), and the text names those left out."""
    def check(cells):
        pairs, left_out, by_device = _pairs(cells, a, b), [], []
        if same_data:
            kinds = {d: _same_data(x, y) for d, x, y in pairs}
            left_out = [d for d, kind in kinds.items() if kind is None]
            by_device = [d for d, kind in kinds.items() if kind == "device"]
            pairs = [p for p in pairs if kinds[p[0]] is not None]
        skipped = (f"; left out, trained on different files or devices: {', '.join(left_out)}"
                   if left_out else "")
        if by_device:
            skipped += (f"; a file unrecorded but both trained on the same device: "
                        f"{', '.join(by_device)}")
        if not pairs:
            return "not run", (f"no dataset has both {names[a]} and {names[b]}"
                               + (" on the same data" if same_data else "") + skipped)
        mean_a = sum(x["score_mean"] for _, x, _ in pairs) / len(pairs)
        mean_b = sum(y["score_mean"] for _, _, y in pairs) / len(pairs)
        status = "held" if mean_a >= mean_b else "did not hold"
        return status, (f"average over {', '.join(d for d, _, _ in pairs)}: "
                        f"{mean_a:.1f} vs {mean_b:.1f}" + _difference_noise(pairs) + skipped)
    return check


def _difference_noise(pairs: Sequence[tuple[str, dict, dict]]) -> str:
    """The difference of two averages of cells with its standard error (the cells' seeds are
    independent): a verdict on a difference within it is a weak one, and the text says so."""
    errors = [e for _, x, y in pairs for e in (x["score_stderr"], y["score_stderr"])]
    if any(e is None for e in errors):
        return ""
    difference = sum(x["score_mean"] - y["score_mean"] for _, x, y in pairs) / len(pairs)
    stderr = sum(e * e for e in errors) ** 0.5 / len(pairs)
    weak = " (within one standard error: a weak verdict)" if abs(difference) <= stderr else ""
    return f"; difference {difference:+.1f} +- {stderr:.1f}{weak}"


def best_average(a: str, others: Sequence[str], names: dict) -> Callable[[dict], tuple[str, str]]:
    def check(cells):
        datasets = sorted({d for d, _ in cells})
        keys = [a] + [k for k in others
                      if any((d, k) in cells for d in datasets)]
        common = [d for d in datasets if all((d, k) in cells for k in keys)]
        if not common or len(keys) < 2:
            return "not run", "no dataset has the stack and another method"
        means = {k: sum(cells[(d, k)]["score_mean"] for d in common) / len(common) for k in keys}
        best = max(means, key=means.get)
        status = "held" if best == a else "did not hold"
        return status, (f"average over {', '.join(common)}: " + ", ".join(
            f"{names[k]} {v:.1f}" for k, v in sorted(means.items(), key=lambda kv: -kv[1])))
    return check


def removes_detour(with_key: str, without_key: str,
                   names: dict) -> Callable[[dict], tuple[str, str]]:
    def check(cells):
        # Leaving the goal too often fails the claim with or without the comparison cell.
        failed = [(d, cell) for (d, k), cell in sorted(cells.items()) if k == with_key
                  and cell["left_fraction"] is not None
                  and cell["left_fraction"] > DETOUR_FREE_LEFT_FRACTION]
        if failed:
            return "did not hold", "; ".join(
                f"{d}: with it, {cell['left_fraction']:.0%} of the episodes that reached the goal "
                f"left its radius again (at most {DETOUR_FREE_LEFT_FRACTION:.0%} counts as "
                f"removed)" for d, cell in failed)
        pairs = [(d, x, y) for d, x, y in _pairs(cells, with_key, without_key)
                 if x["left_fraction"] is not None and y["left_fraction"] is not None]
        if not pairs:
            return "not run", (f"no maze has both {names[with_key]} and {names[without_key]} "
                               f"with goal statistics")
        held = all(x["left_fraction"] <= DETOUR_FREE_LEFT_FRACTION
                   and x["left_fraction"] < y["left_fraction"] for _, x, y in pairs)
        return ("held" if held else "did not hold"), "; ".join(
            f"{d}: left the goal after arriving in {x['left_fraction']:.0%} of arrived episodes "
            f"with it vs {y['left_fraction']:.0%} without" for d, x, y in pairs)
    return check


# BC "lands near the behaviour policy" when its score is within this many points of the mean
# normalised score of the dataset's episodes.
NEAR_BEHAVIOUR_POINTS = 10.0
# Summaries of the dataset files the table runs trained on (`python -m dstacks_jax.datagen.summary
# FILE --out results/reproduction/datasets`): a regenerated locomotion file can differ from the
# one results/datasets/ describes (docs/datasets.md), so the tables keep their own.
TABLE_DATASET_SUMMARIES = os.path.join(OUT_DIR, "datasets")
DATASET_SUMMARIES = os.path.join("results", "datasets")


def behaviour_score(dataset: str) -> float | None:
    """The mean normalised score of the dataset's episodes, from the summary of the file the
    table runs used (else the committed dataset summary), or None."""
    for folder in (TABLE_DATASET_SUMMARIES, DATASET_SUMMARIES):
        path = os.path.join(ROOT, folder, f"{dataset}.json")
        if os.path.exists(path):
            with open(path) as f:
                return json.load(f)["episode_normalized_score"]["mean"]
    return None


def near_behaviour(key: str, suffix: str, names: dict,
                   behaviour: Callable[[str], float | None] = behaviour_score
                   ) -> Callable[[dict], tuple[str, str]]:
    """key's score lies within NEAR_BEHAVIOUR_POINTS of the dataset's episodes on every dataset
    whose name ends with suffix (one behaviour policy made them: "-medium")."""
    def check(cells):
        found = [(d, cell, behaviour(d)) for (d, k), cell in sorted(cells.items())
                 if k == key and d.endswith(suffix)]
        found = [(d, cell, b) for d, cell, b in found if b is not None]
        if not found:
            return "not run", f"no dataset has {names[key]} and a dataset summary"
        held = all(abs(cell["score_mean"] - b) <= NEAR_BEHAVIOUR_POINTS for _, cell, b in found)
        return ("held" if held else "did not hold"), "; ".join(
            f"{d}: {_fmt(cell)} vs the dataset's episodes' {b:.1f} (within "
            f"{NEAR_BEHAVIOUR_POINTS:.0f} points counts as near)" for d, cell, b in found)
    return check


def at_least_on(a: str, b: str, suffix: str, names: dict) -> Callable[[dict], tuple[str, str]]:
    """a's score is at least b's on every dataset whose name ends with suffix."""
    def check(cells):
        pairs = [(d, x, y) for d, x, y in _pairs(cells, a, b) if d.endswith(suffix)]
        if not pairs:
            return "not run", f"no {suffix} dataset has both {names[a]} and {names[b]}"
        held = all(x["score_mean"] >= y["score_mean"] for _, x, y in pairs)
        return ("held" if held else "did not hold"), "; ".join(
            f"{d}: {_fmt(x)} vs {_fmt(y)}" for d, x, y in pairs)
    return check


MLP_KIND = "--config.stack.action.kind=mlp"
MLP_ACTION = f"{MLP_KIND} --config.stack.progressive_goal_rate=0.5"


def _evaluate_variant(key: str, overrides: str) -> str:
    """The command of a column that evaluates stack_mlp's checkpoints with other planner
    settings: per seed, a copy of the run directory, then `dstacks evaluate` of the copy."""
    source, target = "{root}/{dataset}/stack_mlp/seed_$s", "{root}/{dataset}/" + key + "/seed_$s"
    return (f"for s in 0 1 2; do mkdir -p {target} && cp -r {source}/checkpoints "
            f"{source}/config.json {source}/metrics.jsonl {source}/data.json {target}/ && "
            "dstacks evaluate --config experiments/maze2d.py:{arg},budget={budget} "
            "--config.seed=$s "
            f"{MLP_KIND} {overrides} --workdir {target}; done")


def _evaluate_stack_variant(key: str, overrides: str) -> str:
    """The command of a column that evaluates the stack column's checkpoints with other planner
    settings: a copy of its run directories, then one `dstacks evaluate` of the 3 seeds."""
    source, target = "{root}/{dataset}/stack/seed_$s", "{root}/{dataset}/" + key + "/seed_$s"
    return (f"for s in 0 1 2; do mkdir -p {target} && cp -r {source}/checkpoints "
            f"{source}/config.json {source}/metrics.jsonl {source}/data.json {target}/; done && "
            "dstacks evaluate --config experiments/maze2d.py:{arg},budget={budget} --seeds 0,1,2 "
            f"{overrides} --workdir {{root}}/{{dataset}}/{key}")


MAZE2D_COLUMNS = (
    Column("stack", "DS (progressive + goal hold)",
           "dstacks run --config experiments/maze2d.py:{arg},budget={budget} --seeds 0,1,2 "
           "--workdir {root}/{dataset}/stack"),
    # The goal-schedule variants evaluate the stack column's checkpoints: the schedule and the
    # goal hold are planner settings, and training does not read them.
    Column("stack_progressive_only", "DS (progressive: the paper's)",
           _evaluate_stack_variant("stack_progressive_only",
                                   "--config.stack.goal_hold_radius=0.0")),
    Column("stack_no_goal_schedule", "DS (no progressive, no hold)",
           _evaluate_stack_variant("stack_no_goal_schedule",
                                   "--config.stack.goal_hold_radius=0.0 "
                                   "--config.stack.progressive_goal_rate=0.0")),
    # The quickstart's planner (experiments/quickstart.py): an MLP inverse-dynamics action
    # module and progressive conditioning at 0.5 goal positions per env step. The goal-schedule
    # variants evaluate the same checkpoints (the schedule is a planner setting).
    Column("stack_mlp", "DS, MLP action (progressive 0.5 + goal hold)",
           "dstacks run --config experiments/maze2d.py:{arg},budget={budget} --seeds 0,1,2 "
           f"{MLP_ACTION} --workdir {{root}}/{{dataset}}/stack_mlp"),
    Column("stack_mlp_progressive_only", "DS, MLP action (progressive 0.5)",
           _evaluate_variant("stack_mlp_progressive_only",
                             "--config.stack.progressive_goal_rate=0.5 "
                             "--config.stack.goal_hold_radius=0.0")),
    Column("stack_mlp_no_goal_schedule", "DS, MLP action (no progressive, no hold)",
           _evaluate_variant("stack_mlp_no_goal_schedule",
                             "--config.stack.progressive_goal_rate=0.0 "
                             "--config.stack.goal_hold_radius=0.0")),
    Column("dd", "DD", "for s in 0 1 2; do dstacks run --config experiments/baselines.py:dd,"
           "{dataset},budget={budget} --config.seed=$s --workdir {root}/{dataset}/dd/seed_$s; "
           "done"),
    Column("diffuser", "Diffuser", "for s in 0 1 2; do dstacks run --config "
           "experiments/baselines.py:diffuser,{dataset},budget={budget} --config.seed=$s "
           "--workdir {root}/{dataset}/diffuser/seed_$s; done"),
    Column("bc", "BC", "for s in 0 1 2; do dstacks run --config experiments/baselines.py:bc,"
           "{dataset},budget={budget} --config.seed=$s --workdir {root}/{dataset}/bc/seed_$s; "
           "done"),
)
_MAZE_NAMES = {c.key: c.label for c in MAZE2D_COLUMNS}


def _multi_goal(column: Column) -> Column:
    """A Maze2D column's training and evaluation with a goal drawn at every reset: the stack
    through its experiment argument (ARG ends in ,multi_goal=true), a baseline by its env."""
    if column.key.startswith("stack"):
        return column
    return dataclasses.replace(column, command=column.command.replace(
        "--config.seed=$s", "--config.seed=$s --config.env.multi_goal=true"))


# Multi2D: the same data and training as the single-goal table, evaluated on a goal drawn at
# every reset. Each cell trains its own runs (the single-goal cells keep no checkpoints).
MAZE2D_MULTI_GOAL_COLUMNS = tuple(_multi_goal(c) for c in MAZE2D_COLUMNS
                                  if c.key in ("stack", "stack_mlp", "dd", "diffuser", "bc"))

LOCOMOTION_COLUMNS = (
    Column("stack", "DS", "dstacks run --config experiments/locomotion.py:{arg},budget={budget} "
           "--seeds 0,1,2 --workdir {root}/{dataset}/stack"),
    # The same checkpoints conditioned on the paper's target return (a planner setting).
    Column("stack_paper_target", "DS (the paper's target return)",
           "for s in 0 1 2; do mkdir -p {root}/{dataset}/stack_paper_target/seed_$s && cp -r "
           "{root}/{dataset}/stack/seed_$s/checkpoints {root}/{dataset}/stack/seed_$s/config.json "
           "{root}/{dataset}/stack/seed_$s/metrics.jsonl {root}/{dataset}/stack/seed_$s/data.json "
           "{root}/{dataset}/stack_paper_target/seed_$s/; done && dstacks evaluate --config "
           "experiments/locomotion.py:{arg},budget={budget},target=paper --seeds 0,1,2 --workdir "
           "{root}/{dataset}/stack_paper_target"),
    Column("stack_no_reward", "DS (no reward module)",
           "dstacks run --config experiments/locomotion.py:{arg},budget={budget} --seeds 0,1,2 "
           "--config.stack.use_reward=false --workdir {root}/{dataset}/stack_no_reward"),
    # The appendix's modelling-order ablation: rewards planned before the observations.
    Column("stack_rsa", "DS (ordering R, S, A)",
           "dstacks run --config experiments/locomotion.py:{arg},budget={budget},ordering=rsa "
           "--seeds 0,1,2 --workdir {root}/{dataset}/stack_rsa"),
)
_LOCO_BASELINES = {m: Column(m, report.BASELINE_NAMES[m], f"for s in 0 1 2; do dstacks run "
                             f"--config experiments/baselines.py:{m},{{arg}},budget={{budget}} "
                             f"--config.seed=$s --workdir {{root}}/{{dataset}}/{m}/seed_$s; done")
                   for m in ("dd", "diffuser", "dt", "iql", "cql", "bc")}
LOCOMOTION_COLUMNS += (
    _LOCO_BASELINES["dd"],
    # DD's checkpoints conditioned on its release's target return (an evaluation setting).
    Column("dd_release_target", "DD (its release's target return 0.9)",
           "for s in 0 1 2; do mkdir -p {root}/{dataset}/dd_release_target/seed_$s && cp -r "
           "{root}/{dataset}/dd/seed_$s/checkpoints {root}/{dataset}/dd/seed_$s/config.json "
           "{root}/{dataset}/dd/seed_$s/data.json {root}/{dataset}/dd/seed_$s/metrics.jsonl "
           "{root}/{dataset}/dd_release_target/seed_$s/ && dstacks evaluate --config "
           "experiments/baselines.py:dd,{arg},budget={budget} --config.seed=$s "
           "--config.method_config.target_return=0.9 "
           "--config.method_config.target_return_from_data=False "
           "--workdir {root}/{dataset}/dd_release_target/seed_$s; done"),
    *(_LOCO_BASELINES[m] for m in ("diffuser", "dt", "iql", "cql", "bc")))
_LOCO_NAMES = {c.key: c.label for c in LOCOMOTION_COLUMNS}
# The stack's ablations, each against the stack on the datasets where both trained on the same
# data (`_same_data`).
_ABLATION_CLAIMS = (
    Claim("reward modelling helps",
          average_at_least("stack", "stack_no_reward", _LOCO_NAMES, same_data=True)),
    Claim("ordering S, R, A is at least R, S, A",
          average_at_least("stack", "stack_rsa", _LOCO_NAMES, same_data=True)))
_LOCOMOTION_DATASETS = tuple(f"{e}-{d}" for e in ("hopper", "walker2d", "halfcheetah")
                             for d in ("medium", "medium-replay", "medium-expert"))

_DATASET_NOTE = (
    "On datasets: each machine trains on the files it generated from the committed behaviour "
    "policies. A locomotion dataset generated on another CPU holds slightly different episodes "
    "(docs/datasets.md), which is why the training-data table shows each cell's file. "
    "results/reproduction/datasets/ summarises them: <dataset>.json the first 2-core CPU "
    "machine's file, <dataset>.<sha256 prefix>.json another machine's (the first GPU machine's "
    "halfcheetah-medium agrees with the CPU's in every statistic, its hopper-medium has 2,282 "
    "episodes to 2,294; a later GPU machine's walker2d-medium has 1,497 to the first's 1,519; a "
    "later 2-core CPU machine's halfcheetah-medium-replay has 128 episodes like the GPU "
    "machine's, at a mean episode return of 1,356 against 1,275). A file with no "
    "summary of its own differs from the summarised one of its machine only in the policy folder "
    "it recorded (an absolute path in files written before that was made relative): the CPU "
    "machine's regenerated walker2d-medium and halfcheetah-medium agree with their summaries in "
    "every statistic, the GPU machine's unsummarised files in their episode counts. The "
    "medium-expert files of the GPU machine that ran those rows' Diffuser cells were not kept "
    "for a summary (the training-data table marks them \"no summary\"); their data.json "
    "records the same episode and step counts as the CPU machine's files. Runs made "
    "since runs hash their arrays (data.json's arrays_sha256) count files that differ only in "
    "metadata as the same data.")

# The architecture grid (the paper's Table 5): hopper-medium POMDP, every observation x reward x
# action module kind (experiments/arch_grid.py); a column per combination.
GRID_ROLES = ("observation", "reward", "action")  # the order of a grid key's kinds
GRID_OBSERVATION_KINDS = ("diffusion", "transformer")
GRID_REWARD_KINDS = GRID_ACTION_KINDS = ("diffusion", "transformer", "mlp")


def grid_key(observation: str, reward: str, action: str) -> str:
    return f"{observation}_{reward}_{action}"


# As the paper does, modules are trained once and combined: a module trains alone on the data
# (teacher forcing, its own loss and random stream), so the same module comes out of any stack
# of the same seed. Three stacks hold every kind of every role; the other 15 cells assemble
# theirs from these cells' checkpoints (`dstacks evaluate --<role>_checkpoint`), and each run
# records its module checkpoints in eval.json.
GRID_TRAINED = (("diffusion", "diffusion", "diffusion"), ("transformer", "transformer",
                                                         "transformer"),
                ("diffusion", "mlp", "mlp"))


def grid_source(role: str, kind: str) -> str:
    """The trained grid cell whose `role` module is of `kind`."""
    index = GRID_ROLES.index(role)
    return grid_key(*next(c for c in GRID_TRAINED if c[index] == kind))


def _grid_column(o: str, r: str, a: str) -> Column:
    key = grid_key(o, r, a)
    spec = f"experiments/arch_grid.py:{o},{r},{a},budget={{budget}}"
    if (o, r, a) in GRID_TRAINED:
        return Column(key, f"{o} / {r} / {a}", f"dstacks run --config {spec} --seeds 0,1,2 "
                                               f"--workdir {{root}}/{{dataset}}/{key}")
    run = "{root}/{dataset}/" + key + "/seed_$s"
    modules = " ".join(f"--{role}_checkpoint {{root}}/{{dataset}}/{grid_source(role, kind)}/"
                       "seed_$s/checkpoints"
                       for role, kind in zip(GRID_ROLES, (o, r, a)))
    return Column(key, f"{o} / {r} / {a}",
                  f"for s in 0 1 2; do mkdir -p {run} && cp {{root}}/{{dataset}}/"
                  f"{grid_source('observation', o)}/seed_$s/data.json {run}/ && dstacks "
                  f"evaluate --config {spec} --config.seed=$s {modules} --workdir {run}; done")


GRID_COLUMNS = tuple(_grid_column(o, r, a) for o in GRID_OBSERVATION_KINDS
                     for r in GRID_REWARD_KINDS for a in GRID_ACTION_KINDS)
_GRID_NAMES = {c.key: c.label for c in GRID_COLUMNS}
_GRID_PURE = {kind: grid_key(kind, kind, kind) for kind in ("diffusion", "transformer")}


def _grid_scores(cells: dict) -> dict[str, float]:
    return {k: cell["score_mean"] for (_, k), cell in cells.items()}


def hybrid_beats_pure(cells: dict) -> tuple[str, str]:
    """The best mixed stack beats both single-kind stacks (all diffusion, all transformer)."""
    scores = _grid_scores(cells)
    hybrids = {k: v for k, v in scores.items() if k not in _GRID_PURE.values()}
    missing = [_GRID_NAMES[k] for k in _GRID_PURE.values() if k not in scores]
    if missing or not hybrids:
        return "not run", ("needs " + ", ".join(missing) if missing else "no mixed stack run")
    best = max(hybrids, key=hybrids.get)
    pure = {k: scores[k] for k in _GRID_PURE.values()}
    status = "held" if all(hybrids[best] > v for v in pure.values()) else "did not hold"
    return status, (f"best mixed {_GRID_NAMES[best]} {hybrids[best]:.1f} ({len(hybrids)} run); "
                    + ", ".join(f"{_GRID_NAMES[k]} {v:.1f}" for k, v in pure.items()))


def mlp_actions_trail(cells: dict) -> tuple[str, str]:
    """Over the (observation, reward) pairs with all three action kinds run, the MLP action
    module's average is below both generative ones'."""
    scores = _grid_scores(cells)
    pairs = [(o, r) for o in GRID_OBSERVATION_KINDS for r in GRID_REWARD_KINDS
             if all(grid_key(o, r, a) in scores for a in GRID_ACTION_KINDS)]
    if not pairs:
        return "not run", "no (observation, reward) pair has all three action kinds"
    means = {a: sum(scores[grid_key(o, r, a)] for o, r in pairs) / len(pairs)
             for a in GRID_ACTION_KINDS}
    status = "held" if means["mlp"] < min(means["diffusion"], means["transformer"]) \
        else "did not hold"
    return status, (f"average over {len(pairs)} (observation, reward) pair(s): "
                    + ", ".join(f"{a} action {v:.1f}" for a, v in means.items()))


def grid_view(cells: dict) -> list[str]:
    """The cells as the paper lays them out: a row per observation / reward kind, a column per
    action kind."""
    lines = ["The same cells as a grid (a row per observation / reward module kind, a column "
             "per action module kind):", "",
             "| observation / reward | " + " | ".join(f"{a} action" for a in GRID_ACTION_KINDS)
             + " |", "|---|" + "---|" * len(GRID_ACTION_KINDS)]
    by_key = {k: cell for (_, k), cell in cells.items()}
    for o in GRID_OBSERVATION_KINDS:
        for r in GRID_REWARD_KINDS:
            lines.append(f"| {o} / {r} | " + " | ".join(
                _fmt(by_key.get(grid_key(o, r, a))) for a in GRID_ACTION_KINDS) + " |")
    return lines + [""]


def _run_config(run: str) -> dict:
    with open(os.path.join(run, "config.json")) as f:
        return json.load(f)


def goal_mode_check(multi_goal: bool) -> Callable[[str, Sequence[str]], None]:
    """A single-goal run in a multi-goal table (or the reverse) would be a silently wrong cell."""
    def check(key: str, run_dirs: Sequence[str]) -> None:
        for run in run_dirs:
            found = bool(_run_config(run).get("env", {}).get("multi_goal", False))
            if found != multi_goal:
                raise report.ReportError(f"{run}: evaluated with env.multi_goal={found}, but "
                                         f"its table holds runs with multi_goal={multi_goal}")
    return check


def grid_kinds_check(key: str, run_dirs: Sequence[str]) -> None:
    """Every run of a grid cell has the module kinds its column names (config.json's stack, as
    trained, or as assembled from other cells' modules)."""
    expected = dict(zip(GRID_ROLES, key.split("_")))
    for run in run_dirs:
        stack = _run_config(run)["stack"]
        found = {role: stack[role]["kind"] for role in expected}
        if found != expected:
            raise report.ReportError(f"{run}: its stack has module kinds {found}, not the "
                                     f"column's {expected}")


# The Maze2D claims both goal modes test.
_MAZE_STACK_BEATS_BC = Claim("Decision Stacks beats BC on every dataset",
                             beats_everywhere("stack", "bc", _MAZE_NAMES))
_MAZE_STACK_MLP_BEATS_BC = Claim("Decision Stacks with an MLP action module beats BC on every "
                                 "dataset", beats_everywhere("stack_mlp", "bc", _MAZE_NAMES))


TABLES = (
    Table("maze2d", "Maze2D, single goal (the paper's Table 1)",
          "budget=cpu of experiments/maze2d.py for every method: the same generated dataset, the "
          "same optimiser steps, U-Nets of dim 32 x (1, 2, 4) for the diffusion methods, 3 "
          "training seeds x 15 evaluation episodes per cell",
          ("maze2d-umaze", "maze2d-medium", "maze2d-large"), MAZE2D_COLUMNS,
          (_MAZE_STACK_BEATS_BC,
           Claim("progressive conditioning removes the Maze2D detour",
                 removes_detour("stack_progressive_only", "stack_no_goal_schedule", _MAZE_NAMES)),
           Claim("goal hold (ours) removes the Maze2D detour",
                 removes_detour("stack", "stack_no_goal_schedule", _MAZE_NAMES)),
           _MAZE_STACK_MLP_BEATS_BC,
           Claim("progressive conditioning removes the Maze2D detour (MLP action module)",
                 removes_detour("stack_mlp_progressive_only", "stack_mlp_no_goal_schedule",
                                _MAZE_NAMES)),
           Claim("goal hold (ours) removes the Maze2D detour (MLP action module)",
                 removes_detour("stack_mlp", "stack_mlp_no_goal_schedule", _MAZE_NAMES))),
          arg=lambda dataset: dataset.split("-", 1)[1], arg_help="umaze, medium, large",
          notes=("BC here has the table's 1,500 optimiser steps; its recipe runs 1M, and at the "
                 "stack's wall time (hundreds of thousands of steps) it scores far higher "
                 "(`dstacks_jax.baselines.compare`, the quickstart's comparison).",
                 "The stack's low seeds fail in its transformer action module, which does not "
                 "hold the ball at the goal: `results/maze2d_umaze_action_module_cpu.json` plans "
                 "the same trained observation and reward modules with an MLP inverse-dynamics "
                 "action module, and with a faster progressive goal schedule set at evaluation."),
          check_runs=goal_mode_check(False)),
    Table("maze2d-multigoal", "Maze2D, multi goal (the paper's Table 1, Multi2D)",
          "as maze2d (the same generated datasets, optimiser steps and models), every method "
          "evaluated on a goal drawn at every reset (env.multi_goal)",
          ("maze2d-umaze", "maze2d-medium", "maze2d-large"), MAZE2D_MULTI_GOAL_COLUMNS,
          (_MAZE_STACK_BEATS_BC, _MAZE_STACK_MLP_BEATS_BC),
          arg=lambda dataset: f"{dataset.split('-', 1)[1]},multi_goal=true",
          arg_help="umaze, medium or large, followed by ,multi_goal=true",
          notes=("Training does not read the goal mode, so a cell trains as its single-goal "
                 "twin in maze2d.md and differs in the evaluation's goals (config.json: "
                 "env.multi_goal; the tool rejects a run with the other goal mode).",),
          check_runs=goal_mode_check(True)),
    Table("locomotion-mdp", "Locomotion, MDP (the paper's Table 2)",
          "budget=cpu of experiments/locomotion.py for every method: the same dataset, the same "
          "optimiser steps, U-Nets of dim 32 x (1, 2, 4) for the diffusion methods, 3 training "
          "seeds x 15 evaluation episodes per cell",
          _LOCOMOTION_DATASETS, LOCOMOTION_COLUMNS,
          (Claim("Decision Stacks beats BC on every dataset",
                 beats_everywhere("stack", "bc", _LOCO_NAMES)),
           Claim("Decision Stacks is at least DD on the MDP average",
                 average_at_least("stack", "dd", _LOCO_NAMES)),
           Claim("Decision Stacks is at least DD on the MDP average (DD at its release's "
                 "target return)", average_at_least("stack", "dd_release_target", _LOCO_NAMES)),
           *_ABLATION_CLAIMS),
          arg=lambda dataset: dataset, arg_help="the dataset name",
          notes=("BC, IQL and CQL train for the table's optimiser steps; their papers' recipes "
                 "run 1M. An episode's length is in its eval.json: a policy that stands still "
                 "lasts all 1,000 steps and collects only hopper's alive bonus.",
                 "DS and DD condition on the 0.9 quantile of the returns the dataset's episodes "
                 "start with (experiments/locomotion.py, target=data; eval.json records the "
                 "value), chosen on evaluation seed 2000; the tables evaluate on seed 1000. The "
                 "paper's targets were chosen for D4RL's files and lie above every return our "
                 "datasets hold: the columns of the paper's and DD's release's targets show "
                 "what those give on the same checkpoints.",
                 "Read a score with the episodes table: a cell near 1.0 per step with most "
                 "episodes at the full 1,000 steps is a hopper that mostly stands rather than "
                 "hops (about 31 on the alive bonus alone, above our hopper-medium behaviour "
                 "policy's 25, which falls in 91% of its episodes).",
                 "DS fails on walker2d-medium and halfcheetah-medium at this budget. Its walker2d "
                 "episodes fall after about 90 steps while moving backward (return per step "
                 "below 0), and its halfcheetah barely moves. Both happen although the losses at "
                 "step 3,000 are close to hopper's (metrics.jsonl). Other planner settings on "
                 "the seed-0 checkpoints (guidance weight, temperature, no warm start) did not "
                 "change this. On dataset states the walker2d plans move half as far per step "
                 "as the data, and their first step misses the real next observation by more "
                 "than a data step; given the real observations as its plan, the action "
                 "module's error falls from 0.36 to 0.11 on halfcheetah (0.25 on walker2d). The "
                 "observation module is the weak module at this budget "
                 "(results/reproduction/diagnostics/). Training walker2d's seed 0 for 6,000 and "
                 "12,000 steps improves those plan errors but not the walker (8.0, then -0.2): "
                 "its plans still move half as far per step as the data "
                 "(diagnostics/more_steps/), a pace only the sampling temperature changes "
                 "(diagnostics/plan_quality_settings/).",
                 _DATASET_NOTE),
          checks=(Claim("BC lands near the behaviour policy (the medium datasets, one policy "
                        "each)", near_behaviour("bc", "-medium", _LOCO_NAMES)),
                  Claim("IQL at least matches BC on medium-replay",
                        at_least_on("iql", "bc", "-medium-replay", _LOCO_NAMES)),
                  Claim("CQL at least matches BC on medium-replay",
                        at_least_on("cql", "bc", "-medium-replay", _LOCO_NAMES)))),
    Table("locomotion-pomdp", "Locomotion, POMDP: the last two velocity dims hidden (Table 3)",
          "as locomotion-mdp, with pomdp=true for every method", _LOCOMOTION_DATASETS,
          LOCOMOTION_COLUMNS,
          (Claim("Decision Stacks beats BC on every dataset",
                 beats_everywhere("stack", "bc", _LOCO_NAMES)),
           Claim("Decision Stacks is best on the POMDP average",
                 # Against the paper's baselines as trained: the columns that re-evaluate a
                 # cell's checkpoints at another target are settings, not methods, and would
                 # limit the average to the datasets that ran them.
                 best_average("stack", list(_LOCO_BASELINES), _LOCO_NAMES)),
           *_ABLATION_CLAIMS),
          arg=lambda dataset: f"{dataset},pomdp=true", notes=(_DATASET_NOTE,),
          arg_help="the dataset name followed by ,pomdp=true"),
    Table("arch-grid", "Architecture grid: hopper-medium POMDP, 2 x 3 x 3 module kinds (the "
          "paper's Table 5)",
          "budget=cpu of experiments/arch_grid.py for every combination: the locomotion table's "
          "CPU stack (diffusion modules U-Net 32 x (1, 2, 4) with K = 20, transformers of width "
          "64, MLPs 2 x 512, a plan of 32 steps) with the column's observation / reward / action "
          "module kinds, 3,000 optimiser steps on the same dataset, 3 training seeds x 15 "
          "evaluation episodes per cell",
          ("hopper-medium",), GRID_COLUMNS,
          (Claim("a mixed stack beats both single-kind stacks (the paper's best: diffusion / "
                 "transformer / diffusion)", hybrid_beats_pure),
           Claim("MLP action modules are outperformed by generative ones", mlp_actions_trail)),
          arg=lambda dataset: dataset, arg_help="unused: each column names its module kinds",
          notes=("diffusion / transformer / transformer is the locomotion-pomdp table's DS "
                 "configuration on hopper-medium (the same config; each table runs its own).",
                 "As in the paper, modules are trained once and combined: three cells train "
                 "(diffusion / diffusion / diffusion, transformer / transformer / transformer, "
                 "diffusion / mlp / mlp: every kind of every role) and the other 15 evaluate "
                 "stacks assembled from those cells' module checkpoints, seed by seed (each "
                 "run's eval.json names its module checkpoints). A module trains alone on the "
                 "data (teacher forcing), so it comes out the same from any stack of its seed. "
                 "diffusion / diffusion / mlp was trained as a stack of its own before this "
                 "(its cell.json).",
                 _DATASET_NOTE),
          view=grid_view, check_runs=grid_kinds_check),
)

# The tables' larger budget: the experiment files' budget=gpu trains every method of a table
# GPU_STEPS_FACTOR times budget=cpu's optimiser steps with the same models and data
# (dstacks_jax.paper_recipes; a test checks the two agree, so this tool need not import jax).
GPU_STEPS_FACTOR = 4


def at_gpu_budget(table: Table) -> Table:
    """`table` at budget=gpu: the same datasets, columns and claims, into its own run folder
    and files (<name>-gpu), so that the two budgets stand side by side."""
    return dataclasses.replace(
        table, name=f"{table.name}-gpu", title=f"{table.title}, budget=gpu",
        budget=(f"budget=gpu: the {table.name} table's budget ({table.budget}) with every "
                f"method trained {GPU_STEPS_FACTOR} x as many optimiser steps"),
        notes=(f"The same table at budget=cpu: {table.name}.md; only the run length differs.",
               *(note for note in table.notes if note is _DATASET_NOTE)),
        budget_name="gpu")


CPU_TABLES = TABLES
TABLES = CPU_TABLES + tuple(at_gpu_budget(table) for table in CPU_TABLES)


def _run_devices(cell_dir: str, seeds: Sequence[str]) -> list[str]:
    devices = set()
    for seed in seeds:
        with open(os.path.join(cell_dir, seed, "eval.json")) as f:
            devices.add(json.load(f).get("device", "not recorded"))
    return sorted(devices)


def finished_seeds(cell_dir: str) -> list[str]:
    """The seed_<s> folders of a cell whose run finished (eval.json written), sorted."""
    if not os.path.isdir(cell_dir):
        return []
    return sorted(d for d in os.listdir(cell_dir) if d.startswith("seed_")
                  and os.path.exists(os.path.join(cell_dir, d, "eval.json")))


def collect(work_root: str, runs_dir: str, tables: Sequence[Table] = TABLES) -> list[str]:
    """Copies RUN_FILES of every finished run (eval.json present) under
    work_root/<table>/<dataset>/<column>/seed_<s>/ into runs_dir with the same layout; returns the
    cells copied. Copies nothing, raising report.ReportError, when a cell that evaluates another
    column's checkpoints would end up from another training than that column's cell (a source
    collected without its variants, or a variant without its retrained source)."""
    plans = []  # (table, dataset, column, source folder, target folder, seeds)
    for table in tables:
        for dataset in table.datasets:
            incoming = {}
            for column in table.columns:
                source = os.path.join(work_root, table.name, dataset, column.key)
                seeds = finished_seeds(source)
                if not seeds:
                    continue
                target = os.path.join(runs_dir, table.name, dataset, column.key)
                if _already_collected(source, target, seeds):
                    continue  # keeps the cell's collection record (and the diff) unchanged
                incoming[column.key] = source
                plans.append((table, dataset, column, source, target, seeds))

            def after(key: str, incoming=incoming, table=table, dataset=dataset) -> str:
                # A cell's folder once this collection is done.
                return incoming.get(key, os.path.join(runs_dir, table.name, dataset, key))

            for column in table.columns:
                stale = stale_variant_seeds(runs_dir, table, dataset, column, after)
                if stale and (column.key in incoming or any(
                        c.key in incoming for c in _source_columns(column, table.columns))):
                    source = _source_columns(column, table.columns)[0].key
                    raise report.ReportError(
                        f"collecting {work_root} would leave {table.name}/{dataset}/"
                        f"{column.key} ({', '.join(stale)}) evaluated from another training "
                        f"than {source}'s cell: run the lines `--missing {work_root}` prints "
                        f"for it first; nothing was copied")
                # A cell assembled from several columns' modules keeps no training log of its
                # own: a committed one must be re-assembled with any retrained source.
                sources = _source_columns(column, table.columns)
                target = os.path.join(runs_dir, table.name, dataset, column.key)
                if (len(sources) > 1 and column.key not in incoming and finished_seeds(target)
                        and any(c.key in incoming for c in sources)):
                    raise report.ReportError(
                        f"collecting {work_root} would replace "
                        f"{', '.join(c.key for c in sources if c.key in incoming)} of "
                        f"{table.name}/{dataset} but keep {column.key}, assembled from the old "
                        f"training: run the lines `--missing {work_root}` prints for it first; "
                        f"nothing was copied")
    copied = []
    for table, dataset, column, source, target, seeds in plans:
        if os.path.isdir(target):
            shutil.rmtree(target)
        for seed in seeds:
            os.makedirs(os.path.join(target, seed))
            for name in RUN_FILES:
                path = os.path.join(source, seed, name)
                if os.path.exists(path):
                    shutil.copy2(path, os.path.join(target, seed, name))
        command = table.command(column, dataset, f"WORK/{table.name}")
        with open(os.path.join(target, CELL_FILE), "w") as f:
            json.dump({"command": command, "seeds": seeds,
                       "collected_utc": datetime.datetime.now(datetime.timezone.utc)
                       .strftime("%Y-%m-%dT%H:%M:%SZ"),
                       # where the seeds ran (their eval.json), not the collector
                       "devices": _run_devices(target, seeds)}, f, indent=2)
        copied.append(target)
    return copied


def _already_collected(source: str, target: str, seeds: Sequence[str]) -> bool:
    """Whether target holds exactly these seeds with byte-identical run files."""
    if not os.path.isdir(target):
        return False
    if sorted(d for d in os.listdir(target) if d.startswith("seed_")) != list(seeds):
        return False
    for seed in seeds:
        for name in RUN_FILES:
            here, there = os.path.join(source, seed, name), os.path.join(target, seed, name)
            if os.path.exists(here) != os.path.exists(there):
                return False
            if os.path.exists(here) and not filecmp.cmp(here, there, shallow=False):
                return False
    return True


def full_cells(cells: dict) -> dict:
    """The cells with at least MIN_SEEDS training seeds: the ones a claim may use."""
    return {key: cell for key, cell in cells.items() if cell["num_seeds"] >= MIN_SEEDS}


_PER_SEED_PREFIX, _PER_SEED_SUFFIX = "for s in 0 1 2; do ", "; done"


def _source_columns(column: Column, columns: Sequence[Column]) -> list[Column]:
    """The columns whose run directories `column`'s command reads (a goal-schedule variant or a
    target-return column evaluates another column's checkpoints; an assembled grid cell reads
    up to three), in table order."""
    return [other for other in columns
            if other.key != column.key and "{root}/{dataset}/" + other.key + "/" in column.command]


def _per_seed(command: str) -> list[str]:
    """A `for s in 0 1 2; do X; done` command as its three independent runs; else [command]."""
    body = command[len(_PER_SEED_PREFIX):-len(_PER_SEED_SUFFIX)]
    if (command.startswith(_PER_SEED_PREFIX) and command.endswith(_PER_SEED_SUFFIX)
            and _PER_SEED_SUFFIX not in body):
        return [body.replace("$s", str(seed)) for seed in range(MIN_SEEDS)]
    return [command]


def missing_commands(work_root: str, runs_dir: str, tables: Sequence[Table] = TABLES,
                     only_tables: Sequence[str] = (), only_datasets: Sequence[str] = (),
                     waiting: list[str] | None = None) -> list[str]:
    """Shell commands that run every cell with fewer than MIN_SEEDS seeds in runs_dir, into
    work_root/<table>/ (then `--collect work_root`): one line per job that can run beside the
    others. A baseline column's seeds are separate lines. A column that evaluates another
    column's checkpoints follows that column on its line (seed by seed when both run per seed)
    unless work_root holds finished runs of it, every seed with its checkpoints (committed runs
    keep none): the source is then retrained, and its cell replaced when collected, so every
    column that evaluates its checkpoints follows it, committed ones too, as does a committed
    variant whose source waits finished in work_root or whose training log differs from its
    source's (stale_variant_seeds). A cell
    whose runs work_root holds finished is left out (collect it). A column
    that reads several columns' checkpoints runs once work_root holds all of them: until then
    its sources' lines are printed and the cell is added to `waiting` (run --missing again
    when they finish)."""
    lines = []
    for table in tables:
        if only_tables and table.name not in only_tables:
            continue
        for dataset in table.datasets:
            if only_datasets and dataset not in only_datasets:
                continue

            def command(column: Column) -> str:
                return table.command(column, dataset, os.path.join(work_root, table.name))

            def missing(column: Column) -> bool:
                return len(finished_seeds(os.path.join(runs_dir, table.name, dataset,
                                                       column.key))) < MIN_SEEDS

            def finished_in_work(column: Column, checkpoints: bool = True) -> bool:
                # Every seed finished (eval.json) and, for a source, with its checkpoints.
                source_dir = os.path.join(work_root, table.name, dataset, column.key)
                seeds = [f"seed_{seed}" for seed in range(MIN_SEEDS)]
                return set(seeds) <= set(finished_seeds(source_dir)) and (not checkpoints or all(
                    os.path.isdir(os.path.join(source_dir, seed, "checkpoints"))
                    for seed in seeds))

            def fresh_in_work(column: Column) -> bool:
                # A finished training in work_root that --collect would copy over the cell.
                source_dir = os.path.join(work_root, table.name, dataset, column.key)
                seeds = finished_seeds(source_dir)
                return len(seeds) >= MIN_SEEDS and not _already_collected(
                    source_dir, os.path.join(runs_dir, table.name, dataset, column.key), seeds)

            sources_of = {c.key: _source_columns(c, table.columns) for c in table.columns}
            variants = [c for c in table.columns if sources_of[c.key]]
            # Read once: the fixpoint below asks again at every pass.
            stale = {c.key for c in variants if stale_variant_seeds(runs_dir, table, dataset, c)}
            fresh = {c.key for c in table.columns if fresh_in_work(c)}
            # Trainings to run: every missing source-less cell, then (below) every source of a
            # variant that must run whose finished checkpoints work_root lacks.
            trained = {c.key for c in table.columns if not sources_of[c.key] and missing(c)
                       and not finished_in_work(c, checkpoints=False)}
            # A variant runs when its cell is missing, when its committed runs were evaluated
            # from another training than its source's committed runs, or when its source is
            # (re)trained now or waits in work_root to be collected: after --collect a variant
            # and its source are always one training.
            needed: set[str] = set()
            changed = True
            while changed:
                changed = False
                for column in variants:
                    if column.key in needed or finished_in_work(column, checkpoints=False):
                        continue
                    sources = sources_of[column.key]
                    if (missing(column) or column.key in stale
                            or any(c.key in trained or c.key in fresh for c in sources)):
                        needed.add(column.key)
                        changed = True
                        trained.update(c.key for c in sources if not finished_in_work(c))
            for column in table.columns:
                if column.key in trained:
                    dependents = [c for c in variants if c.key in needed
                                  and [s.key for s in sources_of[c.key]] == [column.key]]
                    lines.extend(_chain(command(c) for c in [column, *dependents]) if dependents
                                 else _per_seed(command(column)))
            for column in variants:
                if column.key not in needed:
                    continue
                sources = sources_of[column.key]
                if not any(c.key in trained for c in sources):
                    lines.extend(_per_seed(command(column)))
                elif len(sources) > 1 and waiting is not None:
                    waiting.append(f"{table.name}/{dataset}/{column.key}")
    return lines


def _chain(commands: Iterable[str]) -> list[str]:
    """Commands that run one after the other: per seed when every one runs per seed (seed s of
    a variant needs only seed s of its source), else one line."""
    commands = list(commands)
    runs = [_per_seed(c) for c in commands]
    if all(len(r) == MIN_SEEDS for r in runs):
        return [" && ".join(r[seed] for r in runs) for seed in range(MIN_SEEDS)]
    return [" && ".join(commands)]


# Keys of a metrics.jsonl record that time the run rather than record the training.
_TIMING_KEYS = frozenset({"steps_per_second", "elapsed_s"})


def training_log(run_dir: str) -> list[dict] | None:
    """A run's metrics.jsonl records less their timing keys (the same training logs the same
    losses at every step wherever and whenever it ran), or None without the file."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return [{k: v for k, v in json.loads(line).items() if k not in _TIMING_KEYS}
                for line in f if line.strip()]


def stale_variant_seeds(runs_dir: str, table: Table, dataset: str, column: Column,
                        cell_dir: Callable[[str], str] | None = None) -> list[str]:
    """The seeds of a cell that evaluates one other column's checkpoints (a goal-schedule or
    target-return variant, which copies its source's metrics.jsonl) whose training log differs
    from its source's same seed: evaluated from another training than the one the source cell
    holds (the source was retrained and collected without it). cell_dir(column key) gives the
    folder of each cell (default: runs_dir's)."""
    sources = _source_columns(column, table.columns)
    if len(sources) != 1:
        return []
    folder = cell_dir or (lambda key: os.path.join(runs_dir, table.name, dataset, key))
    variant_dir, source_dir = folder(column.key), folder(sources[0].key)
    stale = []
    for seed in finished_seeds(variant_dir):
        mine = training_log(os.path.join(variant_dir, seed))
        theirs = training_log(os.path.join(source_dir, seed))
        if mine is not None and theirs is not None and mine != theirs:
            stale.append(seed)
    return stale


def table_cells(table: Table, runs_dir: str) -> dict:
    """{(dataset, column key): report row} of the cells present."""
    cells = {}
    for dataset in table.datasets:
        for column in table.columns:
            path = os.path.join(runs_dir, table.name, dataset, column.key)
            if not os.path.isdir(path):
                continue
            rows = report.group_runs(report.load_run(d) for d in report.find_runs([path]))
            if len(rows) != 1:
                raise report.ReportError(f"{path}: expected one method and dataset, found "
                                         f"{[(r['dataset'], r['method']) for r in rows]}")
            row = rows[0]
            stale = stale_variant_seeds(runs_dir, table, dataset, column)
            if stale:
                source = _source_columns(column, table.columns)[0].key
                raise report.ReportError(
                    f"{path}: {', '.join(stale)} evaluated another training than "
                    f"{source}/ holds (their metrics.jsonl training records differ): rerun this "
                    f"column from {source}'s checkpoints (`--missing WORK` lists it) or remove it")
            if table.check_runs is not None:
                table.check_runs(column.key, row["dirs"])
            row["dirs"] = [os.path.relpath(d, runs_dir) for d in row["dirs"]]
            cells[(dataset, column.key)] = row
    return cells


def _cell_statistics(caption: str, datasets: Sequence[str], columns: Sequence[Column],
                     cells: dict, entry: Callable[[dict], str | None]) -> list[str]:
    """Markdown lines of a second table beside the scores: `caption`, then per dataset and
    column `entry(cell)` ("n/a" for a missing cell or an entry of None)."""
    lines = [caption, "", "| dataset | " + " | ".join(c.label for c in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for d in datasets:
        entries = [cells.get((d, c.key)) for c in columns]
        entries = [(entry(cell) if cell is not None else None) or "n/a" for cell in entries]
        lines.append(f"| {d} | " + " | ".join(entries) + " |")
    return lines + [""]


def _goal_reaching_entry(cell: dict) -> str | None:
    if cell["arrived_fraction"] is None:
        return None
    left = cell["left_fraction"]
    return f"{cell['arrived_fraction']:.0%} / " + ("n/a" if left is None else f"{left:.0%}")


def _episodes_entry(cell: dict) -> str | None:
    if cell.get("full_length_fraction") is None:
        return None
    return f"{cell['full_length_fraction']:.0%} / {cell['return_per_step']:.2f}"


def _short_device(name: str) -> str:
    """"NVIDIA H100 80GB HBM3" -> "H100", "cpu" -> "CPU": the compute table's device names."""
    match = re.search(r"\b([A-Z]\d{2,4})\b", name)
    return match.group(1) if match else "CPU" if name == "cpu" else name


def _minutes_entry(cell: dict) -> str | None:
    if cell.get("train_minutes") is None or cell.get("eval_minutes") is None:
        return None
    minutes = lambda m: f"{m:.0f}" if m >= 10 else f"{m:.1f}"
    return (f"{minutes(cell['train_minutes'])} + {minutes(cell['eval_minutes'])} min "
            f"({', '.join(_short_device(d) for d in cell['devices']) or 'n/a'})")


def _data_file(record: dict, remark: str = "") -> str:
    return f"{record['sha256']} ({record['episodes']:,} episodes{remark})"


@functools.cache
def summarised_file_hashes() -> frozenset[str]:
    """The 12-digit sha256 prefixes, of the file and of its arrays, of every dataset file that
    has a summary under TABLE_DATASET_SUMMARIES or DATASET_SUMMARIES."""
    hashes = set()
    for folder in (TABLE_DATASET_SUMMARIES, DATASET_SUMMARIES):
        for path in sorted(glob.glob(os.path.join(ROOT, folder, "*.json"))):
            with open(path) as f:
                summary = json.load(f)
            hashes.update(summary[key][:12] for key in ("sha256", "arrays_sha256")
                          if summary.get(key))
    return frozenset(hashes)


def has_summary(record: dict) -> bool:
    """Whether a run's data_file record names a file (or the arrays of one) with a summary."""
    return bool({record["sha256"], record.get("arrays_sha256")} & summarised_file_hashes())


def _data_entry(cell: dict) -> str:
    entries = [_data_file(f, "" if has_summary(f) else "; no summary")
               for f in cell["data_files"]]
    if cell["data_unrecorded"]:
        entries.append("not recorded" if not entries else
                       f"{cell['data_unrecorded']} seed(s) not recorded")
    return "; ".join(entries)


def _mixed_data_lines(datasets: Sequence[str], columns: Sequence[Column], cells: dict
                      ) -> list[str]:
    """Per dataset whose cells trained on more than one recorded file: a warning when the files
    hold different numbers of episodes (different data), a note when only their bytes differ,
    and a note that the data are the same when every file's arrays hash alike."""
    lines = []
    for d in datasets:
        records = [f for c in columns if (d, c.key) in cells
                   for f in cells[(d, c.key)]["data_files"]]
        files = {(f["sha256"], f["episodes"]) for f in records}
        if len(files) < 2:
            continue
        names = "; ".join(_data_file({"sha256": s, "episodes": e}) for s, e in sorted(files))
        arrays = {f.get("arrays_sha256") for f in records}
        if None not in arrays and len(arrays) == 1:
            lines.append(f"- {d}: its cells trained on {len(files)} files ({names}) that hold "
                         f"the same arrays (arrays sha256 {arrays.pop()}): only their metadata "
                         f"differs.")
        elif len({e for _, e in files}) > 1:
            lines.append(f"- **{d}: its cells trained on different data** ({names}): its "
                         f"columns compare policies trained on files of different episodes.")
        else:
            lines.append(f"- {d}: its cells trained on {len(files)} files with the same number "
                         f"of episodes whose bytes differ ({names}); see the note on datasets.")
    return lines + [""] if lines else []


def render(table: Table, cells: dict) -> tuple[str, dict]:
    """(markdown, JSON record) of one table."""
    datasets = [d for d in table.datasets if any((d, c.key) in cells for c in table.columns)]
    columns = [c for c in table.columns if any((d, c.key) in cells for d in table.datasets)]
    claims = [(claim.text, *claim.check(full_cells(cells))) for claim in table.claims]
    checks = [(check.text, *check.check(full_cells(cells))) for check in table.checks]
    rows = list(cells.values())
    budgets = sorted({b for r in rows for b in r["budget"]})
    devices = sorted({d for r in rows for d in r["devices"]})
    versions = report._distinct([v for r in rows for v in r["versions"]])
    lines = [f"# {table.title}", "",
             "Generated by `python tools/reproduction_tables.py` from the run directories under "
             f"`{RUNS_DIR}/{table.name}/` (config.json, eval.json, metrics.jsonl per seed).", "",
             f"- Budget: {table.budget}.",
             "- Steps and model size per cell: " + "; ".join(budgets) + ".",
             f"- Device: {', '.join(devices) or 'n/a'}.",
             "- Library versions: " + "; ".join(", ".join(f"{k} {v}" for k, v in sorted(e.items()))
                                                for e in versions) + ".",
             "- Score: D4RL normalised score, mean +- standard error across training seeds (each "
             "seed's score is the mean over its evaluation episodes).", ""]
    if not datasets:
        lines += ["No cell has been run yet.", ""]
    else:
        lines += ["| dataset | " + " | ".join(c.label for c in columns) + " |",
                  "|---|" + "---|" * len(columns)]
        for d in datasets:
            lines.append(f"| {d} | " + " | ".join(_fmt(cells.get((d, c.key))) for c in columns)
                         + " |")
        lines.append("")
        if table.view is not None:
            lines += table.view(cells)
        if any(r["left_fraction"] is not None for r in rows):
            lines += _cell_statistics(
                "Goal reaching (Maze2D; mean across seeds): episodes that reached the goal / of "
                "those, episodes that left its radius again (the detour).",
                datasets, columns, cells, _goal_reaching_entry)
        if any(r.get("full_length_fraction") is not None for r in rows):
            lines += _cell_statistics(
                "Episodes (locomotion; mean across seeds): the share that lasted all 1,000 steps "
                "without falling / the mean return per step. Hopper's alive bonus alone gives "
                "about 1 a step: a hopper that stands still lasts 1,000 steps at about 1 (a "
                "normalised score near 31) without moving forward.",
                datasets, columns, cells, _episodes_entry)
        lines += _cell_statistics(
            "Compute: each cell's training + evaluation wall time, summed over its seeds (seeds "
            "trained and evaluated in one program count once), and its devices. A column that "
            "re-evaluates another's checkpoints (a target return, a planner setting) shows that "
            "column's training minutes; a cell that shared its device with other jobs ran slower "
            "than it would alone.", datasets, columns, cells, _minutes_entry)
        lines += _cell_statistics(
            "Training data: the dataset file of each cell (sha256 prefix and episodes, from each "
            "run's data.json; runs collected before runs recorded it show \"not recorded\"; "
            "\"no summary\": neither results/reproduction/datasets/ nor results/datasets/ "
            "summarises that file).",
            datasets, columns, cells, _data_entry)
        lines += _mixed_data_lines(datasets, columns, cells)
    lines += ["## The paper's claims at this budget", ""]
    lines += [f"- **{status}**: {text}. {why}." for text, status, why in claims]
    if checks:
        lines += ["", "## Checks of the baselines at this budget", ""]
        lines += [f"- **{status}**: {text}. {why}." for text, status, why in checks]
    if table.notes:
        lines += ["", "## Notes", ""] + [f"- {note}" for note in table.notes]
    lines += ["", "## Commands", "",
              "Each cell, with WORK a scratch folder (then `--collect WORK`):", "", "```bash"]
    for c in table.columns:
        lines.append(table.command(c, "DATASET", f"WORK/{table.name}", arg="ARG"))
    lines += ["```", "",
              "DATASET is the row's name; ARG is the experiment file's argument for it"
              + (f" ({table.arg_help})" if table.arg_help else "") + ".", ""]
    record = {"table": table.name, "title": table.title, "budget": table.budget,
              "cells": [dict(column=k, **v) for (_, k), v in sorted(cells.items())],
              "claims": [{"claim": t, "status": s, "evidence": w} for t, s, w in claims],
              "checks": [{"check": t, "status": s, "evidence": w} for t, s, w in checks]}
    return "\n".join(lines), record


def _table_files(table: Table, cells: dict) -> dict[str, str]:
    """{file name: content} of a table's markdown and JSON (what `build` writes, `check` reads)."""
    text, record = render(table, cells)
    return {f"{table.name}.md": text,
            f"{table.name}.json": json.dumps(record, indent=2, allow_nan=False) + "\n"}


def build(runs_dir: str, out_dir: str, plots: bool = True,
          tables: Sequence[Table] = TABLES) -> dict[str, str]:
    """Writes out_dir/<table>.md / .json (and .png) for every table with at least one cell;
    returns {path: content} of the text files."""
    written = {}
    for table in tables:
        cells = table_cells(table, runs_dir)
        if not cells:
            continue
        written.update({os.path.join(out_dir, name): content
                        for name, content in _table_files(table, cells).items()})
        if plots:
            from dstacks_jax.envs.plots import plot_score_bars

            names = {c.key: c.label for c in table.columns}
            datasets = {d for d, _ in cells}
            # One dataset (the architecture grid): name it once in the title, not on every bar.
            only = datasets.pop() if len(datasets) == 1 else None
            bars = {(names[k] if only else f"{d}\n{names[k]}"): (v["score_mean"],
                                                                  v["score_stderr"] or 0.0)
                    for (d, k), v in cells.items()}
            name = f"{table.name} ({only})" if only else table.name
            fig = plot_score_bars(bars, title=f"{name}: mean +- s.e. across seeds")
            os.makedirs(out_dir, exist_ok=True)
            fig.savefig(os.path.join(out_dir, f"{table.name}.png"), dpi=100)
    for path, content in written.items():
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            f.write(content)
    return written


def check(runs_dir: str, out_dir: str) -> list[str]:
    """The committed tables that differ from what `build` would write."""
    stale = []
    for table in TABLES:
        cells = table_cells(table, runs_dir)
        if not cells:
            continue
        for name, content in _table_files(table, cells).items():
            path = os.path.join(out_dir, name)
            if not os.path.exists(path) or open(path).read() != content:
                stale.append(path)
    return stale


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--collect", metavar="WORK_ROOT",
                        help="first copy the finished runs under WORK_ROOT/<table>/ in")
    parser.add_argument("--check", action="store_true", help="exit 1 if a table is out of date")
    parser.add_argument("--missing", metavar="WORK_ROOT",
                        help="print the commands of the cells not yet run (fewer than 3 seeds), "
                             "one job per line, into WORK_ROOT/<table>/, and exit")
    parser.add_argument("--table", action="append", default=[], help="with --missing: only "
                        "this table (repeatable)")
    parser.add_argument("--dataset", action="append", default=[], help="with --missing: only "
                        "this dataset (repeatable)")
    parser.add_argument("--root", default=ROOT, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    runs_dir, out_dir = (os.path.join(args.root, p) for p in (RUNS_DIR, OUT_DIR))
    unknown = sorted(set(args.table) - {t.name for t in TABLES}) + sorted(
        set(args.dataset) - {d for t in TABLES for d in t.datasets})
    if unknown:
        parser.error(f"unknown table or dataset {unknown}; tables {[t.name for t in TABLES]}, "
                     f"datasets {sorted({d for t in TABLES for d in t.datasets})}")
    if (args.table or args.dataset) and not args.missing:
        parser.error("--table and --dataset select cells for --missing")
    if args.missing:
        waiting: list[str] = []
        for line in missing_commands(args.missing, runs_dir, TABLES, args.table, args.dataset,
                                     waiting):
            print(line)
        if waiting:
            print(f"{len(waiting)} cells assemble other cells' modules and wait for their runs "
                  f"in {args.missing}: run --missing again once the lines above finish "
                  f"({', '.join(waiting)})", file=sys.stderr)
        return 0
    try:
        if args.check:
            stale = check(runs_dir, out_dir)
            for path in stale:
                print(f"out of date: {path} (run python tools/reproduction_tables.py)")
            return 1 if stale else 0
        if args.collect:
            for cell in collect(args.collect, runs_dir):
                print(f"collected {os.path.relpath(cell, args.root)}")
        for path in build(runs_dir, out_dir):
            print(f"wrote {os.path.relpath(path, args.root)}")
    except report.ReportError as error:  # a run that does not belong in its cell
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
