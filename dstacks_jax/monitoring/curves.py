"""Learning curves from a run's metrics.jsonl: one panel per module, train and validation loss
against the training step (log y axis when every plotted value is positive).

Uses `matplotlib.figure.Figure` directly (no pyplot global state); save with `fig.savefig(path)`.
"""

from __future__ import annotations

import json
import os

import numpy as np
from matplotlib.figure import Figure

ROLE_ORDER = ("observation", "reward", "action")
LEARNING_CURVES_FILE = "learning_curves.png"


def read_metrics(metrics_path: str) -> list[dict]:
    """The records of a metrics.jsonl file (blank lines skipped)."""
    if not os.path.exists(metrics_path):
        raise FileNotFoundError(f"metrics_path={metrics_path!r} does not exist")
    with open(metrics_path) as f:
        return [json.loads(line) for line in f if line.strip()]


def loss_curves(records: list[dict]) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """{role: {"train" | "val": (steps [K], losses [K])}} from metrics records, where the keys
    are "train/<role>/loss" and "val/<role>" (roles in ROLE_ORDER first, then any other)."""
    curves: dict[str, dict[str, list]] = {}
    for record in records:
        for key, value in record.items():
            parts = key.split("/")
            if len(parts) == 3 and parts[0] == "train" and parts[2] == "loss":
                role, kind = parts[1], "train"
            elif len(parts) == 2 and parts[0] == "val":
                role, kind = parts[1], "val"
            else:
                continue
            curves.setdefault(role, {}).setdefault(kind, []).append((record["step"], value))
    ordered = [r for r in ROLE_ORDER if r in curves] + sorted(set(curves) - set(ROLE_ORDER))
    return {role: {kind: (np.array([s for s, _ in points], np.int64),
                          np.array([v for _, v in points], np.float64))
                   for kind, points in curves[role].items()}
            for role in ordered}


def plot_learning_curves(metrics_path: str) -> Figure:
    """A figure with one axis per module: train loss and validation loss vs step."""
    curves = loss_curves(read_metrics(metrics_path))
    if not curves:
        raise ValueError(f"{metrics_path} holds no train/<role>/loss or val/<role> metrics")
    fig = Figure(figsize=(4.0 * len(curves), 3.2))
    axes = np.atleast_1d(fig.subplots(1, len(curves)))
    for ax, (role, kinds) in zip(axes, curves.items()):
        for kind, style in (("train", "-"), ("val", "--")):
            if kind in kinds:
                steps, values = kinds[kind]
                ax.plot(steps, values, style, marker="." if len(steps) < 30 else None,
                        label=kind)
        plotted = np.concatenate([v for _, v in kinds.values()])
        finite = plotted[np.isfinite(plotted)]
        if finite.size and np.all(finite > 0):
            ax.set_yscale("log")
        ax.set_title(f"{role} module")
        ax.set_xlabel("step")
        ax.set_ylabel("loss")
        ax.legend()
    fig.tight_layout()
    return fig


def save_learning_curves(workdir: str, metrics_file: str = "metrics.jsonl") -> str | None:
    """Writes <workdir>/learning_curves.png from <workdir>/<metrics_file>; returns its path, or
    None when there is nothing to plot yet."""
    metrics_path = os.path.join(workdir, metrics_file)
    if not os.path.exists(metrics_path) or not loss_curves(read_metrics(metrics_path)):
        return None
    path = os.path.join(workdir, LEARNING_CURVES_FILE)
    plot_learning_curves(metrics_path).savefig(path, dpi=100)
    return path
