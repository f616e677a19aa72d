"""The reproduction's training layouts on this machine's 2 cores: which ``scale.train.population_size`` is fastest.

    python benchmarks/reproduce_layout.py [--steps 65536] [--seeds 10] [--sizes 10 5] [--out results/reproduce_layout.json]

The fast scale trains ``--seeds`` seeds of each observation variant (none, all). In populations of S members
(inspection.reproduce.population_layout), its train stage is 2·N/S population jobs in the sweep's order (none's
first), run by the local2 launcher's two workers, one thread each: a worker takes the next job when its own
ends. This runs those jobs the same way, two at a time, through the real entry point (``python -m inspection.train
+obs=<variant> ppo=fast seed=<first> train.population=S``, ``--steps`` steps per member, no final evaluation), for
each size. Rate = member steps per second of wall time (every process's start included); ratio = against the first
size (the reproduction's layout before this benchmark: one population per variant).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from inspection.results import write_results
from train_throughput import train_process, training_seconds


def two_workers(jobs: list[list[str]], folder: Path) -> float:
    """Run the jobs (override lists) in order, two at a time, each starting when a worker is free; the wall time."""
    tick, waiting, running = time.perf_counter(), list(enumerate(jobs)), []
    while waiting or running:
        while waiting and len(running) < 2:
            i, job = waiting.pop(0)
            running.append((train_process(job, folder / str(i)), folder / str(i)))
        time.sleep(0.05)
        for process, where in [r for r in running if r[0].poll() is not None]:
            training_seconds(process, where)  # raises with the job's output if it failed
            running.remove((process, where))
    return time.perf_counter() - tick


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=65_536, help="steps per member")
    parser.add_argument("--seeds", type=int, default=10, help="seeds per observation variant")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 5], help="population sizes, each dividing --seeds")
    parser.add_argument("--out", default="results/reproduce_layout.json")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.seeds < 1 or any(size < 1 or args.seeds % size for size in args.sizes):
        parser.error(f"need --steps >= 1, --seeds >= 1 and --sizes dividing --seeds, got {args.steps}, {args.seeds}, "
                     f"{args.sizes}")
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            jobs = [[f"+obs={obs}", f"seed={first}", f"train.population={size}", f"train.total_steps={args.steps}"]
                    for obs in ("none", "all") for first in range(0, args.seeds, size)]
            wall = two_workers(jobs, Path(tmp) / f"size-{size}")
            rows[f"populations_of_{size}"] = {"jobs": len(jobs), "wall_s": round(wall, 1),
                                              "member_steps_per_s": round(2 * args.seeds * args.steps / wall)}
            print(f"populations of {size}: {len(jobs)} jobs two at a time, {wall:.0f} s, "
                  f"{rows[f'populations_of_{size}']['member_steps_per_s']} member steps/s", flush=True)
    first = rows[f"populations_of_{args.sizes[0]}"]["wall_s"]
    for row in rows.values():
        row["speedup"] = round(first / row["wall_s"], 3)
    data = {"what": __doc__.split("\n")[0], "steps_per_member": args.steps, "seeds": args.seeds, "rows": rows}
    print(f"wrote {write_results(args.out, data)}")
    return rows


if __name__ == "__main__":
    main()
