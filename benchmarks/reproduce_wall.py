"""The wall time of ``python -m inspection.reproduce scale=<scale>`` on this machine, in seconds and in calibrations.

    python benchmarks/reproduce_wall.py [--scale fast] [--root outputs/reproduce/<scale>] [--calibration-steps 65536]
        [--out results/reproduce_<scale>_wall.json] [override ...]

Runs the README's reproduction (with the overrides, e.g. ``seeds=3``) and, before and after it, a **calibration**
(benchmarks/train_throughput.py's ``calibration_s``: two one-thread 65,536-step fast-preset trainings at once),
since this machine's speed drifts by up to 2× from day to day. The reproduction at the fast scale takes longer
than a working session, so the measurement spans launches: a relaunch with the same arguments goes on where the
reproduction stopped (docs/reproduce.md, "Going on after a stop"), and each launch's calibrations are kept in
``<root>/wall_launches.json``. The reproduction's own stage clocks sum its stages over every launch, killed ones
included (``<root>/stages/<stage>.json``, ``total_wall_s``). When the reproduction has finished, ``--out`` holds
those stage times, their total, every launch's calibrations, and the total in units of their mean.

A killed launch's time counts up to its kill, so the iterations since each job's last checkpoint are counted twice.
Across sessions, checkpoint more often than the preset's 50 iterations (half an hour for a population of 10 here):
``'train_overrides=["train.checkpoint_every=10"]'`` (a budget key, outside the runs' identity), and stop a launch
just after the slower job has written one.
"""

from __future__ import annotations

import argparse
import json
import time
from datetime import datetime, timezone
from pathlib import Path

from inspection import CONFIG_DIR
from inspection.reproduce import launch, python_module
from inspection.results import write_results
from inspection.runs import atomic_text
from inspection.schema import STAGES
from train_throughput import calibration_s


def now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def stage_times(root: Path) -> dict:
    """Each finished stage's wall time over its launches (``stages/<stage>.json``)."""
    times = {}
    for stage in STAGES:
        path = root / "stages" / f"{stage}.json"
        if path.is_file():
            record = json.loads(path.read_text())
            times[stage] = round(float(record.get("total_wall_s", record["wall_s"])), 1)
    return times


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scale", default="fast")
    parser.add_argument("--root", default=None, help="the reproduction's root (default outputs/reproduce/<scale>)")
    parser.add_argument("--calibration-steps", type=int, default=65_536)
    parser.add_argument("--out", default=None, help="default results/reproduce_<scale>_wall.json")
    parser.add_argument("overrides", nargs="*", help="more inspection.reproduce overrides, e.g. seeds=3")
    args = parser.parse_args(argv)
    scales = sorted(path.stem for path in (CONFIG_DIR / "scale").glob("*.yaml"))
    if args.scale not in scales:
        parser.error(f"--scale must be one of {scales}, got {args.scale!r}")
    if args.calibration_steps < 1:
        parser.error(f"--calibration-steps must be >= 1, got {args.calibration_steps}")
    if any(o.split("=", 1)[0].lstrip("+~") in ("scale", "root") for o in args.overrides):
        parser.error(f"give the scale and the root as --scale and --root, not as overrides: {args.overrides}")
    root = Path(args.root or f"outputs/reproduce/{args.scale}").resolve()
    out = Path(args.out or f"results/reproduce_{args.scale}_wall.json")
    settings = {"scale": args.scale, "overrides": args.overrides, "calibration_steps": args.calibration_steps}
    record_path = root / "wall_launches.json"
    record = json.loads(record_path.read_text()) if record_path.is_file() else {**settings, "launches": []}
    if {key: record.get(key) for key in settings} != settings:
        parser.error(f"{str(record_path)!r} measures {({key: record.get(key) for key in settings})}, not {settings}: "
                     "give its settings or another --root")

    command = python_module("inspection.reproduce", f"scale={args.scale}", f"root={root}", *args.overrides)
    this = {"started": now(), "calibration_before_s": calibration_s(args.calibration_steps)}
    record["launches"].append(this)
    root.mkdir(parents=True, exist_ok=True)
    atomic_text(record_path, json.dumps(record, indent=2) + "\n")  # kept if this launch is killed
    print(f"calibration: {this['calibration_before_s']} s; running: {' '.join(command)}", flush=True)
    tick = time.perf_counter()
    try:
        launch(command)
    finally:
        this.update(ended=now(), launch_s=round(time.perf_counter() - tick, 1))
        atomic_text(record_path, json.dumps(record, indent=2) + "\n")
    this["calibration_after_s"] = calibration_s(args.calibration_steps)
    atomic_text(record_path, json.dumps(record, indent=2) + "\n")

    times = stage_times(root)
    calibrations = [entry[key] for entry in record["launches"]
                    for key in ("calibration_before_s", "calibration_after_s") if key in entry]
    total = sum(times.values())
    unit = sum(calibrations) / len(calibrations)
    data = {"what": __doc__.split("\n")[0], **settings, "root": str(root), "stage_wall_s": times,
            "total_wall_s": round(total, 1), "launches": record["launches"], "calibration_mean_s": round(unit, 1),
            "total_in_calibrations": round(total / unit, 1)}
    print(f"the reproduction took {total:.0f} s ({total / 3600:.2f} h) over {len(record['launches'])} launch(es): "
          f"{total / unit:.1f} calibrations of {unit:.0f} s; stages {times}")
    print(f"wrote {write_results(out, data)}")
    return data


if __name__ == "__main__":
    main()
