"""Evaluate trained NNCs into the paper's Table 3; select the baseline and best NNCs; figures; export.

    python -m inspection.evaluate run=outputs/multirun/2026-12-12/10-00-00   # a sweep (or one run folder)

For every run folder under ``run`` (a folder holding ``checkpoints/last.pt``) it plays ``episodes``
deterministic episodes from the fixed ``seed`` with the RTA off and on, and writes into
``<run>/evaluation/``: ``metrics.json``, ``metrics.csv``, ``episodes.csv`` (one row per episode),
figures of the first episode and the exported policy. Into ``<run root>/evaluation/``: ``table3.md`` (laid
out like the paper's Table 3, mean ± std), ``runs.csv``, ``selected.yaml`` (read by the lab experiments) and
box plots across seeds.

TensorBoard: into the run folder itself (one event file ``*.evaluation``, replaced by the next evaluation),
so that the run's one HParams row (written by :mod:`inspection.train`) gets these metrics beside its
training hparams; the episode index is the step. Per RTA mode ``<rta>`` (off | on):
``evaluation/rta_<rta>/episode/<metric>`` (each episode), ``evaluation/rta_<rta>/mean/<metric>`` (the running
mean; its last point is the Table 3 mean, the HParams column), for the metrics of ``metrics.csv``, and the
histograms ``evaluation_distribution/rta_<rta>/{reward, num_inspected, delta_v, min_distance}``. The end-of-training
evaluation of :mod:`inspection.train` is tagged ``train_eval/`` (another seed, fewer episodes): never mixed.
The custom-scalars layout is :func:`inspection.tensorboard.dashboard_layout`, written into every run folder
(:func:`inspection.tensorboard.write_evaluation_events`).

The selection (best and baseline per observation variant) and Table 3 are :mod:`inspection.selection`'s; the
exported policy and the shipped NNCs (``ship=<folder>``) :mod:`inspection.export`'s.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import torch
import yaml
from omegaconf import DictConfig, OmegaConf

from inspection import plots, schema
from inspection.checkpoint import find_runs, is_team, load_policy, read_each
from inspection.constants import EVALUATION_SEED
from inspection.export import check_ship_folder, export_policy, ship_selected
from inspection.factory import Composition, transform_enabled
from inspection.progress import Progress, check_every, show_bar
from inspection.rollout import run_episodes, summarize
from inspection.rta.transform import resolved_settings
from inspection.runs import atomic_text, cli, discarded_on_failure, lock_run, one_line_errors, register_resolvers, shown
from inspection.selection import METRICS, run_info, select, table3
from inspection.tensorboard import write_evaluation_events

log = logging.getLogger(__name__)

DEFAULT_FOLDER = "evaluation"  # <run>/evaluation/ and <root>/evaluation/
FOLDER_NAME = re.compile(r"[A-Za-z0-9._-]+")
SAFETY_FILTER = {"_target_": "inspection.rta.transform.SafetyFilter"}  # the RTA-on mode's filter by default


@dataclass(frozen=True)
class EvaluationSettings:
    """How :func:`evaluate_runs` evaluates. Each run's env is its stored composition (the checkpoint's
    ``composition``: base env keywords and transforms by slot) replayed with these replacements:

    - ``env``: ``InspectionEnv`` keywords merged over the run's (the CLI's default: the paper's env, crash radius
      10 m, bounds 1000 m, illumination on, so that runs trained in other envs stand on one footing); ``None``
      keeps each run's own. ``max_steps`` shortens the episodes (wins over ``env["max_steps"]``).
    - ``transforms``: slot -> spec, replacing those slots (e.g. ``lab_noise`` switched off: the paper's env has
      none, whatever the run trained with); a slot not named keeps the run's own transform.
    - ``rta``: the modes, "off" and/or "on"; ``rta_spec`` the filter of the RTA-on mode (a ``SafetyFilter``
      spec; its state keys default to those of the run's own ``rta`` slot, so a run trained on measured
      states is filtered on them, when ``transforms`` replaces none). The RTA-off mode switches the slot off.
    - ``trusted``: build whatever the checkpoints' stored compositions name (default: registered transforms only,
      :func:`inspection.checkpoint.load_policy`).
    - ``select_unfinished``: let the selection pick runs that did not finish training (marked in every table).
    - ``ship``: a folder to write the selected NNCs into (:func:`inspection.export.ship_selected`), whose
      git-tracked files are replaced only with ``ship_overwrite``. ``folder``: the results' folder name, in each
      run and in the root.
    """

    episodes: int = 100
    seed: int = EVALUATION_SEED
    rta: Sequence[str] = ("off", "on")
    rta_spec: Mapping = field(default_factory=lambda: dict(SAFETY_FILTER))
    transforms: Mapping = field(default_factory=dict)
    env: Mapping | None = None
    max_steps: int | None = None
    obs: str | None = None
    record: int = 1
    figures: bool = True
    export: bool = True
    progress: bool | str = "auto"
    progress_every: float = 30.0
    ship: str | Path | None = None
    ship_overwrite: bool = False
    folder: str = DEFAULT_FOLDER
    trusted: bool = False
    select_unfinished: bool = False

    def __post_init__(self):
        folder, episodes, seed = self.folder, self.episodes, self.seed
        if not (isinstance(folder, str) and FOLDER_NAME.fullmatch(folder) and folder not in (".", "..", "checkpoints")):
            raise ValueError(f"folder must be a plain folder name (letters, digits, '.', '_', '-'; not 'checkpoints'), "
                             f"got {folder!r}")
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        if isinstance(self.rta, str) or not self.rta or any(r not in ("off", "on") for r in self.rta):
            raise ValueError(f"rta_settings must list one or both of ['off', 'on'], got {self.rta!r}")
        object.__setattr__(self, "rta", tuple(dict.fromkeys(self.rta)))
        if self.env is not None and not isinstance(self.env, Mapping):
            raise ValueError(f"env must be a mapping of InspectionEnv keywords or None, got {self.env!r}")
        if not isinstance(self.rta_spec, Mapping) or "_target_" not in self.rta_spec:
            raise ValueError(f"rta_spec must be a transform spec with _target_, got {self.rta_spec!r}")
        if not isinstance(self.transforms, Mapping):
            raise ValueError(f"transforms must map slot names to transform specs, got {self.transforms!r}")
        show_bar(self.progress)  # a bad setting fails here, before any work
        check_every(self.progress_every)

    def composition(self, stored: Composition, rta: str) -> Composition:
        """The env of one run in one RTA mode: its stored composition with this evaluation's replacements."""
        env = {**(self.env or {}), **({} if self.max_steps is None else {"max_steps": self.max_steps})}
        spec = {**dict(self.rta_spec), "enabled": rta == "on"}
        own = stored.transforms.get("rta")
        if rta == "on" and not self.transforms and isinstance(own, Mapping):
            # every transform of the run is kept: filter the state its own filter read (measured, with lab noise)
            spec = {**{k: own[k] for k in ("position_key", "velocity_key") if k in own}, **spec}
        return stored.replace(env, **dict(self.transforms), rta=spec)


def evaluate_runs(root: str | Path, settings: EvaluationSettings | None = None, skip: Sequence[Path] = ()) -> dict:
    """Evaluate every run under ``root`` but those in ``skip`` (see :class:`EvaluationSettings`); write the
    per-run and per-sweep files; return the rows, the selection and the folder written."""
    settings = settings or EvaluationSettings()
    if settings.ship is not None:
        check_ship_folder(settings.ship, settings.ship_overwrite)  # before the evaluation, not after it
    root = Path(root)
    runs = [run for run in find_runs(root) if run not in set(skip)]
    # Every policy is read before anything is written: a refused run is one line, and the others go on.
    policies, refused = read_each(runs, lambda run: load_policy(run, settings.obs, trusted=settings.trusted), log)
    with contextlib.ExitStack() as locks:  # one writer per run: a training or another evaluation holds it
        for run, _ in policies:
            locks.enter_context(lock_run(run))
        return _evaluate_locked(root, policies, settings, refused)


def _evaluate_locked(root: Path, policies, settings: EvaluationSettings, refused: Sequence[str] = ()) -> dict:
    rows, groups = [], {}
    jobs = [(run, policy, rta) for run, policy in policies for rta in settings.rta]
    log.info("evaluating %d run(s), RTA %s, %d episodes each, into %s and <run>/%s", len(policies),
             " and ".join(settings.rta), settings.episodes, shown(root / settings.folder), settings.folder)
    progress = Progress(len(jobs), f"evaluate {settings.episodes} episodes", unit="evaluation", setting=settings.progress,
                        every=settings.progress_every, logger=log)
    per_run: dict[Path, dict] = {}
    for run, policy, rta in jobs:
        composition = settings.composition(policy.composition, rta)
        eval_env = composition.build(settings.episodes, seed=settings.seed)
        metrics, recorded = run_episodes(policy, eval_env, settings.record)
        info = run_info(run, policy)
        summary = summarize(metrics)
        rows.append({**info, "rta": rta, "episodes": settings.episodes, **summary})
        entry = per_run.setdefault(run, {"info": info, "results": {}, "episodes": [], "recorded": {}, "metrics": {},
                                         "composition": {}})
        entry["results"][rta] = summary
        entry["metrics"][rta] = metrics
        entry["recorded"][rta] = recorded
        entry["composition"][rta] = composition.to_dict()
        for i in range(settings.episodes):
            entry["episodes"].append({"rta": rta, "episode": i, **{k: float(v[i]) for k, v in metrics.items()}})
        progress.update(1, run=f"{run.name} rta={rta}", n_p=round(summary["num_inspected"], 1),
                        reward=round(summary["reward"], 2))
    progress.close()

    folder = settings.folder
    for run, entry in per_run.items():
        out = run / folder
        info = entry["info"]
        policy = dict(policies)[run]
        first = next(iter(entry["composition"].values()))
        noise = first["transforms"].get("lab_noise")
        result = {**info, "episodes": settings.episodes, "seed_eval": settings.seed,
                  "rta_options": dict(settings.rta_spec), "env_eval": first["env"],
                  "lab_noise_eval": noise if transform_enabled(noise) else None,
                  "composition_eval": entry["composition"], "results": entry["results"]}
        if settings.export:
            result["export"] = export_policy(policy, out)
        atomic_text(out / "metrics.json", json.dumps(result, indent=2))
        atomic_text(out / "metrics.csv", _csv([r for r in rows if r["run"] == str(run)]))
        atomic_text(out / "episodes.csv", _csv(entry["episodes"]))
        write_evaluation_events(run, entry["metrics"], [key for key, _ in METRICS], folder)
        for rta_name in entry["results"]:
            if settings.figures and entry["recorded"][rta_name]:
                # the trial id of the HParams tab (obs, seed, preset), not the run's long folder name
                title = f"obs {info['obs']}, seed {info['seed']}, {info['preset']} preset: RTA {rta_name}"
                plots.save(plots.episode_figure(entry["recorded"][rta_name][0], title), out / "figures" / f"episode_rta_{rta_name}")
        groups.setdefault(f"{info['obs']}", {k: [] for k, _ in METRICS})
        for key, _ in METRICS:
            groups[info["obs"]][key].append(entry["results"]["off" if "off" in entry["results"] else "on"][key])

    out = root / folder
    selected = select(rows, settings.select_unfinished)
    refusals = "".join(f"\n- {reason}" for reason in refused)
    atomic_text(out / "table3.md", table3(rows, selected) + (f"\nRefused, not evaluated:\n{refusals}\n" if refused else ""))
    atomic_text(out / "runs.csv", _csv(rows))
    atomic_text(out / "selected.yaml", yaml.safe_dump({"episodes": settings.episodes, "seed": settings.seed, **selected},
                                                      sort_keys=False))
    if settings.figures:
        plots.save(plots.metric_boxplots(groups, METRICS[:4]), out / "boxplots")
    if settings.ship is not None:
        ship_selected(selected, settings.ship, settings.ship_overwrite)
    return {"rows": rows, "selected": selected, "folder": out}


def _csv(rows: Sequence[Mapping]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def settings_from_config(cfg: DictConfig) -> EvaluationSettings:
    """The CLI's settings: the env group's env and no lab noise (the paper's), or each run's own env and
    lab noise with ``in_training_env=true``; a lab_noise group that is on replaces the run's in either case.
    The rta group is the RTA-on mode's filter; ``rta=off`` drops that mode."""
    rta_spec = OmegaConf.to_container(cfg.rta, resolve=True)
    noise = OmegaConf.to_container(cfg.lab_noise, resolve=True)
    keep_own_noise = cfg.in_training_env and not transform_enabled(noise)
    modes = [m for m in cfg.rta_settings if transform_enabled(rta_spec) or m == "off"]
    return EvaluationSettings(
        episodes=cfg.episodes, seed=cfg.seed, rta=tuple(resolved_settings(modes) if modes else ()),
        rta_spec={k: v for k, v in rta_spec.items() if k != "enabled"},
        transforms={} if keep_own_noise else {"lab_noise": noise},
        env=None if cfg.in_training_env else OmegaConf.to_container(cfg.env, resolve=True),
        max_steps=cfg.max_steps, obs=cfg.obs, record=cfg.record, figures=cfg.figures, export=cfg.export,
        progress=cfg.progress, progress_every=cfg.progress_every, ship=cfg.ship, ship_overwrite=cfg.ship_overwrite, folder=cfg.folder,
        trusted=cfg.trust, select_unfinished=cfg.select_unfinished)


schema.register()
register_resolvers()  # before @hydra.main composes conf/evaluate.yaml


def _team_runs(root: Path) -> list[Path]:
    """The runs under ``root`` whose checkpoint is a team's (``inspection.team.checkpoint``); a file that cannot be
    read is not a team's here (the single evaluation refuses it in one line)."""
    found = []
    for run in find_runs(root):
        try:
            stored = torch.load(run / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)
        except Exception:
            continue
        if is_team(stored):
            found.append(run)
    return found


def evaluate_teams(cfg: DictConfig) -> dict:
    """The team runs under ``cfg.run`` through :func:`inspection.team.evaluate.evaluate_team_runs`, with this
    config's episodes, seed, env choice, episode length, ``rta_settings`` and the rta group's filter."""
    from inspection.team.evaluate import evaluate_team_runs, team_filter_settings

    return evaluate_team_runs(cfg.run, episodes=cfg.episodes, seed=cfg.seed, rta_settings=team_filter_settings(cfg),
                              in_training_env=bool(cfg.in_training_env), max_steps=cfg.max_steps,
                              figures=bool(cfg.figures), progress=cfg.progress, progress_every=cfg.progress_every,
                              rta=OmegaConf.to_container(cfg.rta, resolve=True))


@hydra.main(version_base="1.3", config_path="conf", config_name="evaluate")
@one_line_errors
def main(cfg: DictConfig) -> None:
    """Every run under ``run``: a single deputy's into Table 3 (:func:`evaluate_runs`), a team's into the team
    table (:func:`evaluate_teams`); a folder may hold both."""
    with discarded_on_failure():  # a failed evaluation leaves no folder of its own behind
        cfg = schema.checked(cfg, schema.EvaluateConfig)
        torch.set_num_threads(int(cfg.num_threads))
        root = Path(cfg.run)
        teams = _team_runs(root) if root.is_dir() else []
        only_teams = bool(teams) and len(teams) == len(find_runs(root))
        team_result = evaluate_teams(cfg) if teams else None
        result = None if only_teams else evaluate_runs(cfg.run, settings_from_config(cfg), skip=teams)
    if team_result is not None:
        print(team_result["table"])
        print(f"wrote {shown(team_result['folder'])} (team_table.md, team_runs.csv) and */team_evaluation/ per team run")
    if result is not None:
        print((result["folder"] / "table3.md").read_text())
        print(f"wrote {result['folder']} (table3.md, runs.csv, selected.yaml) and */evaluation/ per run")


if __name__ == "__main__":
    cli(main)
