"""Result tables from run directories: markdown, JSON and bar plots, one row per
(table, dataset, method), mean and standard error across training seeds.

A run directory is one training seed's work directory holding config.json (the resolved
experiment, written by training) and eval.json (written by evaluation). Directories given are
searched recursively, so a multi-seed work directory (seed_<s>/ sub-directories) or a folder of
runs can be passed whole.

Grouping, from config.json:
  table    maze2d (Table 1), compositional (action-transformed Maze2D, Table 7),
           locomotion-mdp (Table 2) or locomotion-pomdp (Table 3);
  dataset  data.name (else the file name of data.path), with the env variant appended:
           [pomdp=...], [multi_goal], [dense], [reflect_x] / [rotate30];
  method   the three module kinds, observation/reward/action ("-" for an unused reward module).
Per group: each seed's score is its eval.json score_mean (the mean normalised score of its
episodes); the row's mean is the mean of those and its standard error their sample standard
deviation (ddof 1) / sqrt(number of seeds), undefined (null, shown as "n/a") for one seed.
Every row also names its seeds, episodes per seed, training budget (steps x batch size, model
size), devices and library versions (from eval.json where recorded), and its compute minutes:
training and evaluation wall time summed over its seeds, a multi-seed program counted once.

    dstacks report RUN_DIR... --out DIR      # DIR/report.md, report.json, <table>.png
    python -m dstacks_jax.report RUN_DIR... --out DIR
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Any, Iterable, Sequence

import numpy as np

CONFIG_FILE = "config.json"
EVAL_FILE = "eval.json"
DATA_FILE = "data.json"  # the dataset file a run trained on (name, sha256, size), by the CLI
TABLE_ORDER = ("maze2d", "compositional", "locomotion-mdp", "locomotion-pomdp")


class ReportError(ValueError):
    """A run directory is missing, unreadable or inconsistent with its group."""


def library_versions() -> dict[str, str]:
    """Versions of Python and the libraries a result depends on (recorded in eval.json)."""
    import platform
    from importlib import metadata

    import dstacks_jax

    out = {"python": platform.python_version(), "dstacks_jax": dstacks_jax.__version__}
    for package in ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "mujoco", "mujoco-mjx",
                    "brax", "numpy"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            continue
    return out


def find_runs(paths: Sequence[str]) -> list[str]:
    """Every directory under `paths` (themselves included) holding config.json and eval.json,
    sorted. A path that does not exist, or under which no run is found, is an error."""
    found = set()
    for path in paths:
        if not os.path.isdir(path):
            raise ReportError(f"{path!r} is not a directory")
        before = len(found)
        for root, _, files in os.walk(path):
            if CONFIG_FILE in files and EVAL_FILE in files:
                found.add(os.path.normpath(root))
        if len(found) == before:
            raise ReportError(f"no run (a directory with {CONFIG_FILE} and {EVAL_FILE}) "
                              f"under {path!r}")
    return sorted(found)


def load_run(directory: str) -> dict:
    """One run's record: its grouping labels, seed, score and provenance."""
    config, evaluation = (_read_json(os.path.join(directory, name))
                          for name in (CONFIG_FILE, EVAL_FILE))
    for key in ("score_mean", "num_episodes"):
        if key not in evaluation:
            raise ReportError(f"{os.path.join(directory, EVAL_FILE)} has no {key!r}")
    score = evaluation["score_mean"]
    if score is None or not math.isfinite(score):
        raise ReportError(f"{os.path.join(directory, EVAL_FILE)}: score_mean is {score} (an env "
                          f"without D4RL reference returns cannot be tabled)")
    return {"dir": directory, "table": table_of(config), "dataset": dataset_of(config),
            "method": method_of(evaluated_config(config, evaluation)), "seed": config.get("seed"),
            "score": float(score), "num_episodes": int(evaluation["num_episodes"]),
            "eval_seed": evaluation.get("eval_seed"), "step": evaluation.get("step"),
            "budget": budget_of(config), "device": evaluation.get("device"),
            "versions": evaluation.get("versions"),
            "left_fraction": evaluation.get("goal_reaching", {}).get("left_fraction"),
            "arrived_fraction": evaluation.get("goal_reaching", {}).get("arrived_fraction"),
            "data_file": training_data(directory),
            **compute_minutes(directory, evaluation),
            **episode_lengths(config, evaluation)}


def compute_minutes(directory: str, evaluation: dict) -> dict:
    """A run's wall time in minutes, {"train_minutes", "eval_minutes"} (None where unrecorded),
    each divided by the number of seeds that shared its program (eval.json's seeds_in_rollout:
    `dstacks run --seeds` trains and evaluates them in one), so summing over a cell's seeds
    counts each program once."""
    sharing = int(evaluation.get("seeds_in_rollout") or 1)
    try:
        train_s = train_seconds(directory)[0]
    except FileNotFoundError:  # nothing records its training time
        train_s = None
    except (ValueError, KeyError, ZeroDivisionError) as e:  # a record that cannot be read
        raise ReportError(f"{directory}: cannot read its training time: {e!r}") from e
    eval_s = evaluation.get("wall_time_s")
    return {"train_minutes": None if train_s is None else train_s / 60.0 / sharing,
            "eval_minutes": None if eval_s is None else float(eval_s) / 60.0 / sharing}


def training_data(directory: str) -> dict | None:
    """The dataset file a run trained on, {"sha256": its first 12 hex digits, "episodes": N,
    "arrays_sha256": the first 12 of its arrays' hash, None in records from before runs hashed
    them}, from its data.json; None for a run without one. Two files of one dataset name can
    differ (a locomotion dataset regenerated on another CPU), so a table says which file each
    cell used."""
    path = os.path.join(directory, DATA_FILE)
    if not os.path.exists(path):
        return None
    record = _read_json(path)
    for key in ("sha256", "episodes"):
        if key not in record:
            raise ReportError(f"{path} has no {key!r}")
    arrays = record.get("arrays_sha256")
    return {"sha256": record["sha256"][:12], "episodes": int(record["episodes"]),
            "arrays_sha256": arrays[:12] if arrays else None}


TRAIN_TIME_FILE = "train_time.json"  # {"train_wall_time_s": float}, written by a wrapper script


def train_seconds(workdir: str) -> tuple[float, str]:
    """(seconds, where from) of a run's training wall time recorded in `workdir`.

    Looks, in order, for a `train_wall_time_s` key in eval.json, then in train_time.json, then
    for loop.fit's `elapsed_s` in metrics.jsonl (summed over resumed fit calls), and otherwise
    rebuilds it from metrics.jsonl: each record's (step - previous step) /
    steps_per_second is the wall time of that logging interval (the first one includes the
    train step's compilation; data loading and state initialisation are not counted).
    """
    for name in ("eval.json", TRAIN_TIME_FILE):
        path = os.path.join(workdir, name)
        if os.path.exists(path):
            with open(path) as f:
                value = json.load(f).get("train_wall_time_s")
            if value is not None:
                return float(value), name
    path = os.path.join(workdir, "metrics.jsonl")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{workdir} has no recorded train time (eval.json / "
                                f"{TRAIN_TIME_FILE} key train_wall_time_s) and no metrics.jsonl")
    total, last_step, record = 0.0, 0, None
    elapsed_total, elapsed_last, has_elapsed = 0.0, 0.0, True
    with open(path) as f:
        for line in f:
            if not line.strip():
                continue
            record = json.loads(line)
            total += (record["step"] - last_step) / record["steps_per_second"]
            last_step = record["step"]
            if "elapsed_s" not in record:
                has_elapsed = False
                continue
            if record["elapsed_s"] < elapsed_last:  # a resumed fit call restarts its clock
                elapsed_total += elapsed_last
            elapsed_last = record["elapsed_s"]
    if record is None or last_step == 0:
        raise ValueError(f"{path} has no training records")
    if has_elapsed:  # loop.fit's own clock (per fit call), summed over resumed calls
        return elapsed_total + elapsed_last, "metrics.jsonl (elapsed_s)"
    return total, "metrics.jsonl (sum of logging intervals)"


LOCOMOTION_EPISODE_LENGTH = 1000  # D4RL's hopper / walker2d / halfcheetah time limit


def episode_lengths(config: dict, evaluation: dict) -> dict:
    """For a locomotion run: the fraction of its episodes that lasted the whole episode (none
    fell) and its mean return per step (hopper's and walker2d's alive bonus alone give about 1
    a step, so a policy that stands still scores a full length at about 1). {} otherwise."""
    lengths, returns = evaluation.get("lengths"), evaluation.get("returns")
    if not table_of(config).startswith("locomotion") or not lengths or not returns:
        return {}
    full = (config.get("eval") or {}).get("max_steps") or LOCOMOTION_EPISODE_LENGTH
    lengths, returns = np.asarray(lengths, float), np.asarray(returns, float)
    return {"full_length_fraction": float(np.mean(lengths >= full)),
            "return_per_step": float(np.mean(returns / np.maximum(lengths, 1.0)))}


def evaluated_config(config: dict, evaluation: dict) -> dict:
    """config.json with the planner settings the evaluation used (eval.json's "planner"), which
    `dstacks evaluate` may have changed from the trained run's."""
    planner = evaluation.get("planner")
    if not planner or not config.get("stack"):
        return config
    return {**config, "stack": _merged(config["stack"], planner)}


def _merged(base: dict, update: dict) -> dict:
    out = dict(base)
    for key, value in update.items():
        out[key] = (_merged(base[key], value) if isinstance(value, dict)
                    and isinstance(base.get(key), dict) else value)
    return out


def table_of(config: dict) -> str:
    env = config.get("env", {})
    name = env.get("name") or config.get("data", {}).get("name", "")
    if name.startswith("maze2d"):
        return "compositional" if env.get("action_transform") else "maze2d"
    return "locomotion-pomdp" if env.get("pomdp") else "locomotion-mdp"


def dataset_of(config: dict) -> str:
    data, env = config.get("data", {}), config.get("env", {})
    name = data.get("name") or os.path.splitext(os.path.basename(data.get("path", "")))[0]
    tags = []
    if env.get("pomdp"):
        tags.append(f"pomdp={env['pomdp']}")
    if env.get("multi_goal"):
        tags.append("multi_goal")
    if env.get("reward") == "dense":
        tags.append("dense")
    if env.get("action_transform"):
        tags.append(env["action_transform"])
    return name + "".join(f" [{t}]" for t in tags)


BASELINE_NAMES = {"bc": "BC", "dt": "DT", "iql": "IQL", "cql": "CQL", "dd": "DD",
                  "diffuser": "Diffuser"}


def method_of(config: dict) -> str:
    """A baseline's name (BC, DD, ...), or a stack's module kinds observation/reward/action
    ("-" for an unused reward module) with its goal schedule in brackets: [progressive] (more
    goal-inpainted plan positions as the episode goes on), [goal hold] (the plan pinned to the
    goal once within its radius)."""
    stack = config.get("stack", {})
    if not stack:
        method = config.get("method")
        return BASELINE_NAMES.get(method, method) if method else "unknown"
    reward = stack["reward"]["kind"] if stack.get("use_reward", True) else "-"
    label = f"{stack['observation']['kind']}/{reward}/{stack['action']['kind']}"
    tags = []
    if stack.get("goal_inpaint") and stack.get("progressive_goal_rate", 0.0) > 0.0:
        tags.append("progressive")
    if stack.get("goal_inpaint") and stack.get("goal_hold_radius", 0.0) > 0.0:
        tags.append("goal hold")
    if stack.get("ordering", "sra") != "sra":
        tags.append(f"order {stack['ordering'].upper()}")
    return label + (f" [{', '.join(tags)}]" if tags else "")


def budget_of(config: dict) -> str:
    """Optimiser steps x batch size and, for diffusion models, the U-Net's size."""
    train, stack = config.get("train", {}), config.get("stack", {})
    if not stack:
        method = config.get("method_config", {})
        text = f"{train.get('steps')} steps x batch {method.get('batch_size')}"
        unet = method.get("unet")
    else:
        text = f"{train.get('steps')} steps x batch {train.get('batch_size')}"
        observation = stack.get("observation", {})
        unet = observation.get("unet") if observation.get("kind") == "diffusion" else None
    if unet:
        text += f", U-Net {unet.get('dim')}x{tuple(unet.get('dim_mults', ()))}"
    return text


def mean_and_stderr(values: Sequence[float]) -> tuple[float, float | None]:
    """(mean, sample std / sqrt(n)); the standard error is None for a single value."""
    x = np.asarray(values, np.float64)
    if x.size == 0:
        raise ValueError("no values")
    stderr = float(np.std(x, ddof=1) / np.sqrt(x.size)) if x.size > 1 else None
    return float(np.mean(x)), stderr


def group_runs(runs: Iterable[dict]) -> list[dict]:
    """Rows of (table, dataset, method) groups, ordered by table, dataset, method."""
    groups: dict[tuple, list[dict]] = {}
    for run in runs:
        groups.setdefault((run["table"], run["dataset"], run["method"]), []).append(run)
    rows = []
    for (table, dataset, method), members in groups.items():
        members.sort(key=lambda r: (r["seed"] is None, r["seed"]))
        seeds = [r["seed"] for r in members]
        if len(set(seeds)) != len(seeds):
            dirs = [r["dir"] for r in members]
            raise ReportError(f"{table} / {dataset} / {method}: training seed listed twice "
                              f"({seeds}) among {dirs}; pass each run once")
        mean, stderr = mean_and_stderr([r["score"] for r in members])
        rows.append({
            "table": table, "dataset": dataset, "method": method,
            "score_mean": mean, "score_stderr": stderr, "num_seeds": len(members),
            "seeds": seeds, "seed_scores": [r["score"] for r in members],
            "episodes_per_seed": sorted({r["num_episodes"] for r in members}),
            "eval_seeds": sorted({r["eval_seed"] for r in members if r["eval_seed"] is not None}),
            "budget": sorted({r["budget"] for r in members}),
            "devices": sorted({r["device"] for r in members if r["device"]}),
            "versions": _distinct([r["versions"] for r in members if r["versions"]]),
            "arrived_fraction": _mean_or_none([r.get("arrived_fraction") for r in members]),
            "left_fraction": _mean_or_none([r.get("left_fraction") for r in members]),
            "full_length_fraction": _mean_or_none([r.get("full_length_fraction")
                                                   for r in members]),
            "return_per_step": _mean_or_none([r.get("return_per_step") for r in members]),
            "train_minutes": _sum_or_none([r.get("train_minutes") for r in members]),
            "eval_minutes": _sum_or_none([r.get("eval_minutes") for r in members]),
            "data_files": _distinct([r["data_file"] for r in members if r["data_file"]]),
            "data_unrecorded": sum(r["data_file"] is None for r in members),
            "dirs": [r["dir"] for r in members]})
    order = {t: i for i, t in enumerate(TABLE_ORDER)}
    rows.sort(key=lambda r: (order.get(r["table"], len(order)), r["table"], r["dataset"],
                             r["method"]))
    return rows


def markdown(rows: Sequence[dict]) -> str:
    """One markdown table per paper table; scores as mean +- standard error across seeds."""
    lines = []
    for table in _tables(rows):
        lines += [f"## {table}", "",
                  "| dataset | method | score | seeds | episodes / seed | budget | device |",
                  "|---|---|---|---|---|---|---|"]
        for r in rows:
            if r["table"] != table:
                continue
            err = "n/a" if r["score_stderr"] is None else f"{r['score_stderr']:.1f}"
            lines.append(
                f"| {r['dataset']} | {r['method']} | {r['score_mean']:.1f} +- {err} | "
                f"{r['num_seeds']} ({', '.join(map(str, r['seeds']))}) | "
                f"{', '.join(map(str, r['episodes_per_seed']))} | {'; '.join(r['budget'])} | "
                f"{', '.join(r['devices']) or 'n/a'} |")
        lines.append("")
    versions = _distinct([v for r in rows for v in r["versions"]])
    if versions:
        lines += ["Library versions: " + "; ".join(
            ", ".join(f"{k} {v}" for k, v in sorted(entry.items())) for entry in versions), ""]
    lines.append("Score: D4RL normalised score; mean across training seeds +- standard error "
                 "(sample std / sqrt(seeds)) of the seeds' mean episode scores.")
    return "\n".join(lines) + "\n"


def write_report(paths: Sequence[str], out_dir: str, plots: bool = True) -> dict:
    """Finds the runs under `paths`, writes out_dir/report.md, report.json and (plots) one bar
    plot per table, out_dir/<table>.png; returns the JSON record."""
    runs = [load_run(d) for d in find_runs(paths)]
    rows = group_runs(runs)
    os.makedirs(out_dir, exist_ok=True)
    record = {"runs": len(runs), "rows": rows}
    with open(os.path.join(out_dir, "report.json"), "w") as f:
        json.dump(record, f, indent=2, allow_nan=False)
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write(markdown(rows))
    if plots:
        from dstacks_jax.envs.plots import plot_score_bars

        for table in _tables(rows):
            members = [r for r in rows if r["table"] == table]
            bars = {f"{r['dataset']}\n{r['method']}": (r["score_mean"], r["score_stderr"] or 0.0)
                    for r in members}
            fig = plot_score_bars(bars, title=f"{table}: mean +- s.e. across seeds")
            fig.savefig(os.path.join(out_dir, f"{table}.png"), dpi=100)
    return record


def _mean_or_none(values: Sequence[float | None]) -> float | None:
    """The mean of the values that are set (Maze2D goal statistics); None if none is."""
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present else None


def _sum_or_none(values: Sequence[float | None]) -> float | None:
    """The sum over a cell's seeds (its compute minutes); None unless every seed recorded one."""
    return None if not values or any(v is None for v in values) else float(sum(values))


def _tables(rows: Sequence[dict]) -> list[str]:
    return list(dict.fromkeys(r["table"] for r in rows))


def _distinct(items: Sequence[Any]) -> list[Any]:
    out = []
    for item in items:
        if item not in out:
            out.append(item)
    return out


def _read_json(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ReportError(f"cannot read {path}: {e}") from e


def main(argv: Sequence[str] | None = None, prog: str = "python -m dstacks_jax.report") -> int:
    """The command line (`dstacks report` / `python -m dstacks_jax.report`); exit code 2 on a
    bad run directory."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dirs", nargs="+", help="run directories or folders holding runs")
    parser.add_argument("--out", required=True, help="where report.md / report.json / plots go")
    parser.add_argument("--no-plots", action="store_true", help="tables only")
    args = parser.parse_args(argv)
    try:
        record = write_report(args.dirs, args.out, plots=not args.no_plots)
    except ReportError as e:
        print(f"report: error: {e}", file=sys.stderr)
        return 2
    print(f"{record['runs']} runs, {len(record['rows'])} rows: "
          f"{os.path.join(args.out, 'report.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
