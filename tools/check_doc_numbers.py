"""Checks that every score quoted in the docs as `mean +- stderr` comes from a committed result.

    python tools/check_doc_numbers.py          # exit 1 and list each quoted pair found nowhere

The prose of docs/ and README.md quotes cells of the tables by hand. When a cell is rerun its
table changes and the prose can silently keep the old number. This check collects every
`a +- b` pair (one decimal) that the committed results hold: the generated markdown under
results/ and, in the JSON under results/, every `mean`/`stderr` (or `score_mean`/`score_stderr`)
pair and every pair written inside a string (the claims' verdicts, differences included). A
quoted pair that is in none of them is reported with its file and line.

It shows that a quoted pair exists somewhere in the results, not that the sentence names the
cell it belongs to; numbers quoted without `+-` are not checked.
"""

from __future__ import annotations

import glob
import json
import os
import re
import sys
from typing import Iterable, Iterator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = ("README.md", "docs/*.md")
RESULTS = "results"

# "12.3 +- 4.5", "-0.4 +- 0.1", "+2.1 +- 2.0" (a signed difference)
PAIR = re.compile(r"(?<![\d.])([-+]?\d+\.\d) \+- (\d+\.\d)(?![\d.])")
_MEAN_KEYS = (("mean", "stderr"), ("score_mean", "score_stderr"))


def _canonical(mean: str, stderr: str) -> tuple[str, str]:
    mean = mean.lstrip("+")
    if mean == "-0.0":
        mean = "0.0"
    return mean, stderr


def pairs_in_text(text: str) -> Iterator[tuple[tuple[str, str], int]]:
    """Each `a +- b` pair of `text` with its 1-based line number."""
    for match in PAIR.finditer(text):
        yield _canonical(*match.groups()), text.count("\n", 0, match.start()) + 1


def _pairs_in_json(node) -> Iterator[tuple[str, str]]:
    if isinstance(node, dict):
        for mean_key, stderr_key in _MEAN_KEYS:
            mean, stderr = node.get(mean_key), node.get(stderr_key)
            if isinstance(mean, (int, float)) and isinstance(stderr, (int, float)):
                yield _canonical(f"{mean:.1f}", f"{stderr:.1f}")
        for value in node.values():
            yield from _pairs_in_json(value)
    elif isinstance(node, list):
        for value in node:
            yield from _pairs_in_json(value)
    elif isinstance(node, str):
        yield from (pair for pair, _ in pairs_in_text(node))


def known_pairs(results_dir: str) -> set[tuple[str, str]]:
    """Every pair the committed results under `results_dir` hold."""
    known: set[tuple[str, str]] = set()
    for path in glob.glob(os.path.join(results_dir, "**", "*.md"), recursive=True):
        with open(path) as f:
            known.update(pair for pair, _ in pairs_in_text(f.read()))
    for path in glob.glob(os.path.join(results_dir, "**", "*.json"), recursive=True):
        with open(path) as f:
            try:
                record = json.load(f)
            except json.JSONDecodeError as error:
                raise SystemExit(f"{path}: not valid JSON ({error})") from error
        known.update(_pairs_in_json(record))
    return known


def unsupported(doc_paths: Iterable[str], known: set[tuple[str, str]],
                root: str = ROOT) -> list[str]:
    """`file:line: a +- b` for each quoted pair of the docs that no result holds."""
    problems = []
    for path in doc_paths:
        with open(path) as f:
            text = f.read()
        for (mean, stderr), line in pairs_in_text(text):
            if (mean, stderr) not in known:
                problems.append(f"{os.path.relpath(path, root)}:{line}: {mean} +- {stderr}")
    return problems


def doc_files(root: str = ROOT) -> list[str]:
    return sorted({path for pattern in DOCS for path in glob.glob(os.path.join(root, pattern))})


def main() -> int:
    problems = unsupported(doc_files(), known_pairs(os.path.join(ROOT, RESULTS)))
    for problem in problems:
        print(problem)
    if problems:
        print(f"{len(problems)} quoted score(s) match no committed result: update the prose "
              "from the tables (python tools/reproduction_tables.py writes them)")
        return 1
    print("every quoted mean +- stderr matches a committed result")
    return 0


if __name__ == "__main__":
    sys.exit(main())
