"""Kernel time by model scope: a trace summary's kernels matched to the optimised HLO's fusions.

A jax.profiler trace names each XLA kernel after its fusion ("input_reduce_fusion_4" is the HLO's
%input_reduce_fusion.4). The fusion's body carries the op_name metadata of the JAX operations it
computes ("jit(fused)/transpose(jvp(EncoderDecoderTransformer))/TransformerBlock_5/LayerNorm_0/
mul"); the scope named most often in it is the kernel's scope. Library GEMMs (cuBLAS / CUTLASS)
are not fusions: they count as "library gemm". Only the kernels listed in the summary JSON are
attributed (trace_summary keeps the 200 largest), so the totals are lower bounds.

  XLA_FLAGS="--xla_dump_to=$OUT/hlo --xla_dump_hlo_as_text --xla_dump_hlo_module_re=jit_fused"
  python -m benchmarks.kernel_scopes $OUT/hlo/*jit_fused*after_optimizations.txt \\
      $OUT/trace_train_b32.json
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import sys

from benchmarks.trace_summary import LIBRARY_GEMM

# Scope keys, first match wins: model classes, then the parts of a transformer block.
SCOPES = (("TemporalUnet", "unet"), ("Transformer", "transformer"))
PARTS = ("LayerNorm", "Attention", "Dropout", "FeedForward", "Dense")


def fusion_bodies(hlo_text: str) -> dict[str, str]:
    """{fusion instruction name: text of the computation it calls}."""
    computations = {}
    for match in re.finditer(r"^(%[\w.-]+) [^\n]*\{\n(.*?)^\}", hlo_text, re.S | re.M):
        computations[match.group(1)] = match.group(2)
    calls = re.finditer(r"^\s*(?:ROOT )?%([\w.-]+) = [^\n]*?calls=(%[\w.-]+)", hlo_text, re.M)
    return {m.group(1): computations.get(m.group(2), "") for m in calls}


def scope_of(body: str) -> tuple[str, str]:
    """(scope, part) named most often by the op_name metadata in a fusion body."""
    names = re.findall(r'op_name="([^"]+)"', body)
    scopes = collections.Counter()
    parts = collections.Counter()
    for name in names:
        scope = next((label for key, label in SCOPES if key in name), "other")
        scopes[scope] += 1
        if scope == "transformer":
            parts[next((p for p in PARTS if p in name), "other")] += 1
    if not scopes:
        return "no metadata", ""
    scope = scopes.most_common(1)[0][0]
    return scope, (parts.most_common(1)[0][0] if scope == "transformer" and parts else "")


def attribute(hlo_text: str, summary: dict) -> dict:
    """{'scopes': {scope: {us_per_step, launches_per_step}}, 'transformer_parts': {...},
    'listed_us_per_step', 'total_us_per_step'} for the summary's listed kernels."""
    bodies = fusion_bodies(hlo_text)
    steps = summary.get("steps", 1)
    scopes = collections.defaultdict(lambda: {"us_per_step": 0.0, "launches_per_step": 0.0})
    parts = collections.defaultdict(lambda: {"us_per_step": 0.0, "launches_per_step": 0.0})
    for kernel in summary["kernels"]:
        fusion = re.sub(r"_(\d+)$", r".\1", kernel["kernel"])
        if fusion in bodies:
            scope, part = scope_of(bodies[fusion])
        elif kernel["kernel"] in bodies:
            scope, part = scope_of(bodies[kernel["kernel"]])
        else:
            scope, part = ("library gemm" if LIBRARY_GEMM.search(kernel["kernel"])
                           else "not in the HLO"), ""
        for table, key in ((scopes, scope), (parts, part)):
            if key:
                table[key]["us_per_step"] += kernel["total_us"] / steps
                table[key]["launches_per_step"] += kernel["launches"] / steps
    return {"scopes": dict(scopes), "transformer_parts": dict(parts),
            "listed_us_per_step": sum(k["total_us"] for k in summary["kernels"]) / steps,
            "total_us_per_step": summary["us_per_step"]}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("hlo", help="optimised HLO text of the traced program")
    p.add_argument("summary", help="trace_summary JSON (--out) of its trace")
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    with open(args.hlo) as f:
        hlo_text = f.read()
    with open(args.summary) as f:
        result = attribute(hlo_text, json.load(f))
    print(f"listed kernels: {result['listed_us_per_step']:.0f} of "
          f"{result['total_us_per_step']:.0f} us per step")
    for title, table in (("scope", result["scopes"]), ("transformer part",
                                                       result["transformer_parts"])):
        for name, row in sorted(table.items(), key=lambda kv: -kv[1]["us_per_step"]):
            print(f"  {title:16s} {name:16s} {row['us_per_step']:8.0f} us "
                  f"{row['launches_per_step']:7.1f} launches per step")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"hlo": args.hlo, "summary": args.summary, **result}, f, indent=2)
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
