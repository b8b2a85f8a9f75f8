"""Kernel time by name from a jax.profiler Perfetto trace (benchmarks/profile_plan.py --trace_dir).

The GPU's kernels are the complete ("X") events on the stream threads ("Stream #...") of the
trace's device processes ("/device:GPU:0"); the derived lines beside them ("XLA Ops",
"XLA Modules", ...) repeat the same time and are left out. Prints the kernels by total time
and, with --steps, per denoising step, and the device's busy time against the span from the
first kernel's start to the last one's end: span - busy is time the GPU sat idle between
kernels (launch latency, host work, synchronisation), and the kernel time by class (GEMMs,
each XLA fusion kind). Writes JSON with --out.

  python -m benchmarks.trace_summary $OUT/trace --steps=5 --out=$OUT/trace_plan.json
CPU (a test): --process=/host:CPU --threads= (every thread of the host process).
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import os
import re
import sys

from benchmarks.ncu_summary import summarise


def find_trace(path: str) -> str:
    """`path` itself, or the newest perfetto_trace.json.gz under the directory `path`."""
    if os.path.isfile(path):
        return path
    found = glob.glob(os.path.join(path, "**", "perfetto_trace.json.gz"), recursive=True)
    if not found:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {path!r} (was the trace "
                                f"written with jax.profiler.trace(..., create_perfetto_trace=True)?)")
    return max(found, key=os.path.getmtime)


def load_trace(path: str) -> dict:
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        return json.load(f)


def _names(events: list[dict], kind: str) -> dict:
    key = (lambda e: e["pid"]) if kind == "process_name" else (lambda e: (e["pid"], e.get("tid")))
    return {key(e): e["args"]["name"] for e in events
            if e.get("ph") == "M" and e.get("name") == kind}


def kernel_events(trace: dict, process: str = "/device:",
                  threads: str | None = "Stream") -> tuple[list[tuple[str, float, float]], list[str]]:
    """([(name, start_us, duration_us)] in start order, ["process / thread" lines used]) of the
    complete events on threads whose name starts with `threads` (None or "": every thread) in
    processes whose name starts with `process`."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    processes, thread_names = _names(events, "process_name"), _names(events, "thread_name")
    used, out = set(), []
    for e in events:
        if e.get("ph") != "X" or not processes.get(e.get("pid"), "").startswith(process):
            continue
        thread = thread_names.get((e["pid"], e.get("tid")), "")
        if threads and not thread.startswith(threads):
            continue
        used.add(f"{processes[e['pid']]} / {thread}")
        out.append((e["name"], float(e["ts"]), float(e.get("dur", 0.0))))
    if not out:
        found = sorted(set(processes.values()))
        raise ValueError(f"no complete events on threads {threads!r} of processes {process!r}; "
                         f"the trace has processes {found}")
    return sorted(out, key=lambda k: k[1]), sorted(used)


def busy_us(events: list[tuple[str, float, float]]) -> float:
    """Length of the union of the events' [start, start + duration) intervals."""
    total, end = 0.0, float("-inf")
    for _, start, duration in sorted(events, key=lambda k: k[1]):
        stop = start + duration
        if stop > end:
            total += stop - max(start, end)
            end = stop
    return total


# Kernel names of cuBLAS / CUTLASS GEMMs and of XLA's Triton GEMM fusions (also kernel_scopes').
LIBRARY_GEMM = re.compile(r"gemm|xmma|cutlass|cublas", re.IGNORECASE)
_FUSION_KIND = re.compile(r"^(loop|input|wrapped)_([a-z_]+?)(?:_fusion)?(?:_\d+)?$")


def kernel_class(name: str) -> str:
    """"gemm" for cuBLAS / CUTLASS kernels and XLA's Triton GEMM fusions ("gemm_fusion_dot_4"),
    else the XLA fusion kind and root ("loop_concatenate", "input_reduce"); "other" if neither."""
    if LIBRARY_GEMM.search(name):
        return "gemm"
    match = _FUSION_KIND.match(name)
    return f"{match.group(1)}_{match.group(2)}" if match else "other"


def kernel_classes(kernels: list[dict], steps: int = 1) -> list[dict]:
    """Summary kernels ({'kernel', 'launches', 'total_us'}) grouped by kernel_class, largest
    first, with microseconds and launches per step."""
    groups: dict[str, list[float]] = {}
    for k in kernels:
        total = groups.setdefault(kernel_class(k["kernel"]), [0.0, 0.0])
        total[0] += k["total_us"]
        total[1] += k["launches"]
    return [dict(kind=kind, us_per_step=us / steps, launches_per_step=n / steps)
            for kind, (us, n) in sorted(groups.items(), key=lambda kv: -kv[1][0])]


def summarise_trace(events: list[tuple[str, float, float]], steps: int = 1) -> dict:
    """ncu_summary.summarise's totals plus the span, busy and idle time of the device."""
    summary = summarise([(name, duration) for name, _, duration in events], steps)
    span = max(s + d for _, s, d in events) - min(s for _, s, _ in events)
    busy = busy_us(events)
    summary.update(span_us=span, busy_us=busy, idle_us=span - busy,
                   busy_share=busy / span if span else 0.0, span_us_per_step=span / steps,
                   classes=kernel_classes(summary["kernels"], steps))
    return summary


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("trace", help="perfetto_trace.json.gz, or a directory holding one")
    p.add_argument("--steps", type=int, default=1, help="denoising steps the trace covers")
    p.add_argument("--process", default="/device:", help="process name prefix")
    p.add_argument("--threads", default="Stream", help="thread name prefix ('' = all)")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    path = find_trace(args.trace)
    events, lines = kernel_events(load_trace(path), args.process, args.threads or None)
    summary = summarise_trace(events, args.steps)
    print(f"{summary['launches']} kernels on {lines}: {summary['total_us'] / 1e3:.2f} ms of "
          f"kernel time in a span of {summary['span_us'] / 1e3:.2f} ms "
          f"({100 * summary['busy_share']:.0f}% busy); per step: "
          f"{summary['launches_per_step']:.0f} kernels, {summary['us_per_step']:.0f} us of "
          f"kernels, {summary['span_us_per_step']:.0f} us of span")
    for c in summary["classes"][:8]:
        print(f"  {c['kind']:<20} {c['us_per_step']:9.1f} us per step in "
              f"{c['launches_per_step']:6.1f} kernels")
    for k in summary["kernels"][:args.top]:
        print(f"{100 * k['share']:5.1f}%  {k['total_us']:9.1f} us  {k['launches']:5d} x "
              f"{k['mean_us']:7.2f} us  {k['kernel'][:90]}")
    if args.out:
        # The JSON keeps the 200 largest kernels (a train step has thousands of names).
        record = {**summary, "distinct_kernels": len(summary["kernels"]),
                  "kernels": summary["kernels"][:max(args.top, 200)]}
        with open(args.out, "w") as f:
            json.dump({"source": path, "lines": lines, **record}, f, indent=2)
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
