"""Plant small bugs one at a time in a copy of the checkout and run the unit tier of the tests that should catch each.

    python benchmarks/planted_bugs.py [--only NAME ...] [--out results/planted_bugs.json]

Each bug of ``BUGS`` is a one-place change of the source (an exact text, found once, replaced): a least-violation
weight, a tolerance, a double count, an ignored deputy, a shared optimizer counter, a shared coefficient, a write in
place, an ignored light, an alpha off by 10x, an uncertified least-violation piece, a short reduction that skips
its last slice. For each, the working tree's tracked files are copied into a temporary
folder, the change is made there (the checkout is never touched) and ``pytest -m unit`` runs the named test files
in that copy. A bug is caught when pytest reports a failed test (exit status 1); any other status (the change no
longer applies, an error collecting the tests) is reported as such and fails the script. The results file lists, per
bug, whether it was caught and the failing tests.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from inspection.results import write_results

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Bug:
    name: str
    path: str  # relative to the checkout
    old: str  # found exactly once in ``path``
    new: str
    tests: tuple[str, ...]  # the test files whose unit tier should catch it


BUGS = (
    Bug("a pair row's least-violation weight 100 -> 1", "inspection/rta/team.py",
        "PAIR_WEIGHT = 100.0", "PAIR_WEIGHT = 1.0", ("tests/test_team_filter.py",)),
    Bug("the QP's feasibility tolerance 1e-9 -> 1e-7", "inspection/rta/qp.py",
        "FEASIBILITY_TOL = 1e-9", "FEASIBILITY_TOL = 1e-7", ("tests/test_rta.py",)),
    Bug("a point new to two deputies in one step counted twice", "inspection/env.py",
        "        num_inspected = inspected.sum(-1, keepdim=True)\n",
        "        num_inspected = inspected.sum(-1, keepdim=True)\n        if M:\n            num_inspected = num_inspected"
        " + ((seen & ~before.unsqueeze(1)).sum(1) > 1).sum(-1, keepdim=True)\n", ("tests/test_team_env.py",)),
    Bug("the points deputy 1 sees after the reset ignored", "inspection/env.py",
        "        inspected = before | (seen.any(1) if M else seen)",
        "        inspected = before | (seen[:, [i for i in range(M) if i != 1]].any(1) if M else seen)",
        ("tests/test_team_env.py",)),
    Bug("one Adam step count for every population member", "inspection/stacked.py",
        "        self.steps += alive.to(self.steps.dtype)", "        self.steps += alive.any().to(self.steps.dtype)",
        ("tests/test_population.py",)),
    Bug("member 0's KL coefficient used for every member", "inspection/population.py",
        "    kl_coeff = population.kl_coeff.to(flat.device, torch.float32)",
        "    kl_coeff = population.kl_coeff[:1].expand_as(population.kl_coeff).to(flat.device, torch.float32)",
        ("tests/test_population.py",)),
    Bug("save_checkpoint writing in place", "inspection/checkpoint.py",
        "    return atomic_write(path, lambda file: torch.save(dict(checkpoint), file))",
        "    torch.save(dict(checkpoint), path)\n    return Path(path)", ("tests/test_checkpoint.py",)),
    Bug("illumination ignored at a single deputy's step", "inspection/env.py",
        "        lit = chief.lit(sun_angle, self.points) if self.illumination else None\n",
        "        lit = chief.lit(sun_angle, self.points) if self.illumination and M else None\n",
        ("tests/test_env.py",)),
    Bug("h3's linear alpha off by 10x", "inspection/rta/cbf.py",
        "    alpha_linear: tuple[float, ...] = (0.01, 0.01, 0.05, 0.1, 0.1, 0.1)",
        "    alpha_linear: tuple[float, ...] = (0.01, 0.01, 0.5, 0.1, 0.1, 0.1)", ("tests/test_rta.py",)),
    Bug("the pieces between the Newton iteration's last two taken uncertified", "inspection/rta/least_violation.py",
        "    ok = ok.reshape(m, C)\n", "    ok = torch.ones_like(ok).reshape(m, C)\n", ("tests/test_team_filter_paths.py",)),
    Bug("all_last ignoring the last slice past two", "inspection/rta/qp.py",
        "    for part in parts[2:]:", "    for part in parts[2:-1]:", ("tests/test_rta_adversarial.py",)),
)


def applies(bug: Bug, root: Path = ROOT) -> bool:
    """Whether ``bug.old`` is found exactly once in ``bug.path`` under ``root``."""
    return (root / bug.path).read_text().count(bug.old) == 1


def copy_checkout(to: Path) -> None:
    """The working tree's tracked files (as they are now) into ``to``; links (``conf``) are kept as links."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    for name in filter(None, (f.decode() for f in files)):
        source, target = ROOT / name, to / name
        if not source.exists() and not source.is_symlink():
            continue  # deleted in the working tree
        target.parent.mkdir(parents=True, exist_ok=True)
        if source.is_symlink():
            os.symlink(os.readlink(source), target)
        else:
            shutil.copy2(source, target)


def plant(bug: Bug) -> dict:
    """Run ``bug.tests``' unit tier in a copy with ``bug`` planted: {caught, status, failed}."""
    with tempfile.TemporaryDirectory(prefix="planted-") as folder:
        copy = Path(folder)
        copy_checkout(copy)
        if not applies(bug, copy):
            return {"caught": False, "status": "the change no longer applies", "failed": []}
        target = copy / bug.path
        target.write_text(target.read_text().replace(bug.old, bug.new))
        env = {**os.environ, "PYTHONPATH": str(copy), "OMP_NUM_THREADS": "1"}
        result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-m", "unit", "-p", "no:cacheprovider",
                                 "-n", "2", "-rf", *bug.tests], cwd=copy, env=env, capture_output=True, text=True)
    failed = [line.split()[1] for line in result.stdout.splitlines() if line.startswith("FAILED ")]
    return {"caught": result.returncode == 1 and bool(failed), "status": result.returncode, "failed": failed}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="*", default=None, help="bugs whose name holds one of these words")
    parser.add_argument("--out", default=None, help="a results file to write (JSON; default: none)")
    args = parser.parse_args(argv)
    bugs = [b for b in BUGS if not args.only or any(word in b.name for word in args.only)]
    rows = []
    for bug in bugs:
        row = {"bug": bug.name, "file": bug.path, "tests": list(bug.tests), **plant(bug)}
        rows.append(row)
        print(f"{'caught' if row['caught'] else 'MISSED':6}  {bug.name}: {', '.join(row['failed']) or row['status']}",
              flush=True)
    caught = sum(r["caught"] for r in rows)
    print(f"{caught} of {len(rows)} planted bugs caught by the unit tier")
    if args.out:
        path = write_results(args.out, {"what": __doc__.split("\n")[0], "caught": caught, "planted": len(rows),
                                        "rows": rows})
        print(f"wrote {path}")
    return 0 if caught == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
