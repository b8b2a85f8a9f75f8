"""Writes the record of how the data-derived target return was chosen: sweeps of the target over
checkpoints (`dstacks sweep --sweep=target_return`) on a validation evaluation seed, next to the
quantiles of the dataset's start returns that the values correspond to.

    python tools/target_return_record.py --dataset /data/hopper-medium.hdf5 \\
        --returns_scale 400 --out results/reproduction/target_return_choice.json \\
        RUN_DIR_SEED_0 RUN_DIR_SEED_1

Each RUN_DIR holds sweep_target_return.json; the record keeps every value's score per
checkpoint, their mean over checkpoints, and the quantiles of the data's start returns.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys

import numpy as np

QUANTILES = (0.5, 0.75, 0.9, 0.95, 0.99, 1.0)


def build_record(run_dirs: list[str], dataset: str, returns_scale: float, gamma: float,
                 command: str) -> dict:
    from dstacks_jax.data.hdf5 import load_episodes
    from dstacks_jax.data.windows import start_return
    from dstacks_jax.datagen.policy_files import file_sha256
    from dstacks_jax.report import library_versions

    sweeps = []
    for run_dir in run_dirs:
        with open(os.path.join(run_dir, "sweep_target_return.json")) as f:
            sweeps.append(json.load(f))
    values = [row["value"] for row in sweeps[0]["values"]]
    for sweep in sweeps[1:]:
        if [row["value"] for row in sweep["values"]] != values:
            raise ValueError("the sweeps cover different target values; sweep the same values")
    episodes = load_episodes(dataset)
    scores = np.array([[row["score_mean"] for row in s["values"]] for s in sweeps])
    return {
        "what": "stack target-return sweep on a validation evaluation seed",
        "command": command,
        "dataset": {"file": os.path.basename(dataset), "sha256": file_sha256(dataset),
                    "episodes": int(episodes.num_episodes), "gamma": gamma,
                    "returns_scale": returns_scale},
        "start_return_quantiles": {f"{q:g}": start_return(episodes, gamma, returns_scale, q)
                                   for q in QUANTILES},
        "checkpoints": [os.path.basename(os.path.normpath(d)) for d in run_dirs],
        "num_episodes": sweeps[0]["num_episodes"],
        "eval_seed": sweeps[0].get("eval_seed"),
        "values": [{"target_return": v, "score_mean_per_checkpoint": scores[:, i].tolist(),
                    "score_stderr_per_checkpoint": [s["values"][i]["score_stderr"]
                                                    for s in sweeps],
                    "score_mean": float(scores[:, i].mean()),
                    # Hopper's alive bonus alone gives about 31 over 1,000 steps: a policy that
                    # stands still lasts the whole episode.
                    "lengths_per_checkpoint": [s["values"][i].get("lengths") for s in sweeps]}
                   for i, v in enumerate(values)],
        "wall_time_s": [s["wall_time_s"] for s in sweeps],
        "device": sweeps[0].get("device"), "backend": sweeps[0].get("backend"),
        "machine": {"cpu": platform.processor() or platform.machine(),
                    "cores": os.cpu_count()},
        "versions": library_versions(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dirs", nargs="+")
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--returns_scale", type=float, required=True)
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--command", default="", help="the sweep command, for the record")
    parser.add_argument("--eval_seed", type=int, default=None)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    record = build_record(args.run_dirs, args.dataset, args.returns_scale, args.gamma,
                          args.command)
    if record["eval_seed"] is None:
        record["eval_seed"] = args.eval_seed
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(record, f, indent=2)
    for row in record["values"]:
        print(f"target {row['target_return']:g}: mean score {row['score_mean']:.1f} "
              f"({', '.join(f'{s:.1f}' for s in row['score_mean_per_checkpoint'])})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
