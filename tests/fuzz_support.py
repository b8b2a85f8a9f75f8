"""Shared settings of the property-based fuzz tests (tests/test_fuzz_*.py).

CI runs a small, fixed set of cases (derandomized: the same cases every run). A longer run:

    DSTACKS_FUZZ_EXAMPLES=2000 DSTACKS_FUZZ_REPORT=/tmp/fuzz.json \\
        python -m pytest -q -p no:xdist tests/test_fuzz_readers.py

DSTACKS_FUZZ_EXAMPLES sets the cases per test; DSTACKS_FUZZ_REPORT names a JSON file that gets
the count of each (test, mutation, outcome).
"""

from __future__ import annotations

import collections
import contextlib
import datetime
import faulthandler
import json
import os

from hypothesis import HealthCheck, settings

EXAMPLES = int(os.environ.get("DSTACKS_FUZZ_EXAMPLES", "0") or 0)
REPORT = os.environ.get("DSTACKS_FUZZ_REPORT", "")
# A case that runs longer than this is a hang: the process dumps its stacks and exits.
HANG_S = 120

OUTCOMES: collections.Counter = collections.Counter()


def fuzz_settings(ci_examples: int, deadline_s: float = 10.0) -> settings:
    """`ci_examples` cases in CI, DSTACKS_FUZZ_EXAMPLES when set; deterministic either way."""
    return settings(max_examples=EXAMPLES or ci_examples, derandomize=True, database=None,
                    deadline=datetime.timedelta(seconds=deadline_s), print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])


@contextlib.contextmanager
def watchdog():
    """Exits the process (with every thread's stack on stderr) if the body hangs."""
    faulthandler.dump_traceback_later(HANG_S, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def record(test: str, mutation: str, outcome: str) -> None:
    OUTCOMES[(test, mutation, outcome)] += 1


def write_report() -> None:
    if not REPORT:
        return
    previous = {}
    if os.path.exists(REPORT):
        with open(REPORT) as f:
            previous = json.load(f)
    counts = previous.get("counts", {})
    for (test, mutation, outcome), n in OUTCOMES.items():
        key = f"{test} | {mutation} | {outcome}"
        counts[key] = counts.get(key, 0) + n
    with open(REPORT, "w") as f:
        json.dump({"examples_per_test": EXAMPLES, "counts": dict(sorted(counts.items()))}, f,
                  indent=1)
    OUTCOMES.clear()
