"""Ten seeds as populations against ten separate runs: wall time and the across-seed IQM of the trained NNCs.

    python benchmarks/population_study.py [--steps 500000] [--seeds 10] [--episodes 100]
        [--arms separate populations one_population]
        [--calibration-steps 65536] [--root outputs/population_study] [--out results/population_vs_separate.json]

The arms run the README's commands on this machine's 2 cores, fast preset, obs all, ``--steps`` steps per run:
- separate: ``python -m inspection.train -m +obs=all ppo=fast seed=range(0,N) hydra/launcher=local2`` (two one-thread
  jobs at a time);
- populations: ``python -m inspection.train -m +obs=all ppo=fast seed=0,N/2 train.population=N/2 hydra/launcher=local2``
  (two one-thread populations at a time, the faster of the two population layouts in results/train_throughput.json);
- one_population: ``python -m inspection.train -m +obs=all ppo=fast seed=0 train.population=N num_threads=2`` (one
  population of all N seeds on both cores).
Each run is then evaluated by ``python -m inspection.evaluate`` (``--episodes`` deterministic episodes in the
paper's env, RTA off, the same evaluation seed for all). Per metric (reward, n_p, ΔV, success) the file holds the
IQM over the runs' means with its 95 % stratified-bootstrap interval (inspection.report.iqm_with_interval), for
each arm, and for each population arm (``comparisons``) whether its intervals overlap the separate arm's.
Statistical equivalence is the claim, not bitwise equality: docs/training.md ("Populations") says what differs.

At 2×10⁶ steps an arm takes hours on 2 cores, so the arms can run apart (``--arms separate``, then ``--arms
populations`` with the same ``--root`` and ``--out``). An arm is done once ``<root>/<arm>/arm.json`` is written;
``--out`` holds the arms done so far, and each population arm's comparison once the separate arm is done too, so
a study whose root is gone is finished from the committed file (``--arms`` with no arm only writes it). Since the
machine's speed drifts from day to day, each arm is bracketed by a **calibration**: the same pair of one-thread
``python -m inspection.train +obs=all ppo=fast`` jobs of ``--calibration-steps`` each (benchmarks/train_throughput.py's
``calibration_s``), timed before and after it. Per population arm the file gives the wall-time ratio to the
separate arm, raw and in units of each arm's own calibration (``speedup_wall_calibrated``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from inspection.report import iqm_with_interval, read_episodes, run_means
from inspection.checkpoint import find_runs
from inspection.results import stamp, write_results
from inspection.runs import atomic_text
from train_throughput import calibration_s

ARMS = ("separate", "populations", "one_population")
METRICS = (("reward", "reward"), ("num_inspected", "n_p"), ("delta_v", "ΔV (m/s)"), ("success", "success"))


def command(*args: str, threads: int = 1) -> float:
    """Run ``python -m <args>`` with its output shown, each job on ``threads`` threads; returns its wall time."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "HYDRA_FULL_ERROR": "1"}
    print("running: python -m " + " ".join(args), flush=True)
    tick = time.perf_counter()
    subprocess.run([sys.executable, "-m", *args], env=env, check=True)
    return time.perf_counter() - tick


def arm_scores(root: Path) -> tuple[list[str], np.ndarray]:
    runs = find_runs(root)
    means = run_means({str(run): read_episodes(run) for run in runs}, "off")
    return [Path(r).name for r in means], np.array([[m[key] for key, _ in METRICS] for m in means.values()])


def run_arm(arm: str, root: Path, args) -> dict:
    """Train and evaluate one arm between two calibrations; its record is ``<root>/<arm>/arm.json``."""
    common = ["+obs=all", "ppo=fast", f"train.total_steps={args.steps}", "train.eval_episodes=0", "progress=false",
              "hydra/launcher=local2", f"hydra.sweep.dir={root / arm}"]
    half = args.seeds // 2
    jobs = {"separate": [f"seed=range(0,{args.seeds})", "hydra.sweep.subdir=seed-${seed}"],
            "populations": [f"seed=0,{half}", f"train.population={half}", "hydra.sweep.subdir=from-seed-${seed}"],
            "one_population": ["seed=0", f"train.population={args.seeds}", "hydra.sweep.subdir=from-seed-${seed}"]}
    threads = 2 if arm == "one_population" else 1
    before = calibration_s(args.calibration_steps)
    wall = command("inspection.train", "-m", *jobs[arm], *common, f"num_threads={threads}", threads=threads)
    after = calibration_s(args.calibration_steps)
    command("inspection.evaluate", f"run={root / arm}", f"episodes={args.episodes}", "rta_settings=[off]", "record=0",
            "figures=false", "export=false", "progress=false", f"hydra.run.dir={root / arm / 'evaluation-job'}")
    names, scores = arm_scores(root / arm)
    stats = iqm_with_interval(scores)
    record = {"trained_at": stamp(), "wall_s": round(wall, 1), "calibration_s": {"before": before, "after": after},
              "date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "runs": names,
              "iqm": {label: {"iqm": float(stats[0, j]), "low": float(stats[1, j]), "high": float(stats[2, j])}
                      for j, (_, label) in enumerate(METRICS)}}
    atomic_text(root / arm / "arm.json", json.dumps(record, indent=2) + "\n")
    print(f"{arm}: {record['wall_s']:.0f} s between calibrations of {before:.0f} and {after:.0f} s; " + "; ".join(
        f"{label} {v['iqm']:.3g} [{v['low']:.3g}, {v['high']:.3g}]" for label, v in record["iqm"].items()), flush=True)
    return record


def arms_done(root: Path, out: Path, settings: dict) -> dict:
    """The finished arms of the study with ``settings``: from ``out`` (a results file of these settings, which a
    commit keeps when the root is gone) and from the root's ``arm.json`` files."""
    done = {}
    try:
        stored = json.loads(out.read_text())
    except (OSError, ValueError):
        stored = {}
    if all(stored.get(key) == value for key, value in settings.items()):
        done.update({arm: {**row, "where": str(out)} for arm, row in stored.get("arms", {}).items() if arm in ARMS})
    for arm in ARMS:
        if (root / arm / "arm.json").exists():
            done[arm] = {**json.loads((root / arm / "arm.json").read_text()), "where": str(root / arm / "arm.json")}
    return done


def compare(separate: dict, population: dict) -> dict:
    """Whether a population arm's intervals overlap the separate arm's, per metric, and its wall-time speedup, raw and
    in units of each arm's own calibration (the mean of the two around it)."""
    def in_calibrations(row: dict) -> float:
        return row["wall_s"] / (0.5 * sum(row["calibration_s"].values()))

    overlap = {label: bool(separate["iqm"][label]["low"] <= population["iqm"][label]["high"]
                           and population["iqm"][label]["low"] <= separate["iqm"][label]["high"])
               for _, label in METRICS}
    return {"intervals_overlap": overlap, "speedup_wall": round(separate["wall_s"] / population["wall_s"], 3),
            "speedup_wall_calibrated": round(in_calibrations(separate) / in_calibrations(population), 3)}


def main(argv: list[str] | None = None) -> dict | None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=500_000)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--arms", nargs="*", default=list(ARMS),
                        help="the arms to run now (default all; none: only write --out from the arms done)")
    parser.add_argument("--calibration-steps", type=int, default=65_536)
    parser.add_argument("--root", default="outputs/population_study")
    parser.add_argument("--out", default="results/population_vs_separate.json")
    args = parser.parse_args(argv)
    if min(args.steps, args.episodes, args.calibration_steps) < 1 or args.seeds < 2 or args.seeds % 2:
        parser.error(f"need --steps, --episodes, --calibration-steps >= 1 and an even --seeds >= 2, got {args.steps}, "
                     f"{args.episodes}, {args.calibration_steps}, {args.seeds}")
    if set(args.arms) - set(ARMS) or len(set(args.arms)) < len(args.arms):
        parser.error(f"--arms takes each of {', '.join(ARMS)} at most once, got {args.arms}")
    root = Path(args.root).resolve()
    settings = {"steps": args.steps, "seeds": args.seeds, "episodes": args.episodes,
                "calibration_steps": args.calibration_steps}
    stored = root / "study.json"
    if stored.exists() and json.loads(stored.read_text()) != settings:
        parser.error(f"--root {str(root)!r} holds a study with {stored.read_text().strip()}, not {settings}: "
                     "give its settings or a new folder")
    done = arms_done(root, Path(args.out), settings)
    for arm in args.arms:
        if arm in done:
            parser.error(f"arm {arm!r} of this study is done ({done[arm]['where']}): give a new --root and --out to "
                         "run it again")
        if (root / arm).exists():
            parser.error(f"arm {arm!r} in {str(root)!r} was started and not finished: give a new --root, or remove "
                         f"{str(root / arm)!r} to run it again (the study trains from scratch)")
    root.mkdir(parents=True, exist_ok=True)
    atomic_text(stored, json.dumps(settings) + "\n")
    for arm in args.arms:
        done[arm] = {**run_arm(arm, root, args), "where": str(root / arm / "arm.json")}
    arms = {arm: done[arm] for arm in ARMS if arm in done}
    data = {"what": __doc__.split("\n")[0], **settings, "arms": arms}
    missing = [arm for arm in ARMS if arm not in done]
    if missing:
        data["missing_arms"] = missing
        print(f"arms not run yet: {', '.join(missing)}; to run them: python benchmarks/population_study.py "
              f"--steps {args.steps} --seeds {args.seeds} --episodes {args.episodes} "
              f"--calibration-steps {args.calibration_steps} --arms {' '.join(missing)} --root {root} --out {args.out}")
    if "separate" in arms and len(arms) > 1:
        data["comparisons"] = {arm: compare(arms["separate"], arms[arm]) for arm in arms if arm != "separate"}
        for arm, row in data["comparisons"].items():
            print(f"{arm} {row['speedup_wall']:.2f}x faster than separate runs in wall time "
                  f"({row['speedup_wall_calibrated']:.2f}x in units of each arm's calibration); intervals overlap: "
                  f"{row['intervals_overlap']}")
    if arms:
        print(f"wrote {write_results(args.out, data)}")
    return data


if __name__ == "__main__":
    main()
