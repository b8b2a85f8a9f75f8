"""Rewrites the result tables of README.md and docs/performance.md from the JSON under results/.

A table lives between two markers, and everything between them is generated:

    <!-- table:quickstart -->
    ...
    <!-- /table:quickstart -->

    python tools/readme_tables.py           # rewrite the tables in place
    python tools/readme_tables.py --check   # exit 1 if a file differs from what it would write

tests/test_readme.py fails when a committed table differs from its JSON. Each table's source
file is named under it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from typing import Callable

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCUMENTS = ("README.md", os.path.join("docs", "performance.md"))
_BLOCK = re.compile(r"(<!-- table:([a-z0-9_]+) -->\n)(.*?)(<!-- /table:\2 -->)", re.S)


class TableError(ValueError):
    """A marker names no table, or a results file lacks what its table needs (names the file)."""


def _load(root: str, path: str) -> dict:
    full = os.path.join(root, path)
    try:
        with open(full) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise TableError(f"{path}: cannot read the results file ({e})") from e


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _score(mean: float, stderr: float | None) -> str:
    return f"{mean:.1f}" if stderr is None else f"{mean:.1f} +- {stderr:.1f}"


def _num(value: float, digits: int = 0) -> str:
    return f"{value:,.{digits}f}"


# ---------------------------------------------------------------------------------------------
# The quickstart: per training seed, the stack against behaviour cloning (and random)

QUICKSTART_FILE = "results/quickstart_cpu.json"


def _mean_stderr(entry, where: str) -> tuple[float, float | None]:
    """A score as {"mean", "stderr"}, {"score_mean", "score_stderr"} or a bare number."""
    if isinstance(entry, (int, float)):
        return float(entry), None
    if isinstance(entry, dict):
        for mean, stderr in (("mean", "stderr"), ("score_mean", "score_stderr")):
            if mean in entry:
                value = entry.get(stderr)
                return float(entry[mean]), None if value is None else float(value)
    raise TableError(f"{QUICKSTART_FILE}: {where} is not a score ({entry!r})")


def quickstart_rows(data: dict) -> list[dict]:
    """[{"seed", "stack", "bc", "random"}] with (mean, stderr) scores ("random" may be None).

    Reads either a list of per-seed rows, {"seeds": [{"seed": 0, "stack": ..., "bc": ...,
    "random": ...}, ...]} (also under "rows"), or per-seed entries {"training_seeds": {"seed0":
    {...}}}; a score is {"mean", "stderr"}, {"score_mean", "score_stderr"} or a number.
    """
    raw = data.get("seeds", data.get("rows"))
    if raw is None and isinstance(data.get("training_seeds"), dict):
        raw = [{"seed": int(re.sub(r"\D", "", name) or i), **entry}
               for i, (name, entry) in enumerate(data["training_seeds"].items())]
    if not isinstance(raw, list) or not raw:
        raise TableError(f"{QUICKSTART_FILE}: no per-seed rows ('seeds', 'rows' or "
                         f"'training_seeds')")
    rows = []
    for i, entry in enumerate(raw):
        for key in ("stack", "bc"):
            if key not in entry:
                raise TableError(f"{QUICKSTART_FILE}: seed row {i} has no '{key}' score")
        rows.append({"seed": int(entry.get("seed", i)),
                     "stack": _mean_stderr(entry["stack"], f"row {i} stack"),
                     "bc": _mean_stderr(entry["bc"], f"row {i} bc"),
                     "random": (_mean_stderr(entry["random"], f"row {i} random")
                                if entry.get("random") is not None else None)})
    return rows


def quickstart(root: str) -> str:
    data = _load(root, QUICKSTART_FILE)
    rows = quickstart_rows(data)
    with_random = all(r["random"] is not None for r in rows)
    header = ["training seed", "Decision Stack", "behaviour cloning"] + (
        ["random"] if with_random else [])
    body = []
    for r in rows:
        body.append([str(r["seed"]), _score(*r["stack"]), _score(*r["bc"])]
                    + ([_score(*r["random"])] if with_random else []))
    mean = lambda key: sum(r[key][0] for r in rows) / len(rows)  # noqa: E731
    body.append([f"mean of {len(rows)}", f"{mean('stack'):.1f}", f"{mean('bc'):.1f}"]
                + ([f"{mean('random'):.1f}"] if with_random else []))
    notes = [f"Normalised score (mean +- standard error over evaluation episodes), from "
             f"`{QUICKSTART_FILE}`"]
    command = data.get("command") or (data.get("official_run") or {}).get("command")
    if command:
        notes.append(f"command: `{command}`")
    wall = data.get("total_wall_time_s", (data.get("official_run") or {}).get("total_wall_time_s"))
    if data.get("seed_command") and data.get("compare_command"):
        notes.append(f"training seed S: `{data['seed_command']}`, then "
                     f"`{data['compare_command']}` (BC for the stack's training wall time)")
    summary = data.get("summary")
    if isinstance(summary, dict) and "stack_over_bc" in summary:
        wins = sum(r["stack"][0] > r["bc"][0] for r in rows)
        notes.append(f"the stack's mean is {summary['stack_over_bc']:.2f}x BC's; it beats BC on "
                     f"{wins} of {len(rows)} seeds")
    if isinstance(wall, (int, float)):
        timed = data.get("timed_runs_wall_time_s") or []
        notes.append(f"wall time of one run from an empty data directory: "
                     f"{int(wall) // 60} min {int(wall) % 60} s"
                     + (f" (median of {len(timed)} runs, each from a fresh clone)"
                        if len(timed) > 1 else ""))
    rates = [r["train_steps_per_second_median"] for r in data.get("seeds", [])
             if isinstance(r, dict) and r.get("train_steps_per_second_median")]
    if rates:
        notes.append(f"training ran at {min(rates):.1f}-{max(rates):.1f} steps/s")
    machine = data.get("machine")
    if isinstance(machine, dict):
        machine = ", ".join(f"{k} {v}" for k, v in machine.items())
    if machine:
        notes.append(f"machine: {machine}")
    versions = data.get("versions")
    if isinstance(versions, dict) and versions:
        notes.append("versions: " + ", ".join(f"{k} {v}" for k, v in sorted(versions.items())))
    return _table(header, body) + "\n" + "; ".join(notes) + ".\n"


# ---------------------------------------------------------------------------------------------
# Fast samplers on a trained model

RETENTION_FILE = "results/bench/retention_quickstart_ddpm200_cpu.json"
_SAMPLER_NAMES = {"ddpm": "DDPM-{n}", "ddim": "DDIM-{n}", "warm": "warm start {n}"}


def _sampler_name(name: str, calls: int | None = None) -> str:
    match = re.fullmatch(r"(ddpm|ddim|warm)(\d*)", name)
    if not match:
        return name
    kind, n = match.groups()
    return _SAMPLER_NAMES[kind].format(n=n or calls or "")


def retention(root: str) -> str:
    data = _load(root, RETENTION_FILE)
    body = [[_sampler_name(r["sampler"], r["denoiser_calls"]), str(r["denoiser_calls"]),
             _score(r["score_mean"], r["score_stderr"]), f"{r['score_ratio']:.2f}",
             _num(r["eval_s"]), f"{r['speedup']:.1f}"] for r in data["rows"]]
    header = ["sampler", "U-Net calls per env step", "score", "ratio to DDPM",
              "evaluation wall time (s)", "speedup"]
    return (_table(header, body) + f"\n{data['rows'][0]['denoiser_calls']}-step quickstart "
            f"model, {data['options']['retention_episodes']} episodes on the same seeds, "
            f"{data['device']['cpu_count']}-core CPU: `{RETENTION_FILE}`.\n")


# ---------------------------------------------------------------------------------------------
# Environment steps per second

ENV_FILES = ("results/bench/bench_envs_cpu_sweep.json",
             "results/bench/bench_envs_gpu_sweep_maze2d_h200.json")
_PHYSICS = {"cpu": "MuJoCo C", "mjx": "MJX"}


def env_steps(root: str) -> str:
    rows: dict[tuple[str, str, str], dict[int, float]] = {}
    sizes: set[int] = set()
    for path in ENV_FILES:
        data = _load(root, path)
        device = data["device"]
        where = (f"{device['cpu_count']}-core CPU" if device["platform"] == "cpu"
                 else device["kind"])
        for r in data["results"]:
            if "env_steps_per_s" not in r:
                continue
            place = where if r["backend"] == "mjx" or device["platform"] == "cpu" else (
                f"{where} host ({device['cpu_count']} cores)")
            rows.setdefault((r["env"], _PHYSICS.get(r["backend"], r["backend"]), place),
                            {})[r["num_envs"]] = r["env_steps_per_s"]
            sizes.add(r["num_envs"])
    columns = sorted(sizes)
    body = [[env, physics, place] + [_num(v[n]) if n in v else "" for n in columns]
            for (env, physics, place), v in rows.items()]
    header = ["env", "physics", "device"] + [_num(n) for n in columns]
    return (_table(header, body) + "\nEnvironment steps per second by number of seeds (random "
            "policy); " + ", ".join(f"`{p}`" for p in ENV_FILES) + ".\n")


# ---------------------------------------------------------------------------------------------
# GPU: the observation plan at the paper's size, and the train step

SAMPLER_FILE = "results/bench/sampler_f32_large_batches_h200.json"
TRAIN_FILES = (("results/bench/train_two_stage_bias_h100.json", "current"),
               ("results/bench/train_fused_attention_h100.json",
                "before the two-stage bias gradients"))


def gpu_plan(root: str) -> str:
    data = _load(root, SAMPLER_FILE)
    batches = sorted({p["batch"] for p in data["plans"]})
    by_sampler: dict[str, dict[int, dict]] = {}
    for p in data["plans"]:
        by_sampler.setdefault(p["sampler"], {})[p["batch"]] = p
    body = []
    for sampler, plans in by_sampler.items():
        body.append([_sampler_name(sampler, next(iter(plans.values()))["denoising_steps"])]
                    + [f"{plans[b]['latency_ms']:,.1f} ms ({plans[b]['plans_per_s']:,.0f}/s, "
                       f"{plans[b]['ratio_to_floor']:.2f}x floor)" if b in plans else ""
                       for b in batches])
    header = ["sampler"] + [f"batch {_num(b)}" for b in batches]
    dtype = data["plans"][0]["dtype"]
    return (_table(header, body) + f"\nOne observation plan at the paper's size with "
            f"classifier-free guidance, {dtype} (JAX's default matmul precision), "
            f"{data['device']['device_kind']}, jax {data['versions']['jax']}: "
            f"`{SAMPLER_FILE}`.\n")


def gpu_train(root: str) -> str:
    body = []
    kinds = []
    for path, label in TRAIN_FILES:
        data = _load(root, path)
        kinds.append(data["device"]["device_kind"])
        for r in data["rows"]:
            body.append([label, str(r["batch"]), str(r["steps_per_call"]),
                         f"{r['fused_ms']:.2f}",
                         f"{r['pipelined_ms']:.2f}" if "pipelined_ms" in r else "",
                         f"{r['floor_ms']:.2f}", f"`{os.path.basename(path)}`"])
    header = ["library", "batch", "steps per call", "ms per step",
              "ms per step, calls pipelined", "floor (ms)", "file"]
    return (_table(header, body) + f"\nThe fused three-module train step at the paper's size "
            f"(hopper), float32, {', '.join(sorted(set(kinds)))}; files under "
            f"`results/bench/`.\n")


# ---------------------------------------------------------------------------------------------
# The paper's claims in the reproduction tables

def _reproduction_files(root: str) -> list[str]:
    """The JSON of every table tools/reproduction_tables.py defines, each followed by its
    budget=gpu twin. A budget=cpu table must exist; a twin is written once one of its cells has
    run, so a missing one is left out."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import reproduction_tables  # its table list is the one source of which tables exist

    paths = []
    for table in reproduction_tables.CPU_TABLES:
        paths.append(f"results/reproduction/{table.name}.json")
        twin_path = f"results/reproduction/{reproduction_tables.at_gpu_budget(table).name}.json"
        if os.path.exists(os.path.join(root, twin_path)):
            paths.append(twin_path)
    return paths


def reproduction_claims(root: str) -> str:
    files = _reproduction_files(root)
    body = []
    for path in files:
        data = _load(root, path)
        try:
            claims = [(c["claim"], c["status"], c["evidence"]) for c in data["claims"]]
            table = data["table"]
        except (KeyError, TypeError) as e:
            raise TableError(f"{path}: a claim lacks {e}") from e
        body += [[f"[{table}](results/reproduction/{table}.md)", claim, f"**{status}**",
                  evidence.replace("|", "/")] for claim, status, evidence in claims]
    header = ["table", "the paper's claim", "at the table's budget", "numbers"]
    return (_table(header, body) + "\nEach claim as `tools/reproduction_tables.py` marks it "
            "from the committed runs; " + ", ".join(f"`{p}`" for p in files)
            + ".\n")


TABLES: dict[str, Callable[[str], str]] = {
    "quickstart": quickstart, "retention": retention, "env_steps": env_steps,
    "gpu_plan": gpu_plan, "gpu_train": gpu_train, "reproduction_claims": reproduction_claims,
}


def update(text: str, root: str = ROOT) -> str:
    """`text` with every marked table regenerated."""
    def render(match: re.Match) -> str:
        name = match.group(2)
        if name not in TABLES:
            raise TableError(f"no table named {name!r} (known: {', '.join(sorted(TABLES))})")
        return match.group(1) + TABLES[name](root) + match.group(4)

    return _BLOCK.sub(render, text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="write nothing; exit 1 if a table differs from its JSON")
    parser.add_argument("files", nargs="*", default=[os.path.join(ROOT, d) for d in DOCUMENTS])
    args = parser.parse_args(argv)
    stale = []
    for path in args.files:
        with open(path) as f:
            text = f.read()
        new = update(text)
        if new != text:
            stale.append(path)
            if not args.check:
                with open(path, "w") as f:
                    f.write(new)
    if args.check and stale:
        print("tables out of date (run python tools/readme_tables.py): " + ", ".join(stale),
              file=sys.stderr)
        return 1
    for path in ([] if args.check else stale):
        print(f"rewrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
