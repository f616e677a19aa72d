"""Evaluate trained NNCs, one deputy's and teams': Table 3, the team table, the selection, figures, export.

    python -m inspection.evaluate run=outputs/multirun/2026-12-12/10-00-00   # a sweep, a run folder, team runs too

Writes ``<run>/evaluation/`` (``metrics.json``, ``metrics.csv``, ``episodes.csv``, figures, exported policy) and
``<root>/evaluation/`` (``table3.md``, ``runs.csv``, ``selected.yaml``, box plots), a team's into
``team_evaluation/`` (:func:`_write_teams`); TensorBoard tags ``evaluation[_distribution]/rta_<off|on>/...``.
Why: docs/reproduce.md#evaluation-on-one-footing.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import math
import re
from collections import defaultdict
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import numpy as np
import torch
import yaml
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from inspection import plots, schema
from inspection.checkpoint import find_runs, is_team, load_checkpoint, read_each, read_policy
from inspection.constants import EVALUATION_SEED
from inspection.export import check_ship_folder, export_policy, ship_selected
from inspection.factory import Composition, transform_enabled
from inspection.progress import Progress, check_every, show_bar
from inspection.rollout import run_episodes, summarize
from inspection.rta.transform import SETTINGS as RTA_SETTINGS
from inspection.rta.transform import resolved_settings
from inspection.runs import atomic_text, cli, discarded_on_failure, lock_run, one_line_errors, register_resolvers, shown
from inspection.selection import METRICS, row_metrics, run_info, select, table3
from inspection.task import TASKS
from inspection.tensorboard import write_evaluation_events

log = logging.getLogger(__name__)

DEFAULT_FOLDER = "evaluation"  # <run>/evaluation/ and <root>/evaluation/
FOLDER_NAME = re.compile(r"[A-Za-z0-9._-]+")
SAFETY_FILTER = {"_target_": "inspection.rta.transform.SafetyFilter"}  # the RTA-on mode's filter by default
INHERITED = ("filter_dt", "discrete_dt")  # a run's own filter options, unless the evaluation's rta gives them
TEAM_ENV_KEYS = ("reward", "crash_radius", "max_distance")  # what a team takes of the evaluation's env
TASK_KEYS = ("task", "half_weighted")  # a run's own, whatever the evaluation's env says (on_its_task)


@dataclass(frozen=True)
class EvaluationSettings:
    """How :func:`evaluate_runs` replays each run's stored composition; ``ValueError`` on a bad value.

    ``env``: keywords merged over the run's (a team's: ``TEAM_ENV_KEYS`` only; None: the run's); ``transforms``: slot ->
    spec; ``rta_spec``: the RTA-on filter (state keys and :data:`INHERITED` options default to the run's); ``ship``:
    folder for the selected NNCs (tracked files replaced only with ``ship_overwrite``)."""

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
        if isinstance(self.rta, str) or not self.rta or any(r not in RTA_SETTINGS for r in self.rta):
            raise ValueError(f"rta_settings must list some of {list(RTA_SETTINGS)}, got {self.rta!r}")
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
        """One run's composition in filter setting ``rta``."""
        team = stored.num_deputies is not None
        env = {k: v for k, v in (self.env or {}).items() if not team or k in TEAM_ENV_KEYS}
        env = on_its_task(env, stored.env)
        env.update({} if self.max_steps is None else {"max_steps": self.max_steps})
        spec = {**dict(self.rta_spec), "enabled": rta != "off", **({"mode": rta} if team and rta != "off" else {})}
        own = stored.transforms.get("rta")
        if rta != "off" and isinstance(own, Mapping):
            # the filter's period and rows its policy trained with; every transform of the run kept: the state read
            kept = [k for k in INHERITED if k not in self.rta_spec]
            kept += [] if self.transforms else ["position_key", "velocity_key"]
            spec = {**{k: own[k] for k in kept if k in own}, **spec}
        return stored.replace(env, **dict(self.transforms), rta=spec)


def evaluate_runs(root: str | Path, settings: EvaluationSettings | None = None) -> dict:
    """Evaluate every run under ``root``; returns ``rows``, ``selected``, ``folder`` (None without a single
    deputy) and ``team_rows``, ``team_table``, ``team_folder``."""
    settings = settings or EvaluationSettings()
    if settings.ship is not None:
        check_ship_folder(settings.ship, settings.ship_overwrite)  # before the evaluation, not after it
    root = Path(root)
    # Every policy is read before anything is written: a refused run is one line, and the others go on.
    policies, refused = read_each(find_runs(root), lambda run: _read_run(run, settings), log)
    with contextlib.ExitStack() as locks:  # one writer per run: a training or another evaluation holds it
        for run, _ in policies:
            locks.enter_context(lock_run(run))
        return _evaluate_locked(root, policies, settings, refused)


@dataclass(frozen=True)
class TeamRun:
    """A team run's policy, composition and checkpoint."""

    policy: object
    composition: Composition
    checkpoint: dict


def _read_run(run: Path, settings: EvaluationSettings):
    """A single deputy's policy or a :class:`TeamRun`; raises for a composition it cannot replay."""
    checkpoint = load_checkpoint(run)
    if not is_team(checkpoint):
        policy = read_policy(checkpoint, settings.obs, trusted=settings.trusted)
        for rta in resolved_settings(settings.rta):  # a bad setting: one line now, not mid-evaluation
            _first_step(_env(policy, rta, settings, episodes=1))
        return policy
    policy = read_policy(checkpoint, trusted=settings.trusted)
    team = TeamRun(policy, policy.composition, checkpoint)
    for setting in team_settings(settings):  # the same for a team
        _first_step(_env(team, setting, settings, episodes=1))
    return team


def _evaluate_locked(root: Path, policies, settings: EvaluationSettings, refused: Sequence[str] = ()) -> dict:
    singles = [(run, p) for run, p in policies if not isinstance(p, TeamRun)]
    teams = [(run, p) for run, p in policies if isinstance(p, TeamRun)]
    jobs = [(run, p, rta) for run, p in singles for rta in resolved_settings(settings.rta)] + \
        [(run, p, setting) for run, p in teams for setting in team_settings(settings)]
    folders = ([root / settings.folder] if singles else []) + ([root / team_folder(settings)] if teams else [])
    # the first line a user reads names where the results go
    each = "" if all(run == root for run, _ in policies) else f" and <run>/{'|'.join(f.name for f in folders)}"
    log.info("evaluating %d run(s) into %s%s: %d settings (run x RTA) of %d episodes", len(policies),
             " and ".join(shown(f) for f in folders), each, len(jobs), settings.episodes)
    progress = Progress(0, "evaluate", unit="step", setting=settings.progress, every=settings.progress_every,
                        logger=log)
    done = {}
    for i, (run, policy, rta) in enumerate(jobs, 1):
        name = f"{run.name} rta={rta}"
        log.info("setting %d/%d: %s, %d episodes", i, len(jobs), name, settings.episodes)
        env = _env(policy, rta, settings)
        before = progress.done  # the total: the settings left as long as this one (exact when every run's env is)
        progress.set_total(before + env.base_env.max_steps * (len(jobs) - i + 1))
        progress.metrics["setting"] = name
        team = isinstance(policy, TeamRun)
        metrics, recorded = run_episodes(policy.policy if team else policy, env,
                                         (1 if settings.figures else 0) if team else settings.record, progress.update)
        progress.update(env.base_env.max_steps - (progress.done - before))  # the steps after every episode ended
        done[run, rta] = metrics, recorded
        weight = f", W {metrics['inspected_weight'].mean():.3f}" if "inspected_weight" in metrics else ""
        log.info("%s: n_p %.1f%s, ΔV %.3g m/s, reward %.3g, success %.0f %%", name, metrics["num_inspected"].mean(),
                 weight, metrics["delta_v"].mean(), metrics["reward"].mean(), 100 * metrics["success"].mean())
    progress.close()
    out = _write_single(root, singles, done, settings, refused) if singles else {"rows": [], "selected": {}, "folder": None}
    return {**out, **(_write_teams(root, teams, done, settings, refused) if teams else
                      {"team_rows": [], "team_table": None, "team_folder": None})}


def on_its_task(env: Mapping, stored: Mapping) -> dict:
    """Env keywords for a run trained on ``stored``: its task and options kept, another task's reward
    replaced by its task's own."""
    task = stored.get("task", "inspection")
    env = {k: v for k, v in env.items() if k not in TASK_KEYS}
    made_for = {t.reward: name for name, t in TASKS.items()}  # a task's own reward; the rest (act3) the paper task's
    if isinstance(env.get("reward"), str) and made_for.get(env["reward"], "inspection") != task:
        env["reward"] = TASKS[task].reward
    return {**env, **{k: stored[k] for k in TASK_KEYS if k in stored}}


def _first_step(env) -> None:
    """Reset and step ``env`` once, to raise what only a reset or a step finds."""
    td = env.reset()
    td.update(env.full_action_spec.zero())
    env.step(td)


def _env(policy, rta: str, settings: EvaluationSettings, episodes: int | None = None):
    return settings.composition(policy.composition, rta).build(episodes or settings.episodes, seed=settings.seed)


def _write_single(root: Path, policies, done: Mapping, settings: EvaluationSettings, refused) -> dict:
    rows, groups, per_run = [], {}, {}
    for run, policy, rta in [(run, p, rta) for run, p in policies for rta in resolved_settings(settings.rta)]:
        metrics, recorded = done[run, rta]
        info, summary = run_info(run, policy), summarize(metrics)
        rows.append({**info, "rta": rta, "episodes": settings.episodes, **summary})
        entry = per_run.setdefault(run, {"info": info, "results": {}, "episodes": [], "recorded": {}, "metrics": {},
                                         "composition": {}})
        entry["results"][rta] = summary
        entry["metrics"][rta] = metrics
        entry["recorded"][rta] = recorded
        entry["composition"][rta] = settings.composition(policy.composition, rta).to_dict()
        for i in range(settings.episodes):
            entry["episodes"].append({"rta": rta, "episode": i, **{k: float(v[i]) for k, v in metrics.items()}})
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
        write_evaluation_events(run, entry["metrics"], [key for key, _ in row_metrics(next(iter(entry["results"].values())))], folder)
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
    atomic_text(out / "table3.md", table3(rows, selected) + _refusals(refused))
    atomic_text(out / "runs.csv", _csv(rows))
    atomic_text(out / "selected.yaml", yaml.safe_dump({"episodes": settings.episodes, "seed": settings.seed, **selected},
                                                      sort_keys=False))
    if settings.figures:
        plots.save(plots.metric_boxplots(groups, METRICS[:4]), out / "boxplots")
    if settings.ship is not None:
        ship_selected(selected, settings.ship, settings.ship_overwrite)
    return {"rows": rows, "selected": selected, "folder": out}


def _refusals(refused: Sequence[str]) -> str:
    """The tables' closing list of the runs refused (one reason each), "" when none was."""
    if not refused:
        return ""
    return "\nRefused, not evaluated:\n" + "".join(f"\n- {reason}" for reason in refused) + "\n"


def _csv(rows: Sequence[Mapping]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=list(dict.fromkeys(k for row in rows for k in row)))  # tasks' keys differ
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def settings_from_config(cfg: DictConfig, given: Collection[str] = ()) -> EvaluationSettings:
    """The CLI's :class:`EvaluationSettings`; an :data:`INHERITED` rta option stays each run's
    unless ``given`` (the command line's keys) holds it. Why: docs/composition.md#stored-and-replayed."""
    rta_spec = OmegaConf.to_container(cfg.rta, resolve=True)
    rta_spec = {k: v for k, v in rta_spec.items() if k != "enabled" and (k not in INHERITED or f"rta.{k}" in given)}
    noise = OmegaConf.to_container(cfg.lab_noise, resolve=True)
    keep_own_noise = cfg.in_training_env and not transform_enabled(noise)
    modes = [m for m in cfg.rta_settings if cfg.rta.enabled or m == "off"]
    return EvaluationSettings(
        episodes=cfg.episodes, seed=cfg.seed, rta=tuple(modes),
        rta_spec=rta_spec,
        transforms={} if keep_own_noise else {"lab_noise": noise},
        env=None if cfg.in_training_env else OmegaConf.to_container(cfg.env, resolve=True),
        max_steps=cfg.max_steps, obs=cfg.require_obs, record=cfg.record, figures=cfg.figures, export=cfg.export,
        progress=cfg.progress, progress_every=cfg.progress_every, ship=cfg.ship, ship_overwrite=cfg.ship_overwrite, folder=cfg.folder,
        trusted=cfg.trust, select_unfinished=cfg.select_unfinished)


schema.register()
register_resolvers()  # before @hydra.main composes conf/evaluate.yaml


def team_settings(settings: EvaluationSettings) -> list[str]:
    """A team's filters of ``settings.rta``: ``off`` or a team mode."""
    return resolved_settings(settings.rta, settings.rta_spec.get("mode") or "decentralized")


def team_folder(settings: EvaluationSettings) -> str:
    """``team_<folder>``: the team results' folder name."""
    return f"team_{settings.folder}"


# Table 3's team columns: (metric, label, how a run's episodes become one number)
COLUMNS = (
    ("num_inspected", "team n_p", "mean"),
    ("delta_v", "team ΔV (m/s)", "mean"),
    ("deputy_delta_v", "ΔV per deputy (m/s)", "mean"),
    ("success", "success (%)", "mean"),
    ("steps_to_success", "steps to success", "nanmean"),
    ("reward", "reward", "mean"),
    ("min_pair_distance", "min pair distance (m)", "min"),
    ("crash", "crashes", "sum"),
    ("deputy_collision", "deputy collisions", "sum"),
)


def run_scores(episodes: Mapping[str, Sequence]) -> dict[str, float]:
    """One run's :data:`COLUMNS` from its per-episode metrics (``deputy_delta_v`` [n, M] averaged first)."""
    out = {}
    for metric, _, how in COLUMNS:
        values = np.asarray(episodes[metric], dtype=np.float64)
        values = values.mean(-1) if values.ndim == 2 else values
        if how == "nanmean":
            value = float(np.nanmean(values)) if np.isfinite(values).any() else math.nan
        else:
            value = float(getattr(np, how)(values))
        out[metric] = value * (100.0 if metric == "success" else 1.0)
    return out


def team_table(rows: Sequence[Mapping], reps: int = 2000) -> str:
    """Markdown: per (M, algorithm, policy, setting) each column's IQM over runs and 95 % interval."""
    from inspection.report import iqm_with_interval
    from inspection.rta.team import SETTINGS

    groups = defaultdict(list)
    for row in rows:
        groups[(row["num_deputies"], row["algorithm"], row["policy"], row["rta"])].append(row)
    header = ["M", "algorithm", "policy", "RTA", "runs", *[label for _, label, _ in COLUMNS]]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for key in sorted(groups, key=lambda k: (k[0], k[1], k[2], SETTINGS.index(k[3]))):
        members = groups[key]
        unfinished = sum(not m.get("finished", True) for m in members)
        cells = [str(key[0]), key[1], key[2], key[3],
                 f"{len(members)} ({unfinished} unfinished)" if unfinished else str(len(members))]
        for metric, _, _ in COLUMNS:
            scores = np.array([m[metric] for m in members], dtype=np.float64)
            scores = scores[np.isfinite(scores)]
            if not len(scores):
                cells.append("–")
                continue
            if len(scores) == 1:  # one run: its number, no interval to draw
                cells.append(f"{scores[0]:.3g}")
                continue
            iqm, low, high = iqm_with_interval(scores[:, None], reps=reps)[:, 0]
            cells.append(f"{iqm:.3g} [{low:.3g}, {high:.3g}]")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _write_teams(root: Path, teams, done: Mapping, settings: EvaluationSettings, refused) -> dict:
    """Writes ``<run>/team_<folder>/`` ``metrics.json``, ``trajectories_<setting>`` figures and
    ``<root>/team_<folder>/`` ``team_table.md``, ``team_runs.csv``."""
    folder, rows = team_folder(settings), []
    replaced = {k: v for k, v in (settings.env or {}).items() if k in TEAM_ENV_KEYS}
    given = settings.rta_spec.get("discrete_dt")
    for run, team in teams:
        per_setting, M, composed = {}, team.composition.num_deputies, {}
        for setting in team_settings(settings):
            metrics, recorded = done[run, setting]
            episodes = {k: v.tolist() for k, v in metrics.items()}
            summary = summarize({k: v if v.dim() == 1 else v.mean(-1) for k, v in metrics.items()})
            per_setting[setting] = {"summary": summary, "episodes": episodes}
            composed[setting] = settings.composition(team.composition, setting).to_dict()
            rows.append({"run": shown(run), "num_deputies": M, "obs": team.composition.obs,
                         "algorithm": team.checkpoint["algorithm"], "policy": team.checkpoint["policy"],
                         "seed": team.checkpoint["config"].get("seed"), "finished": bool(team.checkpoint["finished"]),
                         "rta": setting, **run_scores(episodes)})
            if settings.figures and recorded:
                title = f"{shown(run)}: M = {M}, RTA {setting}"
                plots.save(plots.team_figure(recorded[0], title), run / folder / f"trajectories_{setting}")
        filtered = [c["transforms"]["rta"] for c in composed.values() if c["transforms"]["rta"].get("enabled")]
        discrete_dt = filtered[0].get("discrete_dt") if filtered else given
        evaluated = {"episodes": settings.episodes, "seed": settings.seed,
                     "env": "training" if settings.env is None else replaced, "discrete_dt": discrete_dt,
                     "composition_eval": composed, "settings": per_setting}
        atomic_text(run / folder / "metrics.json", json.dumps(evaluated, indent=1, default=float) + "\n")
    table = team_table(rows)
    where = "runs' own envs" if settings.env is None else \
        "env " + ", ".join(f"{k} {v}" for k, v in replaced.items()) + " (the rest each run's own)"
    where += "" if given is None else f", the filter's discrete-time rows over {given:g} s"
    where += "" if "discrete_dt" in settings.rta_spec else ", the filter's rows each run's own (rta.discrete_dt)"
    header = (f"# Teams: Table 3's columns\n\n{settings.episodes} deterministic episodes per run and setting from env "
              f"seed {settings.seed}, in the {where}; each cell: the interquartile mean over runs of the runs' numbers "
              "(means; the minimum for the pair distance; counts for crashes and collisions) and its 95 % "
              "stratified-bootstrap interval.\n\n")
    out = root / folder
    atomic_text(out / "team_table.md", header + table + _refusals(refused))
    atomic_text(out / "team_runs.csv", _csv(rows))
    return {"team_rows": rows, "team_table": table, "team_folder": out}


@hydra.main(version_base="1.3", config_path="conf", config_name="evaluate")
@one_line_errors
def main(cfg: DictConfig) -> None:
    """Evaluate every run under ``run`` (:func:`evaluate_runs`)."""
    with discarded_on_failure():  # a failed evaluation leaves no folder of its own behind
        cfg = schema.checked(cfg, schema.EvaluateConfig)
        torch.set_num_threads(int(cfg.num_threads))
        given = {override.split("=", 1)[0].lstrip("+~") for override in HydraConfig.get().overrides.task}
        result = evaluate_runs(cfg.run, settings_from_config(cfg, given))
    if result["team_folder"] is not None:
        print(result["team_table"])
        print(f"wrote {shown(result['team_folder'])} (team_table.md, team_runs.csv) and */{result['team_folder'].name}/ "
              "per team run")
    if result["folder"] is not None:
        print((result["folder"] / "table3.md").read_text())
        print(f"wrote {result['folder']} (table3.md, runs.csv, selected.yaml) and */{result['folder'].name}/ per run")


if __name__ == "__main__":
    cli(main)
