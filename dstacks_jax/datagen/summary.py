"""Summaries of dataset files for results/datasets/: size, episodes, return distribution, flags,
the behaviour policy's score and the generator's metadata.

    python -m dstacks_jax.datagen.summary $DSTACKS_DATA/hopper-*.hdf5 --out results/datasets
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np

from dstacks_jax.data.episodes import arrays_sha256
from dstacks_jax.data.hdf5 import load_episodes
from dstacks_jax.datagen.policy_files import file_sha256
from dstacks_jax.envs.scores import normalized_score


def _distribution(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"count": 0}
    q = np.percentile(values, [5, 25, 50, 75, 95])
    return {"count": int(values.size), "mean": float(values.mean()), "std": float(values.std()),
            "min": float(values.min()), "p05": float(q[0]), "p25": float(q[1]),
            "median": float(q[2]), "p75": float(q[3]), "p95": float(q[4]),
            "max": float(values.max())}


def summarize_dataset(path: str, env_name: str | None = None) -> dict[str, Any]:
    """Summary of one D4RL-layout file (or Minari folder). Episode returns count every episode;
    `complete_*` only those that ended by termination or the time limit, not a cut stream end."""
    episodes = load_episodes(path)
    ends = episodes.episode_starts + episodes.episode_lengths - 1
    returns = np.add.reduceat(episodes.rewards.astype(np.float64), episodes.episode_starts)
    meta = dict(episodes.metadata)
    env_name = env_name or meta.get("env_name")
    summary = {
        "file": os.path.basename(path), "steps": int(episodes.rewards.size),
        "episodes": int(episodes.episode_lengths.size),
        "terminals": int(episodes.terminals.sum()), "timeouts": int(episodes.timeouts.sum()),
        "episode_length": _distribution(episodes.episode_lengths.astype(np.float64)),
        "episode_return": _distribution(returns),
        "terminal_episode_fraction": float(episodes.terminals[ends].mean()),
    }
    if env_name:
        summary["env_name"] = env_name
        try:
            summary["episode_normalized_score"] = _distribution(
                np.asarray(normalized_score(env_name, returns), np.float64))
        except (KeyError, ValueError):
            pass
    # A Minari dataset is a folder: no single file to hash.
    summary["sha256"] = file_sha256(path) if os.path.isfile(path) else None
    summary["arrays_sha256"] = arrays_sha256(episodes)  # the data alone, without the metadata
    for key in ("dataset", "kind", "generator", "generator_config", "behaviour_policy",
                "library_versions", "seed", "physics"):
        if key in meta:
            summary[key] = meta[key]
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dstacks_jax.datagen.summary")
    parser.add_argument("paths", nargs="+", help="dataset files")
    parser.add_argument("--out", required=True, help="directory for <dataset>.json summaries")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    for path in args.paths:
        summary = summarize_dataset(path)
        name = os.path.splitext(os.path.basename(path))[0]
        with open(os.path.join(args.out, f"{name}.json"), "w") as f:
            json.dump(summary, f, indent=2)
        r = summary["episode_return"]
        print(f"{name}: {summary['steps']:,} steps, {summary['episodes']:,} episodes, return "
              f"{r.get('mean', float('nan')):.1f} +- {r.get('std', float('nan')):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
