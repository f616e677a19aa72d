"""Hydra entry point of the lab emulation: ``python -m inspection.lab +experiment=<name> [loop=open|closed|paper]``.

The paper's nine runs: ``-m +experiment=1,2,3,4,5,6 loop=paper``. One deputy writes ``recording.npz`` (as it goes),
``summary.json`` and figures into its folder (a subfolder per loop with ``loop=paper``); a team, stamped JSON and a
figure at ``results``. Why: docs/lab.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import sys
from pathlib import Path

import hydra
import torch
import yaml
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from inspection import POLICIES_DIR, runs, schema
from inspection.factory import transform_enabled
from inspection.lab import emulator, figures
from inspection.lab.estimator import EstimatorParams
from inspection.lab import schema as lab_schema
from inspection.lab.schema import LabConfig
from inspection.progress import Progress
from inspection.results import write_results
from inspection.rta.cbf import COLLISION_RADIUS
from inspection.rta.transform import resolved_settings
from inspection.selection import SELECTED

log = logging.getLogger(__name__)


def _resolve(path: str | Path) -> Path:
    """``path`` from the working directory, else the package or its shipped policies."""
    path = Path(path).expanduser()
    if path.is_absolute() or path.exists():
        return path
    return next((shipped for shipped in (POLICIES_DIR.parent / path, POLICIES_DIR / path) if shipped.exists()), path)


def _selected_entry(selected: Path, name: str) -> str | None:
    if selected.is_dir():
        raise FileNotFoundError(f"selected={str(selected)!r} is a folder, not a selected.yaml: give the file "
                                "inspection.evaluate writes (<sweep>/evaluation/selected.yaml)")
    if not selected.is_file():
        raise FileNotFoundError(f"selected = {str(selected)!r} does not exist (inspection.evaluate writes it)")
    table = yaml.safe_load(selected.read_text()) or {}
    entry = table.get(name) if isinstance(table, dict) else None
    if not isinstance(entry, dict):
        return None
    location = entry.get("path", entry.get("run"))
    return None if location is None else str(location)


def policy_location(cfg: DictConfig) -> tuple[str, Path]:
    """(name, path) of the run's NNC: ``policy_path``, else the selected.yaml entry, else ``policies``."""
    name = cfg.experiment.policy
    if name not in SELECTED:
        raise ValueError(f"experiment.policy must be one of {list(SELECTED)} for an NNC, got {name!r}")
    if cfg.policy_path:
        return name, _resolve(cfg.policy_path)
    if cfg.selected:
        selected = _resolve(cfg.selected)
        entry = _selected_entry(selected, name)
        if entry is not None:
            # a relative entry is relative to the selected.yaml that names it (shipped: "best_all.pt" beside it)
            beside = selected.parent / entry
            return name, beside if not Path(entry).is_absolute() and beside.exists() else _resolve(entry)
    return name, _resolve(cfg.policies[name])


def make_controller(cfg: DictConfig):
    """(controller, sun_angle_obs); FileNotFoundError naming a missing NNC."""
    kind = cfg.experiment.controller
    if kind == "lqr":
        return emulator.lqr_controller(), "wrapped"
    if kind != "nnc":
        raise ValueError(f"experiment.controller must be one of {list(lab_schema.CONTROLLERS)}, got {kind!r}")
    from inspection.checkpoint import load_policy

    name, path = policy_location(cfg)
    try:
        policy = load_policy(path, obs=cfg.experiment.obs, trusted=bool(cfg.trust))
    except FileNotFoundError as error:
        if cfg.policy_path:  # the user's path, not the experiment's default name it replaces
            raise FileNotFoundError(
                f"experiment {cfg.experiment.id} needs an NNC with obs={cfg.experiment.obs!r}, and "
                f"policy_path={cfg.policy_path!r} gives none: {error}. Give policy_path a training run folder or a "
                f"checkpoint file (python -m inspection.train +obs={cfg.experiment.obs} makes one)."
            ) from None
        raise FileNotFoundError(
            f"experiment {cfg.experiment.id} needs the NNC {name!r} (obs={cfg.experiment.obs!r}) at "
            f"{str(path)!r}: {error}. Train one (python -m inspection.train "
            f"+obs={cfg.experiment.obs}), select it (python -m inspection.evaluate, then selected=<its "
            f"selected.yaml>), or pass policy_path=<run folder or checkpoint>."
        ) from None
    return emulator.nnc_controller(policy), policy.sun_angle_obs


def filter_options(cfg: DictConfig) -> dict | None:
    """The rta group's ``SafetyFilter`` options less its state keys; None when off."""
    spec = OmegaConf.to_container(cfg.rta, resolve=True)
    if not transform_enabled(spec):
        return None
    return {k: v for k, v in spec.items() if k not in emulator.STATE_KEYWORDS}


def validate(cfg: DictConfig) -> DictConfig:
    """The config checked against :class:`inspection.lab.schema.LabConfig`, an experiment required."""
    if cfg.get("experiment") is None:
        raise ValueError("choose an experiment: python -m inspection.lab +experiment=<name>, 1..6 (the paper's, one "
                         "deputy) or a team's: collision_course, trained_team (conf/experiment/<name>.yaml)")
    return schema.checked(cfg, LabConfig)


def estimator_params(cfg: DictConfig) -> EstimatorParams | None:
    """The closed loop's estimator (None: off)."""
    settings = OmegaConf.to_container(cfg.estimator, resolve=True)
    return EstimatorParams(**settings) if settings.pop("enabled") else None


@contextlib.contextmanager
def ticks_shown(cfg: DictConfig, title: str):
    """A ``progress(done, total)`` callback: a bar or log lines."""
    shown = Progress(1, title, unit="tick", setting=cfg.progress, every=cfg.progress_every, logger=log)

    def progress(done: int, total: int) -> None:
        shown.set_total(total)
        shown.update(done - shown.done)

    try:
        yield progress
    finally:
        shown.close()


def run_one(cfg: DictConfig, experiment: dict, controller, sun_angle_obs: str, loop: str, directory: Path,
            lab: emulator.LabSetup, policy_path: str | None = None) -> dict:
    directory.mkdir(parents=True, exist_ok=True)
    options = filter_options(cfg) or {}
    estimator = estimator_params(cfg)
    if cfg.robust and emulator.filtered(experiment):
        options["robust_std_key"] = "estimate_std"
    common = dict(lab=lab, duration=duration(cfg, experiment), seed=int(cfg.seed), save_every=int(cfg.save_every),
                  sun_angle_obs=sun_angle_obs, rta_options=options, estimator=estimator)
    with ticks_shown(cfg, f"experiment {experiment['id']} {loop} loop") as progress:
        rec = emulator.run(experiment, controller, loop, recording=directory / "recording.npz",
                           progress=progress, **common)
    summary = emulator.summarize(rec)
    summary["rta_options"] = options if emulator.filtered(experiment) else None  # the filter this run flew with
    summary["estimator"] = None if estimator is None else dataclasses.asdict(estimator)
    summary["controller"] = experiment["controller"]
    summary["policy"] = experiment.get("policy") if experiment["controller"] == "nnc" else None
    summary["policy_path"] = policy_path
    comparison = None
    if emulator.filtered(experiment) and "off" in experiment["rta_settings"]:  # [on, off]: also without the filter
        with ticks_shown(cfg, f"experiment {experiment['id']} {loop} loop without the filter") as progress:
            comparison = emulator.run({**experiment, "rta_settings": ["off"]}, controller, loop,
                                      recording=directory / "recording_without_rta.npz", progress=progress, **common)
        without = emulator.summarize(comparison)
        summary["without_rta"] = {k: without[k] for k in ("min_distance_m", "collided", "points_inspected", "delta_v")}
    if cfg.figures:
        paths = figures.all_figures(rec, directory, without_rta=comparison)
        summary["figures"] = [p.name for p in paths]
    runs.atomic_text(directory / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def duration(cfg: DictConfig, experiment: dict) -> float:
    """Space s of each run: ``duration``, else the experiment's."""
    return float(experiment["duration"] if cfg.duration is None else cfg.duration)


def run_team(cfg: DictConfig, experiment: dict, out: Path) -> dict:
    """Fly a team's experiment per ``rta_settings`` into stamped ``<results>.json`` and a figure; returns the
    summaries."""
    rta = OmegaConf.to_container(cfg.rta, resolve=True)
    settings = resolved_settings([s for s in experiment["rta_settings"] if rta["enabled"] or s == "off"], rta["mode"])
    lab = emulator.LabSetup.from_config(OmegaConf.to_container(cfg.lab, resolve=True))
    estimator = estimator_params(cfg)
    policy = None
    if experiment["controller"] == "nnc":
        if not (cfg.policy_path or experiment["policy"]):
            raise ValueError(f"experiment {experiment['id']} flies a trained team: give experiment.policy or "
                             "policy_path (a team run folder, python -m inspection.train team=M makes one)")
        policy = str(_resolve(cfg.policy_path or experiment["policy"]))
    log.info("experiment %s (%d deputies, %s loop, filter %s) into %s", experiment["id"],
             emulator.num_deputies(experiment), cfg.loop, " | ".join(settings), runs.shown(out))
    flown = {}
    for name in settings:
        with ticks_shown(cfg, f"{experiment['id']} {cfg.loop} loop, filter {name}") as progress:
            flown[name] = emulator.run_team(experiment, name, lab, duration(cfg, experiment), int(cfg.seed), cfg.loop,
                                            policy, progress, estimator, bool(cfg.robust), rta)
        log.info("filter %s: %s", name, emulator.summarize_team({name: flown[name]})[name])
    summary = emulator.summarize_team(flown)
    data = {"course": experiment, "collision_radius_m": COLLISION_RADIUS,
            "separation_lab_m": lab.lab_rta.separation.distance,
            "duration_space_s": float(flown[settings[0]]["time_space"][-1]), "seed": int(cfg.seed), "loop": cfg.loop,
            "estimator": None if estimator is None else dataclasses.asdict(estimator), "robust": bool(cfg.robust),
            "robust_sigmas": float(cfg.rta.robust_sigmas) if cfg.robust else None, "runs": summary}
    # a bare name into the run's folder, a path with a folder in it where it says (results/ only when asked for)
    base = Path(cfg.results) if Path(cfg.results).parent != Path(".") else out / cfg.results
    path = write_results(f"{base}.json", data)
    if cfg.figures:
        figures.team_figure(flown, base, points=policy is not None)
    print(f"wrote {path}" + (" and its figure (PNG + PDF)" if cfg.figures else ""))
    return summary


lab_schema.register()
runs.register_resolvers()  # before @hydra.main composes conf/lab.yaml


@hydra.main(version_base="1.3", config_path="../conf", config_name="lab")
@runs.one_line_errors
def main(cfg: DictConfig) -> dict:
    out = Path(HydraConfig.get().runtime.output_dir)
    with runs.discarded_on_failure():  # a bad config leaves no folder behind; a stopped run keeps its recording
        cfg = validate(cfg)  # bad settings fail here, before any work
        torch.set_num_threads(int(cfg.num_threads))  # one tick is tiny: threads only add contention
        if emulator.num_deputies(cfg.experiment) is not None:
            with runs.lock_run(out):
                return run_team(cfg, OmegaConf.to_container(cfg.experiment, resolve=True), out)
        loops = list(cfg.experiment.paper_loops) if cfg.loop == "paper" else [cfg.loop]
        experiment = OmegaConf.to_container(cfg.experiment, resolve=True)
        if filter_options(cfg) is None:  # rta=off: off in every experiment
            experiment["rta_settings"] = ["off"]
        lab = emulator.LabSetup.from_config(OmegaConf.to_container(cfg.lab, resolve=True))
        controller, sun_angle_obs = make_controller(cfg)
        policy_path = str(policy_location(cfg)[1].resolve()) if cfg.experiment.controller == "nnc" else None
        with runs.lock_run(out):
            log.info("experiment %s (%s loop%s, %g space s) into %s", experiment["id"], cfg.loop,
                     "s" if len(loops) > 1 else "", duration(cfg, experiment), runs.shown(out))
            summaries = {}
            for loop in loops:
                directory = out / loop if cfg.loop == "paper" else out
                summaries[loop] = run_one(cfg, experiment, controller, sun_angle_obs, loop, directory, lab, policy_path)
                brief = {k: summaries[loop][k] for k in ("points_inspected", "delta_v", "min_distance_m",
                                                         "rta_interventions", "lab_rta_interventions",
                                                         "tracking_error_lab_cm")}
                log.info(f"experiment {experiment['id']} {loop} loop: " + json.dumps(brief, default=float))
            if cfg.loop == "paper":
                runs.atomic_text(out / "summary.json", json.dumps(summaries, indent=2) + "\n")
    print(f"wrote {runs.shown(out)} (summary.json, recording.npz{', figures' if cfg.figures else ''})")
    return summaries


if __name__ == "__main__":
    sys.argv = runs.quote_numeric_group(sys.argv, "experiment")
    runs.cli(main)
