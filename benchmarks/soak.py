"""Kill a training again and again, relaunch it each time, and check that nothing was lost (docs/training.md,
"Stopping and going on").

    python benchmarks/soak.py --kills 20 --out results/soak.json          # a population of 2 and a team of 2
    python benchmarks/soak.py --kills 3 --jobs team --total-steps 16384 --max-delay 8   # quicker

Each job is launched as a user launches it (``python -m inspection.train ... train.resume=auto`` into one fixed
folder), sent a signal after a random delay (SIGKILL, SIGTERM or SIGUSR1 in turn, so every kind lands at random
moments: before the first checkpoint, mid-iteration, while a checkpoint is written), and launched again with the
same command, until ``--kills`` signals have landed; the last launch runs to the end. Then, for every run folder
the job writes (a population: one per member):

- the checkpoint is finished and holds the whole budget;
- every TensorBoard scalar of training (``train/kl``) has each step exactly once, from the first batch to the
  budget in whole batches (no step twice, none missing);
- no temporary file is left (``*.tmp*``) and no folder was lost.

Prints one line per launch and a summary; ``--out`` writes the summary (stamped).
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

SIGNALS = (signal.SIGKILL, signal.SIGTERM, signal.SIGUSR1)
BATCH = 1024  # ppo.batch_size of the soak's jobs: a small batch, so a kill lands in every phase of an iteration
TAG = "train/kl"  # one scalar every training iteration writes


def commands(job: str, folder: Path, total_steps: int) -> list[str]:
    common = ["ppo=fast", f"ppo.batch_size={BATCH}", "ppo.minibatch_size=512", "ppo.num_envs=8", "ppo.epochs=1",
              f"train.total_steps={total_steps}", "train.checkpoint_every=1", "train.eval_episodes=1",
              "train.resume=auto", f"hydra.run.dir={folder}", "progress=false", "num_threads=1"]
    if job == "population":
        return [sys.executable, "-m", "inspection.train", "+obs=none", "train.population=2", *common]
    if job == "team":
        return [sys.executable, "-m", "inspection.train", "+obs=none", "team=2", *common]
    raise ValueError(f"job must be one of ['population', 'team'], got {job!r}")


def run_folders(job: str, folder: Path) -> list[Path]:
    """The folders holding a run's checkpoint and events: the members of a population, the team run itself."""
    if job == "population":
        return sorted(p.parent.parent for p in folder.glob("*/checkpoints/last.pt"))
    return [folder]


def steps_of(run: Path) -> list[int]:
    """Every step at which the run's event files hold ``TAG`` (over all its event files, repeats kept)."""
    steps = []
    for events in sorted(run.glob("events.out.tfevents.*")):
        accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
        accumulator.Reload()
        if TAG in accumulator.Tags()["scalars"]:
            steps += [event.step for event in accumulator.Scalars(TAG)]
    return sorted(steps)


def soak(job: str, folder: Path, kills: int, total_steps: int, seed: int, max_delay: float = 20.0) -> dict:
    """Launch, kill after a random delay, relaunch, ``kills`` times; then one launch to the end; then check."""
    rng = random.Random(seed)
    command = commands(job, folder, total_steps)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    launches, landed = [], 0
    while True:
        started = time.monotonic()
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        sent = None
        if landed < kills:
            delay = rng.uniform(0.5, max_delay)  # from before the first checkpoint to mid-run
            try:
                process.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                sent = SIGNALS[landed % len(SIGNALS)]
                process.send_signal(sent)
        _, stderr = process.communicate(timeout=600)
        last = (stderr.strip().splitlines() or [""])[-1]
        launches.append({"signal": sent.name if sent else None, "seconds": round(time.monotonic() - started, 2),
                         "returncode": process.returncode, "last_line": last[:300]})
        print(f"{job} launch {len(launches)}: {launches[-1]['signal'] or 'no signal'} after "
              f"{launches[-1]['seconds']} s, exit {process.returncode}: {last[:160]}", flush=True)
        if sent is not None:
            landed += 1
        elif process.returncode == 0:
            break
        elif landed >= kills or len(launches) > 3 * kills + 5:
            raise RuntimeError(f"{job}: a launch without a signal failed (exit {process.returncode}): {last}")
    return {"job": job, "folder": str(folder), "kills": landed, "launches": launches,
            "problems": check(job, folder, total_steps)}


def check(job: str, folder: Path, total_steps: int) -> list[str]:
    """What the soak must not have lost (module doc), as lines; empty when all holds."""
    import torch

    problems = []
    members = run_folders(job, folder)
    if not members or (job == "population" and len(members) != 2):
        problems.append(f"{folder}: expected {2 if job == 'population' else 1} run folder(s), found {members}")
    batches = -(-total_steps // BATCH)
    expected = [BATCH * (i + 1) for i in range(batches)]
    for run in members:
        checkpoint = torch.load(run / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)
        if not checkpoint.get("finished") or checkpoint.get("collected_steps") != BATCH * batches:
            problems.append(f"{run}: checkpoint finished={checkpoint.get('finished')} at "
                            f"{checkpoint.get('collected_steps')} of {BATCH * batches} steps")
        steps = steps_of(run)
        twice = sorted({s for s in steps if steps.count(s) > 1})
        missing = sorted(set(expected) - set(steps))
        if twice or missing or steps != expected:
            problems.append(f"{run}: {TAG} steps twice {twice[:10]}, missing {missing[:10]}, "
                            f"{len(steps)} points for {len(expected)} batches")
    left = [str(p) for p in folder.rglob("*") if ".tmp" in p.name]
    if left:
        problems.append(f"temporary files left: {left[:10]}")
    return problems


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=20, help="signals that land per job (default 20)")
    parser.add_argument("--jobs", nargs="+", default=["population", "team"], choices=["population", "team"])
    parser.add_argument("--total-steps", type=int, default=700 * BATCH, help=f"each run's budget (default {700 * BATCH})")
    parser.add_argument("--root", type=Path, default=None, help="where the jobs' folders go (default: a temporary one)")
    parser.add_argument("--seed", type=int, default=0, help="the delays' random seed")
    parser.add_argument("--max-delay", type=float, default=20.0, help="the longest wait before a signal, s (default 20)")
    parser.add_argument("--out", type=Path, default=None, help="write the summary as stamped JSON here")
    args = parser.parse_args(argv)
    if args.kills < 0 or args.total_steps < BATCH:
        parser.error(f"--kills must be >= 0 and --total-steps >= {BATCH}, got {args.kills} and {args.total_steps}")
    import tempfile

    root = args.root or Path(tempfile.mkdtemp(prefix="soak-"))
    if any((root / job).exists() for job in args.jobs):
        parser.error(f"{root} already holds a soak's folders: give a new --root")
    results = [soak(job, root / job, args.kills, args.total_steps, args.seed, args.max_delay) for job in args.jobs]
    for r in results:  # a run that finished before its signals landed soaked less than asked: a bigger budget
        if r["kills"] < args.kills:
            r["problems"].append(f"{r['job']}: finished after {r['kills']} of {args.kills} signals: give a larger "
                                 "--total-steps")
    problems = [p for r in results for p in r["problems"]]
    for r in results:
        print(f"{r['job']}: {r['kills']} signals landed over {len(r['launches'])} launches; "
              + ("all held" if not r["problems"] else "; ".join(r["problems"])))
    if args.out is not None:
        from inspection.results import write_results

        print(f"wrote {write_results(args.out, {'what': 'trainings killed and relaunched', 'runs': results})}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
