"""Ten seeds as populations against ten separate runs: wall time and the across-seed IQM of the trained NNCs.

    python benchmarks/population_study.py [--steps 500000] [--seeds 10] [--episodes 100] [--out results/population_vs_separate.json]

Both arms run the README's commands on this machine's 2 cores, fast preset, obs all, ``--steps`` steps per run:
- separate: ``python -m inspection.train -m +obs=all ppo=fast seed=range(0,N) hydra/launcher=local2`` (two one-thread
  jobs at a time);
- populations: ``python -m inspection.train -m +obs=all ppo=fast seed=0,N/2 train.population=N/2 hydra/launcher=local2``
  (two one-thread populations at a time, the faster of the two population layouts in results/train_throughput.json).
Each run is then evaluated by ``python -m inspection.evaluate`` (``--episodes`` deterministic episodes in the
paper's env, RTA off, the same evaluation seed for all). Per metric (reward, n_p, ΔV, success) the file holds the
IQM over the runs' means with its 95 % stratified-bootstrap interval (inspection.report.iqm_with_interval), for
both arms, and whether the two intervals overlap. Statistical equivalence is the claim, not bitwise equality:
docs/training.md ("Populations") says what differs.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from inspection.report import iqm_with_interval, read_episodes, run_means
from inspection.checkpoint import find_runs
from inspection.results import write_results

METRICS = (("reward", "reward"), ("num_inspected", "n_p"), ("delta_v", "ΔV (m/s)"), ("success", "success"))


def command(*args: str) -> float:
    """Run ``python -m <args>`` with its output shown; returns its wall time."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    print("running: python -m " + " ".join(args), flush=True)
    tick = time.perf_counter()
    subprocess.run([sys.executable, "-m", *args], env=env, check=True)
    return time.perf_counter() - tick


def arm_scores(root: Path) -> tuple[list[str], np.ndarray]:
    runs = find_runs(root)
    means = run_means({str(run): read_episodes(run) for run in runs}, "off")
    return [Path(r).name for r in means], np.array([[m[key] for key, _ in METRICS] for m in means.values()])


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=500_000)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--root", default="outputs/population_study")
    parser.add_argument("--out", default="results/population_vs_separate.json")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.episodes < 1 or args.seeds < 2 or args.seeds % 2:
        parser.error(f"need --steps, --episodes >= 1 and an even --seeds >= 2, got {args.steps}, {args.episodes}, {args.seeds}")
    root = Path(args.root).resolve()
    if root.exists():
        parser.error(f"--root {str(root)!r} exists: give a new folder (the study trains from scratch)")
    common = ["+obs=all", "ppo=fast", f"train.total_steps={args.steps}", "train.eval_episodes=0", "num_threads=1",
              "progress=false", "hydra/launcher=local2"]
    half = args.seeds // 2
    walls = {
        "separate": command("inspection.train", "-m", f"seed=range(0,{args.seeds})", *common,
                            f"hydra.sweep.dir={root / 'separate'}", "hydra.sweep.subdir=seed-${seed}"),
        "populations": command("inspection.train", "-m", f"seed=0,{half}", f"train.population={half}", *common,
                               f"hydra.sweep.dir={root / 'populations'}", "hydra.sweep.subdir=from-seed-${seed}"),
    }
    arms = {}
    for arm in walls:
        command("inspection.evaluate", f"run={root / arm}", f"episodes={args.episodes}", "rta_modes=[off]", "record=0",
                "figures=false", "export=false", "progress=false", f"hydra.run.dir={root / arm / 'evaluation-job'}")
        names, scores = arm_scores(root / arm)
        stats = iqm_with_interval(scores)
        arms[arm] = {"wall_s": round(walls[arm], 1), "runs": names,
                     "iqm": {label: {"iqm": float(stats[0, j]), "low": float(stats[1, j]), "high": float(stats[2, j])}
                             for j, (_, label) in enumerate(METRICS)}}
    overlap = {label: bool(arms["separate"]["iqm"][label]["low"] <= arms["populations"]["iqm"][label]["high"]
                           and arms["populations"]["iqm"][label]["low"] <= arms["separate"]["iqm"][label]["high"])
               for _, label in METRICS}
    data = {"what": __doc__.split("\n")[0], "steps_per_run": args.steps, "seeds": args.seeds, "episodes": args.episodes,
            "arms": arms, "intervals_overlap": overlap,
            "speedup_wall": round(walls["separate"] / walls["populations"], 3)}
    for arm, row in arms.items():
        print(f"{arm}: {row['wall_s']:.0f} s; " + "; ".join(
            f"{label} {v['iqm']:.3g} [{v['low']:.3g}, {v['high']:.3g}]" for label, v in row["iqm"].items()))
    print(f"populations {data['speedup_wall']:.2f}x faster in wall time; intervals overlap: {overlap}")
    print(f"wrote {write_results(args.out, data)}")
    return data


if __name__ == "__main__":
    main()
