"""Training throughput with the safety filter on against off, the fast preset, measured in one session.

    python benchmarks/train_rta_overhead.py [--steps 81920] [--repeats 2] [--obs all]

Runs ``python -m inspection.train +obs=<obs> ppo=fast rta=off|rta=on train.total_steps=<steps>`` alternately
(off, on, off, on, ...) into temporary folders, reads ``perf/env_steps_per_s`` (collection) and
``perf/steps_per_s`` (whole iterations) from each run's TensorBoard events, and prints the medians and the
ratio on/off. Target: rta=on at >= 80 % of rta=off env steps/s.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def rates(run_dir: Path) -> tuple[float, float]:
    """Median env steps/s and steps/s over a run's iterations (the first one, warm-up, dropped)."""
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    med = lambda tag: statistics.median(e.value for e in acc.Scalars(tag)[1:] or acc.Scalars(tag))  # noqa: E731
    return med("perf/env_steps_per_s"), med("perf/steps_per_s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=81920, help="env steps per run (10 iterations of the fast preset)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--obs", default="all", choices=["none", "all"])
    args = ap.parse_args()
    results: dict[str, list[tuple[float, float]]] = {"off": [], "on": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for rta in ("off", "on"):
                run_dir = Path(tmp) / f"{rta}-{i}"
                cmd = [sys.executable, "-m", "inspection.train", f"+obs={args.obs}", "ppo=fast", f"rta={rta}",
                       f"train.total_steps={args.steps}", f"hydra.run.dir={run_dir}"]
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                events = next(p.parent for p in run_dir.rglob("events.out.tfevents.*"))
                results[rta].append(rates(events))
                print(f"rta={rta:3s} run {i}: {results[rta][-1][0]:8.0f} env steps/s, {results[rta][-1][1]:8.0f} steps/s")
    off = [statistics.median(r[k] for r in results["off"]) for k in (0, 1)]
    on = [statistics.median(r[k] for r in results["on"]) for k in (0, 1)]
    print(f"\nmedian env steps/s: off {off[0]:.0f}, on {on[0]:.0f}: on/off = {on[0] / off[0]:.2f} (target >= 0.80)")
    print(f"median steps/s (collection + update): off {off[1]:.0f}, on {on[1]:.0f}: on/off = {on[1] / off[1]:.2f}")


if __name__ == "__main__":
    main()
