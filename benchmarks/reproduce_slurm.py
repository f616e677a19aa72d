"""The reproduction through Slurm against the same reproduction run locally: wall times and the report's tables.

    bash scripts/slurm_local.sh start          # a one-node Slurm (docs/cluster.md), as root on Debian
    python benchmarks/reproduce_slurm.py [--scale smoke] [--root <folder>] [--out results/reproduce_smoke_slurm.json]

Runs ``python -m inspection.reproduce scale=<scale> root=<root>/local`` (the scale's own launcher) and then
``... root=<root>/slurm launcher=slurm`` (every training and lab sweep as Slurm jobs), one after the other, each
from scratch. Compares the two ``report.md`` files line by line over their tables (every line that starts with
``|``: Table 3, the IQMs across seeds, the lab's runs) and prints the wall time of each, their ratio and whether
the tables are equal; ``--out`` writes the same (stamped), with every differing line.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def reproduce(scale: str, root: Path, *overrides: str) -> float:
    """Wall seconds of one reproduction into ``root``; raises when it fails (its last lines in the message)."""
    started = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "inspection.reproduce", f"scale={scale}", f"root={root}",
                          "progress=false", *overrides], capture_output=True, text=True, cwd=root.parent)
    if out.returncode != 0:
        raise RuntimeError(f"reproduce into {root} failed (exit {out.returncode}): {out.stderr[-3000:]}")
    return time.monotonic() - started


def tables(report: Path) -> list[str]:
    return [line for line in report.read_text().splitlines() if line.startswith("|")]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scale", default="smoke")
    parser.add_argument("--root", type=Path, default=None, help="where both reproductions go (default: a new temporary folder)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    root = (args.root or Path(tempfile.mkdtemp(prefix="reproduce-slurm-"))).resolve()
    if (root / "local").exists() or (root / "slurm").exists():
        parser.error(f"{root} already holds a comparison: give a new --root")
    root.mkdir(parents=True, exist_ok=True)
    local_s = reproduce(args.scale, root / "local")
    slurm_s = reproduce(args.scale, root / "slurm", "launcher=slurm")
    ours, theirs = tables(root / "local" / "report.md"), tables(root / "slurm" / "report.md")
    differing = [{"local": a, "slurm": b} for a, b in zip(ours, theirs) if a != b]
    equal = not differing and len(ours) == len(theirs)
    print(f"scale={args.scale}: local {local_s:.1f} s, through Slurm {slurm_s:.1f} s ({slurm_s / local_s:.2f}x); "
          f"report tables {'equal' if equal else 'DIFFER'} ({len(ours)} table lines)")
    for d in differing:
        print(f"  local: {d['local']}\n  slurm: {d['slurm']}")
    if args.out is not None:
        from inspection.results import write_results

        data = {"what": f"inspection.reproduce scale={args.scale} through Slurm beside the same run locally",
                "scale": args.scale, "local_wall_s": round(local_s, 1), "slurm_wall_s": round(slurm_s, 1),
                "ratio": round(slurm_s / local_s, 3), "table_lines": len(ours), "tables_equal": equal,
                "differing": differing, "root": str(root)}
        print(f"wrote {write_results(args.out, data)}")
    return 0 if equal else 1


if __name__ == "__main__":
    sys.exit(main())
