"""The tasks side by side at one small budget (issue 34, "Trained"): ``inspection.reproduce`` of the translational
(paper), weighted and sixdof tasks, obs all, the same seeds and steps, each evaluated over 100 episodes of 1223
steps RTA off and (where the task has a filter) on, the filter inside the hold (``scale.filter_dt``, docs/filter.md);
the across-seed IQMs of each report in one table.

    python benchmarks/task_comparison.py [--steps 100000] [--seeds 3] [--filter-dt 0.5] [--root outputs/task_comparison]
        [--out results/task_comparison.json]

Writes the JSON (each task's ``across_seeds`` from its ``report.json``, stamped) and beside it a ``.md`` table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from inspection.results import REPO, write_results
from inspection.runs import atomic_text

TASKS = {"paper": "translational (paper)", "weighted": "weighted", "sixdof": "six degrees of freedom"}
COLUMNS = (("return", "return"), ("reward", "paper reward"), ("num_inspected", "n_p"), ("inspected_weight", "W"),
           ("delta_v", "ΔV (m/s)"), ("success", "success"), ("length", "steps"),
           ("rta_intervention_rate", "interventions"), ("violations", "violations"))


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=100000)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--filter-dt", type=float, default=0.5, help="s: the test filter's period inside the hold")
    parser.add_argument("--root", default=str(REPO / "outputs" / "task_comparison"))
    parser.add_argument("--out", default=str(REPO / "results" / "task_comparison.json"))
    args = parser.parse_args(argv)
    tasks = {}
    for env in TASKS:
        root = Path(args.root) / env
        subprocess.run([sys.executable, "-m", "inspection.reproduce", "scale=fast", f"scale.train.env={env}",
                        "observations=[all]", f"seeds={args.seeds}", f"scale.train.total_steps={args.steps}", f"scale.filter_dt={args.filter_dt}",
                        "launcher=basic", "stages=[train,evaluate,report]", f"root={root}", "progress=false"],
                       check=True)
        report = json.loads((root / "report.json").read_text())
        tasks[env] = {"across_seeds": report["across_seeds"], "stage_wall_s": report["stage_wall_s"],
                      "scale": report["scale"]}
    out = write_results(args.out, {"what": "the translational, weighted and sixdof tasks at one budget through "
                                           "inspection.reproduce: across-seed IQMs, RTA off and on", "steps": args.steps, "seeds": args.seeds, "episodes": 100, "obs": "all", "filter_dt": args.filter_dt,
                                   "preset": "fast", "tasks": tasks})
    lines = [f"# The tasks at {args.steps} steps, {args.seeds} seeds (fast preset, obs all; RTA on: the filter every "
             f"{args.filter_dt} s inside the hold)", "",
             "IQM over seeds of each run's mean over 100 episodes, [95 % stratified-bootstrap interval]; a dash: "
             "the task has no such number (the paper task's files keep the paper's columns).", "",
             "| task | RTA | " + " | ".join(label for _, label in COLUMNS) + " |", "|---|---|" + "---|" * len(COLUMNS)]
    for env, data in tasks.items():
        for s in data["across_seeds"].values():
            cells = [("–" if key not in s else f"{100 * s[key]['iqm']:.0f} % [{100 * s[key]['low']:.0f}, "
                      f"{100 * s[key]['high']:.0f}]" if key == "success" else
                      f"{s[key]['iqm']:.3g} [{s[key]['low']:.3g}, {s[key]['high']:.3g}]") for key, _ in COLUMNS]
            lines.append(f"| {TASKS[env]} | {s['rta']} | " + " | ".join(cells) + " |")
    atomic_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    print(f"wrote {out} and {out.with_suffix('.md')}")
    return out


if __name__ == "__main__":
    main()
