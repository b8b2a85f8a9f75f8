"""Env steps per second of batched evaluation vs number of seeds, per physics backend.

Runs `dstacks_jax.envs.make_evaluate` (one jitted loop over time, a random-action
policy vmapped over the batch) for each env x backend x batch size, after a warm-up
call that compiles; reports the median of repeats and writes JSON.

CPU, small:
  python benchmarks/bench_envs.py --num-envs 1,16,64 --steps 50 --out results/bench/bench_envs_cpu.json
GPU:
  python benchmarks/bench_envs.py --backends mjx --num-envs 1,16,256,1024,4096 --steps 100 \
      --out results/bench/bench_envs_gpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from importlib import metadata

import jax
import jax.numpy as jnp


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "gymnasium"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "absent"
    return out


def _random_policy(action_size: int):
    from dstacks_jax.envs import Policy

    def init(obs, goal, key):
        return jnp.zeros((), jnp.int32)

    def act(state, obs, goal, key, previous_reward):
        return jax.random.uniform(key, (action_size,), minval=-1.0, maxval=1.0), state + 1

    return Policy(init, act)


def bench_one(env_name: str, backend: str, num_envs: int, steps: int, repeats: int) -> dict:
    """Times one configuration; returns a JSON-ready record."""
    from dstacks_jax.envs import make, make_evaluate

    env = make(env_name, physics=backend)
    # stop_when_done off: a random hopper falls early, and the rate counts all `steps` steps.
    fn = make_evaluate(_random_policy(env.action_size), env, num_envs, max_steps=steps,
                       backend=backend, stop_when_done=False)
    t0 = time.perf_counter()
    fn(jax.random.PRNGKey(0))  # EvalResult holds host numpy: the call has finished
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        fn(jax.random.PRNGKey(r + 1))
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return {"env": env_name, "backend": backend, "num_envs": num_envs, "steps": steps,
            "first_call_s": round(compile_s, 3), "median_s": round(median, 4),
            "env_steps_per_s": round(num_envs * steps / median, 1),
            "times_s": [round(t, 4) for t in times]}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", default="hopper,maze2d-umaze")
    p.add_argument("--backends", default="mjx,cpu")
    p.add_argument("--num-envs", default="1,16,64")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--max-seconds", type=float, default=60.0,
                   help="skip larger batches of a backend once one run took longer")
    p.add_argument("--out", default="results/bench/bench_envs.json")
    args = p.parse_args(argv)

    records = []
    for env_name in args.envs.split(","):
        for backend in args.backends.split(","):
            for n in sorted(int(x) for x in args.num_envs.split(",")):
                rec = bench_one(env_name, backend, n, args.steps, args.repeats)
                records.append(rec)
                print(f"{env_name:14s} {backend:4s} N={n:5d}  {rec['env_steps_per_s']:>12,.0f} "
                      f"env steps/s  (first call {rec['first_call_s']:.1f} s)", flush=True)
                # Rewritten after every row: a run stopped by a time limit keeps what it measured.
                report = _write_report(args, records)
                if rec["median_s"] > args.max_seconds:
                    break
    print(f"wrote {args.out}")
    return report


def _write_report(args: argparse.Namespace, records: list[dict]) -> dict:
    dev = jax.devices()[0]
    report = {"device": {"platform": dev.platform, "kind": dev.device_kind,
                         "cpu_count": os.cpu_count(), "host": platform.node()},
              "versions": _versions(), "args": vars(args), "command": " ".join(sys.argv),
              "results": records}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=2)
    return report


if __name__ == "__main__":
    main()
