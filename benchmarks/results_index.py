"""Write ``results/README.md``, the index of the results files, from the files themselves (never typed).

    python benchmarks/results_index.py            # rewrite results/README.md
    python benchmarks/results_index.py --check    # exit 1 if the committed index is not what the files give now

One row per results file: its link, a one-line description and its stamp (commit, date, machine, command), all
read from the file:

- ``*.json``: the stamp is ``stamp`` (``inspection.results.write_results``) or the top-level ``commit``, ``date``,
  ``machine``, ``command`` of older writers; the description is ``what``, else the lab's own fields (course, loop,
  estimator, margin);
- ``*.md``: the stamp is the first fenced ``json`` block holding a ``commit`` (the team study's report), the
  description its first heading;
- a figure (``*.png``) goes in the row of the file with its name (its ``.json``), or in a row of its own; the
  PDF copies the figure writers leave beside it are not committed and not indexed.

A file without a stamp is listed as such. Files are data: they are parsed (JSON, text), nothing in them runs.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from inspection.runs import atomic_text

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
INDEX = "README.md"
FIGURES = (".png",)
NOT_INDEXED = (".pdf",)  # the figure writers' PDF copies of the PNGs: not committed (.gitignore)
COMMAND = "python benchmarks/results_index.py"
STAMP_KEYS = ("commit", "date", "machine", "command")


def json_stamp(data: dict) -> dict | None:
    """The stamp of a results JSON: ``stamp``, or the stamp keys at the top (sb3_recipe.json's layout)."""
    if isinstance(data.get("stamp"), dict):
        return data["stamp"]
    if all(key in data for key in STAMP_KEYS):
        return {key: data[key] for key in (*STAMP_KEYS, "modified") if key in data}
    return None


def lab_description(data: dict) -> str | None:
    """What a team's lab results file (``inspection.lab +experiment=<course>``) ran, from its own fields."""
    course = data.get("course")
    if not isinstance(course, dict) or "loop" not in data:
        return None
    deputies = len(course.get("initial_position", []))
    parts = [f"the team lab: {course.get('id', course.get('name'))}, {deputies} deputies, {data['loop']} loop"]
    if course.get("policy"):
        parts.append(f"policy {course['policy']}")
    if data.get("estimator"):
        parts.append("on the Kalman estimate")
    if data.get("robust"):
        parts.append(f"robust margin {data.get('robust_sigmas', 3):g}σ")
    runs = data.get("runs")
    if isinstance(runs, dict) and runs:
        parts.append("team filter " + " | ".join(map(str, runs)))
    return ", ".join(parts)


def read_json(path: Path) -> tuple[str, dict | None]:
    data = json.loads(path.read_text())
    what = data.get("what")
    description = what if isinstance(what, str) else lab_description(data)
    return description or "", json_stamp(data)


def read_markdown(path: Path) -> tuple[str, dict | None]:
    text = path.read_text()
    heading = re.search(r"^# (.+)$", text, re.M)
    stamp = None
    for block in re.findall(r"^```json\n(.*?)^```", text, re.S | re.M):
        try:
            data = json.loads(block)
        except ValueError:
            continue
        if isinstance(data, dict) and "commit" in data:
            stamp = data
            break
    return heading.group(1) if heading else "", stamp


READERS = {".json": read_json, ".md": read_markdown}


def one_line(text: str) -> str:
    return re.sub(r"\s+", " ", text).strip().replace("|", "\\|")


def machine_words(machine) -> str:
    if not isinstance(machine, dict):
        return one_line(str(machine))
    words = [f"{machine.get('node')}: {machine.get('cpu_count')} cores, torch threads {machine.get('torch_threads')}",
             f"torch {machine.get('torch')}", machine.get("cuda") or "no GPU"]
    return one_line(", ".join(words))


def stamp_cells(stamp: dict | None) -> list[str]:
    if stamp is None:
        return ["not stamped (see the file)", "", "", ""]
    commit = str(stamp.get("commit", ""))[:7]
    modified = stamp.get("modified") or []
    if modified:
        commit += f" (+{len(modified)} modified)"
    return [f"`{one_line(stamp.get('command', ''))}`", commit, one_line(str(stamp.get("date", ""))),
            machine_words(stamp.get("machine"))]


def rows(folder: Path) -> list[list[str]]:
    """The index's rows, one per results file of ``folder`` (figures beside the file of their name)."""
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.name != INDEX and not p.name.startswith(".")
                   and p.suffix not in NOT_INDEXED)
    stems = {p.stem for p in files if p.suffix in READERS}
    table = []
    for path in files:
        if path.suffix in FIGURES and path.stem in stems:
            continue
        figures = [f for f in files if f.suffix in FIGURES and f.stem == path.stem and f != path]
        link = f"[{path.name}]({path.name})" + "".join(f" ([figure]({f.name}))" for f in figures)
        if path.suffix in READERS:
            description, stamp = READERS[path.suffix](path)
        else:
            description, stamp = "", None
        table.append([link, one_line(description), *stamp_cells(stamp)])
    return table


def index(folder: Path = RESULTS) -> str:
    """The text of ``<folder>/README.md``."""
    lines = ["# Results", "",
             f"Generated by `{COMMAND}` from each file's own stamp and description; do not edit by hand "
             "(`tests/test_results_index.py` fails when this index and the files disagree). What the code computes "
             "is in [docs/](../docs/README.md); which command writes which file, in the README's Results section.", "",
             "| file | what | command | commit | date (UTC) | machine |", "|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows(folder)]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if results/README.md is not what the files give")
    parser.add_argument("--results", type=Path, default=RESULTS, help="the results folder (default: results/)")
    args = parser.parse_args(argv)
    if not args.results.is_dir():
        parser.error(f"--results must be a folder, got {str(args.results)!r}")
    text = index(args.results)
    target = args.results / INDEX
    if args.check:
        if not target.exists() or target.read_text() != text:
            print(f"{target} is stale: run {COMMAND}", file=sys.stderr)
            return 1
        print(f"{target} is up to date")
        return 0
    atomic_text(target, text)
    print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
