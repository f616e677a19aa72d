"""The lab's closed-loop robustness study: experiments 1-3 over noise draws, per loop, estimator and filter setting.

    python -m inspection.lab.robustness                      # 100 noise draws per setting, 3000 space s
    python -m inspection.lab.robustness --vehicles 10 --duration 600 --out outputs/robustness-short
    python -m inspection.lab.robustness --nnc shipped=shipped --nnc robust=outputs/train/<date>/<run>   # NNCs

Experiment 2 in every :data:`SETTINGS`, 1 and 3 in :data:`NNC_SETTINGS` (per ``--nnc``, on the same draws), into
``<out>/robustness.md``, ``robustness.json`` and figures. Why: docs/lab.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

from inspection import POLICIES_DIR, plots
from inspection.runs import atomic_text
from inspection.lab import emulator
from inspection.lab.estimator import EstimatorParams

# setting: (loop, estimator, filter options)
SETTINGS = {
    "open": ("open", False, {}),
    "open, discrete rows": ("open", False, {"discrete_dt": 0.2}),
    "closed (the paper's)": ("closed", False, {}),
    "closed + estimator": ("closed", True, {}),
    "closed + estimator + robust": ("closed", True, {"robust_std_key": "estimate_std"}),
    "closed + estimator + robust + discrete": ("closed", True, {"robust_std_key": "estimate_std", "discrete_dt": 0.2}),
    "closed + estimator, filter on smoothed + discrete": ("closed", {"filter_reads": "smoothed"}, {"discrete_dt": 0.2}),
}
NNC_SETTINGS = ("open", "closed (the paper's)", "closed + estimator", "closed + estimator, filter on smoothed + discrete")


def controller_of(config: dict, policy_path: str | Path | None = None):
    """(controller, sun_angle_obs): the LQR or the NNC from ``policies/`` or ``policy_path``."""
    if config["controller"] == "lqr":
        return emulator.lqr_controller(), "wrapped"
    from inspection.checkpoint import load_policy

    policy = load_policy(policy_path or POLICIES_DIR / f"{config['policy']}.pt", obs=config["obs"])
    return emulator.nnc_controller(policy), policy.sun_angle_obs


def options(setting: str, robust_margin: float) -> dict:
    loop, estimator, rta = SETTINGS[setting]
    rta = dict(rta)
    if "robust_std_key" in rta and robust_margin > 0:
        rta["robust_position_margin"] = robust_margin
    params = EstimatorParams(**estimator) if isinstance(estimator, dict) else EstimatorParams() if estimator else None
    return {"loop": loop, "estimator": params, "rta_options": rta}


def changes_only_the_filter(setting: str) -> bool:
    """Whether ``setting`` changes only the filter (rows, margin, state read) over its loop and
    estimator."""
    _, estimator, rta = SETTINGS[setting]
    return bool(rta) or (isinstance(estimator, dict) and "filter_reads" in estimator)


def study(vehicles: int, duration: float, robust_margin: float, seed: int, log=print,
          nncs: dict[str, str | Path | None] | None = None, settings: list[str] | None = None) -> dict:
    """Every setting; ``nncs`` (name -> checkpoint, None: ``policies/``'s): experiments 1 and 3 per NNC, same
    draws."""
    rows = []
    if nncs is None:
        plan = [(2, s, None, None) for s in SETTINGS if s not in NNC_SETTINGS[3:]] + [(n, s, None, None) for n in (1, 3)
                                                                                 for s in NNC_SETTINGS]
    else:
        plan = [(n, s, name, path) for n in (1, 3) for name, path in nncs.items() for s in settings or NNC_SETTINGS]
    # experiment 1 runs without a filter: a filter-only setting would fly "closed + estimator" again
    plan = [p for p in plan if emulator.filtered(emulator.experiment_config(p[0])) or not changes_only_the_filter(p[1])]
    for number, setting, name, path in plan:
        config = emulator.experiment_config(number)
        controller, sun_angle_obs = controller_of(config, path)
        started = time.perf_counter()
        out = emulator.run_vehicles(config, controller, vehicles=vehicles, duration=duration, seed=seed,
                                    sun_angle_obs=sun_angle_obs, **options(setting, robust_margin))
        row = {"experiment": number, "setting": setting, "vehicles": vehicles, **({"nnc": name} if name else {}),
               "min_quadrotor_distance_m": float(out["min_quadrotor_distance_m"].min()),
               "min_distance_m": float(out["min_distance_m"].min()),
               "delta_v": float(out["delta_v"].mean()), "delta_v_max": float(out["delta_v"].max()),
               "thrust_total_variation": float(out["thrust_total_variation"].mean()),
               "points_inspected": float(out["points_inspected"].mean()),
               "wall_s": time.perf_counter() - started}
        rows.append(row)
        log(f"experiment {number}, {setting}: " + json.dumps({k: round(v, 4) if isinstance(v, float) else v
                                                             for k, v in row.items()}))
    return {"vehicles": vehicles, "duration": duration, "robust_margin": robust_margin, "seed": seed, "rows": rows}


def distance_figure(duration: float, robust_margin: float, seed: int) -> Figure:
    """Experiment 2: the vehicle's distance to the chief over time per closed-loop setting."""
    config = emulator.experiment_config(2)
    controller, _ = controller_of(config)
    figure = Figure(figsize=(9, 4.5))
    ax = figure.add_subplot(1, 1, 1)
    top, lowest = 0.0, 0.0
    for setting in ("open", "closed (the paper's)", "closed + estimator", "closed + estimator + robust"):
        rec = emulator.run(config, controller, duration=duration, seed=seed, **options(setting, robust_margin))
        quad = (rec["quadrotor_lab"][:, :3] - np.asarray(rec["meta_origin"])) * float(rec["meta_position_scale"])
        distance = np.linalg.norm(quad, axis=-1)
        ax.plot(rec["time_space"], distance, lw=1, label=f"{setting} (min {distance.min():.3f} m)")
        top, lowest = max(top, float(distance.max())), max(lowest, float(distance.min()))
    plots.safety_bands(ax, top * 1.05)
    ax.set_ylim(8.0, min(top * 1.05, lowest + 4.0))  # the approach's tail cut: the settled distances matter
    ax.set_yscale("linear")
    ax.set_xlabel("space time (s)")
    ax.set_ylabel("true vehicle's distance to the chief (m)")
    ax.set_title("experiment 2 (LQR into the chief, RTA on): the quadrotor, in space units")
    ax.legend(fontsize=7, loc="center right", framealpha=0.9)  # the band between the settled curves is free
    figure.tight_layout()
    return figure


def _thrust_panels(number: int, panels: list[tuple[str, str, str | Path | None]], duration: float,
                   seed: int) -> Figure:
    """Experiment ``number``'s closed-loop thrust, a panel per (label, setting, NNC checkpoint or None)."""
    config = emulator.experiment_config(number)
    figure = Figure(figsize=(10, 2.5 * len(panels) + 0.5))
    axes = figure.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (label, setting, path) in zip(axes, panels):
        controller, sun_angle_obs = controller_of(config, path)
        rec = emulator.run(config, controller, duration=duration, seed=seed, sun_angle_obs=sun_angle_obs,
                           **options(setting, 0.0))
        for i, axis in enumerate("xyz"):
            ax.plot(rec["time_space"], rec["thrust"][:, i], lw=0.6, label=f"F{axis}")
        ax.set_ylabel("thrust (N)")
        ax.set_title(f"experiment {number}, {label}: total variation {emulator.total_variation(rec['thrust']):.1f} N, "
                     f"{int(rec['num_inspected'][-1])} points", fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("space time (s)")
    figure.tight_layout()
    return figure


def markdown(result: dict) -> str:
    nnc = "nncs" in result
    lines = [f"# Closed loop under noise: {result['vehicles']} noise draws per setting, {result['duration']:g} space s",
             "", f"| exp | {'NNC | ' if nnc else ''}setting | true vehicle's min ‖p‖ (m) | simulated min ‖p‖ (m) | "
                 "ΔV mean (max) (m/s) | thrust total variation | points |", "|---|---|---|---|---|---|---|" + ("---|" if nnc else "")]
    for r in result["rows"]:
        lines.append(f"| {r['experiment']} | {r['nnc'] + ' | ' if nnc else ''}{r['setting']} | {r['min_quadrotor_distance_m']:.4f} "
                     f"| {r['min_distance_m']:.4f} | {r['delta_v']:.1f} ({r['delta_v_max']:.1f}) | "
                     f"{r['thrust_total_variation']:.1f} | {r['points_inspected']:.1f} |")
    if nnc:
        lines += ["", "NNCs: " + ", ".join(f"{k} = {v or 'the experiment own (policies/)'}" for k, v in result["nncs"].items()),
                  "", "![thrust](thrust_experiment_3.png)", "", "![thrust](thrust_experiment_1.png)"]
    else:
        lines += ["", f"Robust: margin 3σ of the estimate plus {result['robust_margin']:g} m.", "",
                  "![distance](distance_experiment_2.png)", "", "![thrust](thrust_experiment_1.png)", "",
                  "![thrust](thrust_experiment_3.png)"]
    return "\n".join(lines) + "\n"


def parse_nnc(text: str) -> tuple[str, Path | None]:
    """``NAME=PATH`` (checkpoint or run folder; ``NAME=shipped``: ``policies/``'s) -> (name, path)."""
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"--nnc takes NAME=PATH (or NAME=shipped), got {text!r}")
    if path == "shipped":
        return name, None
    from inspection.checkpoint import load_checkpoint

    try:
        load_checkpoint(path)
    except (FileNotFoundError, ValueError, OSError) as error:
        raise argparse.ArgumentTypeError(f"--nnc {name}={path}: no checkpoint there ({error})") from error
    return name, Path(path)


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(prog="python -m inspection.lab.robustness", description=__doc__.split("\n\n")[0])
    parser.add_argument("--vehicles", type=int, default=100, help="noise draws per setting (default 100)")
    parser.add_argument("--duration", type=float, default=3000.0, help="space seconds per run (default 3000)")
    parser.add_argument("--robust-margin", type=float, default=0.0,
                        help="fixed position bound added to the robust settings' 3σ margin, m (default 0)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="outputs/robustness")
    parser.add_argument("--nnc", action="append", type=parse_nnc, metavar="NAME=PATH",
                        help="compare NNCs (obs none: experiments 1 and 3) on the same noise draws instead of the "
                             "study: a checkpoint or run folder, or NAME=shipped (policies/); repeatable")
    parser.add_argument("--settings", nargs="+", choices=NNC_SETTINGS, metavar="SETTING",
                        help=f"with --nnc: the settings to fly, of {list(NNC_SETTINGS)} (default all)")
    args = parser.parse_args(argv)
    if args.settings and not args.nnc:
        parser.error("--settings selects the settings of an --nnc comparison; give --nnc too")
    if args.vehicles < 1:
        parser.error(f"--vehicles must be >= 1, got {args.vehicles}")
    if not (0 < args.duration < float("inf")):
        parser.error(f"--duration must be a positive number of space seconds, got {args.duration}")
    if not (0 <= args.robust_margin < float("inf")):
        parser.error(f"--robust-margin must be >= 0 m, got {args.robust_margin}")
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    nncs = dict(args.nnc) if args.nnc else None
    if nncs is not None and len(nncs) != len(args.nnc):
        parser.error(f"--nnc names must differ, got {[name for name, _ in args.nnc]}")
    result = study(args.vehicles, args.duration, args.robust_margin, args.seed, nncs=nncs, settings=args.settings)
    if nncs is not None:
        result["nncs"] = {name: str(path) if path else None for name, path in nncs.items()}
    atomic_text(out / "robustness.json", json.dumps(result, indent=2) + "\n")
    if nncs is None:
        plots.save(distance_figure(args.duration, args.robust_margin, args.seed), out / "distance_experiment_2")
        closed = ("closed (the paper's)", "closed + estimator")  # a panel per setting, the NNC of policies/
        for number, settings in ((1, closed), (3, (*closed, "closed + estimator, filter on smoothed + discrete"))):
            plots.save(_thrust_panels(number, [(s, s, None) for s in settings], args.duration, args.seed),
                       out / f"thrust_experiment_{number}")
    else:
        setting = "closed + estimator"  # a panel per NNC
        panels = [(f"{setting}, NNC {name}", setting, path) for name, path in nncs.items()]
        for number in (3, 1):
            plots.save(_thrust_panels(number, panels, args.duration, args.seed), out / f"thrust_experiment_{number}")
    atomic_text(out / "robustness.md", markdown(result))
    print(f"wrote {out / 'robustness.md'}")
    return out / "robustness.md"


if __name__ == "__main__":
    main(sys.argv[1:])
