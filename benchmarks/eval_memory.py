"""Peak resident memory (RSS) of `dstacks evaluate` against the number of evaluation seeds.

Trains the quickstart experiment at tiny size on a small synthetic dataset of Maze2D's sizes
(once, into --workdir), then runs `dstacks evaluate` of that checkpoint at each --seeds count
(episodes run as one batch) for --max_steps env steps, each in its own process, and records the
process's peak RSS (getrusage of the child) and wall time:

    python -m benchmarks.eval_memory --workdir=/tmp/eval_memory --seeds=1,1024,4096 \\
        --out=results/reliability_memory.json
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from importlib import metadata

from absl import app, flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
QUICKSTART = os.path.join(ROOT, "experiments", "quickstart.py")
TINY = [
    "--config.train.steps=20", "--config.train.batch_size=8", "--config.train.log_every=10",
    "--config.train.checkpoint_every=20", "--config.train.steps_per_call=1",
    "--config.stack.obs_horizon=16", "--config.stack.context_history=2",
    "--config.stack.context_future=2", "--config.stack.observation.unet.dim=8",
    "--config.stack.observation.unet.dim_mults=(1,2)",
    "--config.stack.observation.diffusion.num_steps=3",
    "--config.stack.observation.diffusion.warm_start_steps=2",
    "--config.stack.reward.transformer.hidden=16", "--config.stack.action.kind=mlp",
    "--config.stack.action.mlp.hidden_sizes=(16,16)", "--noprogress",
]

flags.DEFINE_string("workdir", None, "work directory (trained into if it has no checkpoint)")
flags.DEFINE_list("seeds", ["1", "1024", "4096"], "evaluation seed counts")
flags.DEFINE_integer("max_steps", 10, "env steps per episode")
flags.DEFINE_string("out", "", "JSON record")
FLAGS = flags.FLAGS


def _dstacks(args: list[str]) -> dict:
    """Runs `dstacks ARGS` in a child process; its exit code, peak RSS (MiB) and wall time."""
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "dstacks_jax.cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    out, err = proc.stdout.read(), proc.stderr.read()
    proc.returncode = os.waitstatus_to_exitcode(status)
    # ru_maxrss: KiB on Linux.
    return {"exit_code": proc.returncode, "peak_rss_mib": usage.ru_maxrss / 1024,
            "wall_s": wall, "stdout_tail": out[-400:], "stderr_tail": err[-400:]}


def _versions() -> dict:
    names = ("jax", "jaxlib", "flax", "mujoco", "mujoco-mjx", "orbax-checkpoint", "numpy")
    out = {"python": platform.python_version()}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _machine() -> dict:
    pages = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    return {"platform": platform.platform(), "processor": platform.machine(),
            "cpu_count": os.cpu_count(), "memory_gib": round(pages / 2**30, 1),
            "load_average_at_start": os.getloadavg()}


def main(argv) -> None:
    del argv
    from dstacks_jax.data.hdf5 import write_d4rl_hdf5
    from dstacks_jax.testing import synthetic_episodes

    workdir = FLAGS.workdir
    os.makedirs(workdir, exist_ok=True)
    dataset = os.path.join(workdir, "maze_shaped.hdf5")
    if not os.path.exists(dataset):
        write_d4rl_hdf5(dataset, synthetic_episodes(num_episodes=8, length=40, obs_dim=4,
                                                    act_dim=2))
    base = [f"--config={QUICKSTART}", f"--workdir={workdir}", f"--config.data.path={dataset}",
            *TINY]
    record = {"command": " ".join(sys.argv), "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "versions": _versions(), "machine": _machine(),
              "what": "peak RSS of one `dstacks evaluate` process (getrusage of the child): "
                      "import, checkpoint load, compilation and the batched rollout",
              "max_steps": FLAGS.max_steps, "runs": []}
    if not os.path.isdir(os.path.join(workdir, "checkpoints")):
        train = _dstacks(["train", *base])
        assert train["exit_code"] == 0, train["stderr_tail"]
        record["train"] = {k: train[k] for k in ("peak_rss_mib", "wall_s")}
    for seeds in (int(s) for s in FLAGS.seeds):
        args = ["evaluate", *base, f"--config.eval.num_episodes={seeds}",
                f"--config.eval.max_steps={FLAGS.max_steps}"]
        run = _dstacks(args)
        run = {"seeds": seeds, "args": args[1:], **run}
        if run["exit_code"] == 0:
            run.pop("stderr_tail")
        record["runs"].append(run)
        print(f"{seeds:6d} seeds: peak RSS {run['peak_rss_mib']:.0f} MiB, {run['wall_s']:.0f} s, "
              f"exit {run['exit_code']}", flush=True)
        if FLAGS.out:
            with open(FLAGS.out, "w") as f:
                json.dump(record, f, indent=1)


if __name__ == "__main__":
    flags.mark_flag_as_required("workdir")
    app.run(main)
