"""Writes results/quickstart_cpu.json, the quickstart's committed record, from finished runs.

    python tools/quickstart_record.py RUN_DIR... --timed SECONDS --timed SECONDS ... \
        [--out results/quickstart_cpu.json]

Each RUN_DIR is the work directory of one training seed of
`dstacks run --config experiments/quickstart.py --config.seed=S`, after
`python -m dstacks_jax.baselines.compare RUN_DIR` (behaviour cloning and random on the same data,
for the stack's training wall time, on the same evaluation seeds). Each `--timed` is the wall
time of one run of the README's command (`time dstacks run --config experiments/quickstart.py`
in a fresh clone with an empty data directory); the record's `total_wall_time_s` is their
median. The README's quickstart table is generated from the record (tools/readme_tables.py).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
from typing import Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMAND = "dstacks run --config experiments/quickstart.py"
SEED_COMMAND = COMMAND + " --config.seed=S --workdir RUN_DIR"
COMPARE_COMMAND = "python -m dstacks_jax.baselines.compare RUN_DIR"


class RecordError(ValueError):
    """A run directory lacks a file the record needs (names the file)."""


def _read(path: str):
    try:
        with open(path) as f:
            if path.endswith(".jsonl"):
                return [json.loads(line) for line in f if line.strip()]
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise RecordError(f"{path}: {e}") from e


def _score(entry: dict) -> dict:
    return {"score_mean": entry["score_mean"], "score_stderr": entry["score_stderr"],
            "scores": entry["scores"]}


def seed_row(run_dir: str) -> dict:
    """One training seed: the stack's score and goal statistics, BC's and random's on the same
    evaluation seeds, and the training speed."""
    config = _read(os.path.join(run_dir, "config.json"))
    evaluation = _read(os.path.join(run_dir, "eval.json"))
    baselines = _read(os.path.join(run_dir, "baselines.json"))
    metrics = _read(os.path.join(run_dir, "metrics.jsonl"))
    # BC and random must have been evaluated on the stack's evaluation seeds. (The stack may
    # have been evaluated again since, with other planner settings: training does not read them.)
    for key in ("num_episodes", "eval_seed"):
        if baselines.get(key) != evaluation.get(key):
            raise RecordError(f"{run_dir}: baselines.json has {key} {baselines.get(key)!r}, "
                              f"eval.json {evaluation.get(key)!r}")
    # The first logging interval includes the train step's compilation.
    rates = [m["steps_per_second"] for m in metrics if "steps_per_second" in m][1:]
    return {
        "seed": config["seed"], "train_steps": config["train"]["steps"],
        "stack": {**_score(evaluation), "goal_reaching": evaluation.get("goal_reaching"),
                  "planner": evaluation.get("planner")},
        "bc": {**_score(baselines["bc"]), "train_steps": baselines["bc"]["train_steps"],
               "train_wall_time_s": baselines["bc"]["train_wall_time_s"],
               "config": baselines["bc"]["config"]},
        "random": _score(baselines["random"]),
        "stack_train_wall_time_s": baselines["stack_train_wall_time_s"],
        "train_steps_per_second_median": statistics.median(rates) if rates else None,
        "eval_wall_time_s": evaluation.get("wall_time_s"),
        "num_episodes": evaluation["num_episodes"], "eval_seed": evaluation["eval_seed"],
        "device": evaluation.get("device"), "versions": evaluation.get("versions"),
    }


def build_record(run_dirs: Sequence[str], timed: Sequence[float],
                 notes: Sequence[str] = ()) -> dict:
    rows = [seed_row(d) for d in run_dirs]
    versions = [r.pop("versions") for r in rows]
    if any(v != versions[0] for v in versions):
        raise RecordError("the runs were made with different library versions")
    stack = [r["stack"]["score_mean"] for r in rows]
    bc = [r["bc"]["score_mean"] for r in rows]
    return {
        "what": "the README's quickstart (experiments/quickstart.py) per training seed, each "
                "against behaviour cloning and a random policy on the same data, the stack's "
                "training wall time and the same evaluation seeds",
        "command": COMMAND, "seed_command": SEED_COMMAND, "compare_command": COMPARE_COMMAND,
        "total_wall_time_s": statistics.median(timed) if timed else None,
        "total_wall_time_note": "median of the timed runs: the README's command in a fresh clone "
                                "with an empty data directory (dataset generation, compilation, "
                                "training, evaluation)",
        "timed_runs_wall_time_s": list(timed),
        "machine": {"platform": "cpu", "cpu_count": os.cpu_count(),
                    "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
        "versions": versions[0],
        "seeds": rows,
        "notes": list(notes),
        "summary": {"stack_mean": statistics.fmean(stack), "bc_mean": statistics.fmean(bc),
                    "stack_over_bc": statistics.fmean(stack) / statistics.fmean(bc),
                    "stack_beats_bc_on_every_seed": all(s > b for s, b in zip(stack, bc)),
                    "num_seeds": len(rows)},
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", help="one work directory per training seed")
    parser.add_argument("--timed", action="append", default=[], type=float, metavar="SECONDS",
                        help="wall time of one run of the README's command (repeat per run)")
    parser.add_argument("--note", action="append", default=[],
                        help="a remark about how the runs were made (repeatable)")
    parser.add_argument("--out", default=os.path.join(ROOT, "results", "quickstart_cpu.json"))
    args = parser.parse_args(argv)
    try:
        record = build_record(args.run_dirs, args.timed, args.note)
    except (RecordError, KeyError, ValueError) as e:
        print(f"quickstart_record: error: {e}", file=sys.stderr)
        return 2
    with open(args.out, "w") as f:
        json.dump(record, f, indent=1)
    s = record["summary"]
    print(f"wrote {args.out}: stack {s['stack_mean']:.1f} vs BC {s['bc_mean']:.1f} "
          f"({s['stack_over_bc']:.2f}x) over {s['num_seeds']} seeds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
