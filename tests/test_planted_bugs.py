"""benchmarks/planted_bugs.py stays runnable: each planted bug's text is found exactly once in today's source, and
results/planted_bugs.json (its output) covers every bug and finds each caught."""

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("planted_bugs_under_test", ROOT / "benchmarks" / "planted_bugs.py")
planted = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = planted  # its dataclass looks its module up there
spec.loader.exec_module(planted)


def test_every_planted_bug_still_applies_to_the_source():
    stale = [bug.name for bug in planted.BUGS if not planted.applies(bug)]
    assert not stale, f"benchmarks/planted_bugs.py: these changes no longer apply, update them: {stale}"
    assert len({bug.name for bug in planted.BUGS}) == len(planted.BUGS)


def test_the_results_file_lists_every_bug_caught():
    results = json.loads((ROOT / "results" / "planted_bugs.json").read_text())
    assert [row["bug"] for row in results["rows"]] == [bug.name for bug in planted.BUGS]
    assert all(row["caught"] and row["failed"] for row in results["rows"]), results["rows"]
