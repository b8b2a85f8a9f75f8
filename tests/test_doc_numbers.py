"""The docs quote only scores that the committed results hold (tools/check_doc_numbers.py)."""

import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tools"))

import check_doc_numbers as checker  # noqa: E402


def test_every_quoted_score_of_the_docs_is_a_committed_result():
    docs = checker.doc_files()
    assert os.path.join(ROOT, "docs", "reproduction.md") in docs
    assert os.path.join(ROOT, "README.md") in docs
    problems = checker.unsupported(docs, checker.known_pairs(os.path.join(ROOT, "results")))
    assert problems == [], "\n".join(problems)


def test_a_stale_quote_is_reported_with_its_line(tmp_path):
    results = tmp_path / "results"
    (results / "runs").mkdir(parents=True)
    (results / "runs" / "table.json").write_text(json.dumps({
        "cells": [{"mean": 23.84, "stderr": 5.61}, {"score_mean": -0.04, "score_stderr": 0.12}],
        "claims": [{"verdict": "held", "text": "7.7 vs 5.5; difference +2.1 +- 2.0"}]}))
    (results / "table.md").write_text("| hopper | 12.2 +- 4.1 |\n")
    doc = tmp_path / "doc.md"
    doc.write_text("DS 23.8 +- 5.6, BC 12.2 +- 4.1,\n"
                   "a difference +2.1 +- 2.0 and a flat -0.0 +- 0.1;\n"
                   "the old cell read 19.0 +- 3.3 before its rerun.\n")
    known = checker.known_pairs(str(results))
    assert checker.unsupported([str(doc)], known, root=str(tmp_path)) == [
        "doc.md:3: 19.0 +- 3.3"]


def test_the_pattern_takes_whole_numbers_only():
    found = [pair for pair, _ in checker.pairs_in_text(
        "v1.5 +- 0.25 is no pair; 3.25 +- 1.0 neither; 1.5 +- 0.2 is")]
    assert found == [("1.5", "0.2")]
