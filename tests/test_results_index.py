"""results/README.md is generated (benchmarks/results_index.py) from the results files and agrees with them."""

import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
LINK = re.compile(r"\]\(([^)\s]+)\)")


@pytest.fixture(scope="module")
def results_index():
    spec = importlib.util.spec_from_file_location("results_index_under_test", ROOT / "benchmarks" / "results_index.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def linked_files(index_text: str) -> set[str]:
    """The files the index links, relative to results/ (links outside it, like ../docs/, left out)."""
    return {target for target in LINK.findall(index_text) if "/" not in target and not target.startswith("#")}


def committed_results() -> set[str]:
    """Every committed results file, by the listing of the folder (PDFs are not committed: .gitignore)."""
    return {p.name for p in RESULTS.iterdir() if p.is_file() and p.name != "README.md" and p.suffix != ".pdf"}


def test_every_results_file_is_in_the_index_and_every_indexed_file_exists():
    text = (RESULTS / "README.md").read_text()
    listed = linked_files(text)
    assert committed_results() - listed == set(), "results files missing from results/README.md"
    assert listed - committed_results() == set(), "results/README.md lists files that are not in results/"


def test_the_committed_index_is_what_the_script_writes_now(results_index):
    assert (RESULTS / "README.md").read_text() == results_index.index(RESULTS), (
        "results/README.md is stale: run python benchmarks/results_index.py")


def test_each_row_carries_its_files_stamp_and_description(results_index, tmp_path):
    stamp = {"commit": "0123456789abcdef", "modified": ["README.md"], "date": "2030-01-02T03:04:05+00:00",
             "machine": {"node": "box", "cpu_count": 16, "torch_threads": 4, "torch": "9.9", "cuda": "H100"},
             "command": "python benchmarks/thing.py --n 3"}
    (tmp_path / "thing.json").write_text(json.dumps({"stamp": stamp, "what": "How fast\n the thing is."}))
    (tmp_path / "thing.png").write_bytes(b"\x89PNG")
    (tmp_path / "thing.pdf").write_bytes(b"%PDF")
    flat = {"what": "A flat one.", **{**stamp, "commit": "fedcba9876543210", "modified": []}}
    (tmp_path / "flat.json").write_text(json.dumps(flat))
    (tmp_path / "study.md").write_text("# The study\n\ntext\n\n```json\n" + json.dumps({**stamp, "commit": "aaaaaaa1"})
                                       + "\n```\n")
    (tmp_path / "notes.md").write_text("# Notes by hand\n\ncommit 1234567, some day\n")
    rows = {row.split("]")[0].lstrip("| ["): row for row in results_index.index(tmp_path).splitlines()
            if row.startswith("| [")}
    assert set(rows) == {"thing.json", "flat.json", "study.md", "notes.md"}  # the PNG in its JSON's row, no PDF
    thing = rows["thing.json"]
    assert "([figure](thing.png))" in thing and "How fast the thing is." in thing
    assert "`python benchmarks/thing.py --n 3`" in thing and "0123456 (+1 modified)" in thing
    assert "2030-01-02T03:04:05+00:00" in thing and "box: 16 cores" in thing and "H100" in thing
    assert "fedcba9 |" in rows["flat.json"] and "A flat one." in rows["flat.json"]
    assert "aaaaaaa (+1 modified) |" in rows["study.md"] and "The study" in rows["study.md"]
    assert "Notes by hand" in rows["notes.md"] and "not stamped" in rows["notes.md"]


def test_check_fails_on_a_stale_index_and_passes_on_a_fresh_one(results_index, tmp_path):
    stamp = {"commit": "0123456789abcdef", "date": "2030-01-02", "machine": {}, "command": "python x.py"}
    (tmp_path / "a.json").write_text(json.dumps({"stamp": stamp, "what": "A."}))
    assert results_index.main(["--results", str(tmp_path)]) == 0
    assert results_index.main(["--results", str(tmp_path), "--check"]) == 0
    (tmp_path / "b.json").write_text(json.dumps({"stamp": stamp, "what": "B."}))
    assert results_index.main(["--results", str(tmp_path), "--check"]) == 1
    with pytest.raises(SystemExit) as exit_:
        results_index.main(["--results", str(tmp_path / "none")])
    assert exit_.value.code == 2
