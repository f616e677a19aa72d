"""Evaluate trained teams (docs/teams.md): Table 3's columns for teams, the filter off and on, per team size.

Usage::

    python -m inspection.team.evaluate run=outputs/team_train/<date>/<run>        # one run
    python -m inspection.team.evaluate run=outputs/multirun/<date>/<time>_team_train episodes=100
    python -m inspection.team.evaluate run=... 'rta_modes=[off,centralized]'

Every team run under ``run`` (a folder holding a team checkpoint, or a folder above several) flies ``episodes``
deterministic team episodes from the env seed ``seed`` (the same starts for every run of a team size) in the
paper's env (crash 10 m, bounds 1000 m, the paper reward; ``in_training_env=true``: the run's own env), once per
filter setting of ``rta_modes``: ``off``, ``decentralized`` or ``centralized`` (``TeamSafetyFilter``). Written:

- ``<run>/team_evaluation/metrics.json``: per setting, the means and stds of
  :func:`inspection.team.rollout.team_episode_metrics` and every episode's numbers; figures
  ``<run>/team_evaluation/trajectories_<setting>.png|pdf`` (each deputy's path, the points coloured by the deputy
  that saw them first);
- ``<root>/team_evaluation/team_table.md`` and ``team_runs.csv``: per (team size, algorithm, policy, setting), the
  interquartile mean over runs (seeds) of each run's means, with its 95 % stratified-bootstrap interval.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import Compose, TransformedEnv

from inspection import runs, schema
from inspection.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_NAME, read_each
from inspection.constants import EVALUATION_SEED
from inspection.env import GROUP, InspectionEnv
from inspection.progress import Progress
from inspection.rta.team import SETTINGS as RTA_SETTINGS
from inspection.rollout import summarize
from inspection.runs import atomic_text, cli, discarded_on_failure, one_line_errors
from inspection.team import schema as team_schema
from inspection.team.checkpoint import load_team_checkpoint, load_team_policy
from inspection.team.rollout import run_team_episodes
from inspection.team.transforms import TeamSafetyFilter
from inspection.transforms import observation_norm

log = logging.getLogger(__name__)

FOLDER = "team_evaluation"


def paper_env() -> dict:
    """Where Table 3 is measured: conf/env/paper.yaml's reward, crash radius and bounds (their one definition)."""
    return {key: value for key, value in runs.composed_group("env", "paper").items()
            if key in ("reward", "crash_radius", "max_distance")}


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


class EvaluationError(ValueError):
    """A setting the team evaluation cannot start with."""


def find_team_runs(root: str | Path) -> list[Path]:
    """Team run folders (``checkpoints/last.pt`` written by ``inspection.team.train``) at or under ``root``."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"run must be a team run folder or a folder above several, got {str(root)!r}, "
                                "which is not a folder")
    candidates = [root] if (root / "checkpoints" / CHECKPOINT_NAME).is_file() else \
        sorted(p.parent.parent for p in root.rglob(f"checkpoints/{CHECKPOINT_NAME}"))
    found = []
    for run in candidates:  # a single deputy's run is not a team's; one that cannot be read is refused later
        try:
            stored = torch.load(run / "checkpoints" / CHECKPOINT_NAME, map_location="cpu", weights_only=True)
        except Exception:
            found.append(run)
            continue
        if not (isinstance(stored, dict) and stored.get("format") == CHECKPOINT_FORMAT):
            found.append(run)
    if not found:
        raise FileNotFoundError(f"no trained team under {str(root)!r}: no checkpoints/{CHECKPOINT_NAME} written by "
                                "inspection.team.train")
    return found


def evaluation_env(keywords: Mapping, setting: str, episodes: int, seed: int, in_training_env: bool = False,
                   max_steps: int | None = None, discrete_dt: float | None = None) -> TransformedEnv:
    """``episodes`` teams of the run's size and observation in the paper's env (or its own), with the filter of
    ``setting`` (``RTA_SETTINGS``) on the action path (``discrete_dt``: its discrete-time rows, ``TeamRTA``)."""
    env_keywords = dict(keywords) if in_training_env else {**keywords, **paper_env()}
    if max_steps is not None:
        env_keywords["max_steps"] = max_steps
    base = InspectionEnv(batch_size=[episodes], seed=seed, **env_keywords)
    chain = ([TeamSafetyFilter(setting, discrete_dt=discrete_dt)] if setting != "off" else []) + [observation_norm(group=GROUP)]
    return TransformedEnv(base, Compose(*chain))


def _per_run(values: np.ndarray, how: str) -> float:
    if how == "sum":
        return float(np.sum(values))
    if how == "min":
        return float(np.min(values))
    if how == "nanmean":
        return float(np.nanmean(values)) if np.isfinite(values).any() else math.nan
    return float(np.mean(values))


def run_scores(episodes: Mapping[str, Sequence]) -> dict[str, float]:
    """One run's numbers of Table 3's team columns from its per-episode metrics (``metrics.json``'s episodes)."""
    out = {}
    for metric, _, how in COLUMNS:
        values = np.asarray(episodes[metric], dtype=np.float64)
        out[metric] = _per_run(values, how) * (100.0 if metric == "success" else 1.0)
    return out


def team_table(rows: Sequence[Mapping], reps: int = 2000) -> str:
    """Markdown: per (team size, algorithm, policy, setting), the IQM over runs of each column with its 95 %
    interval (``inspection.report.iqm_with_interval``); a column whose runs all lack it (steps to success
    without a success) is a dash."""
    from inspection.report import iqm_with_interval

    groups = defaultdict(list)
    for row in rows:
        groups[(row["num_deputies"], row["algorithm"], row["policy"], row["rta"])].append(row)
    header = ["M", "algorithm", "policy", "RTA", "runs", *[label for _, label, _ in COLUMNS]]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for key in sorted(groups, key=lambda k: (k[0], k[1], k[2], RTA_SETTINGS.index(k[3]))):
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
            iqm, low, high = iqm_with_interval(scores[:, None], reps=reps)[:, 0]
            cells.append(f"{iqm:.3g} [{low:.3g}, {high:.3g}]" if len(scores) > 1 else f"{iqm:.3g}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def trajectory_figure(episode: Mapping[str, np.ndarray], title: str):
    """Left: each deputy's path (3D, Hill's frame; a dot at its start) around the chief. Right: the chief's 99
    points on a map of azimuth and elevation, coloured by the deputy that saw each first (grey: never seen)."""
    from matplotlib.figure import Figure

    from inspection.chief import CHIEF_RADIUS
    from inspection.plots import equal_3d

    figure = Figure(figsize=(11, 4.8))
    ax = figure.add_subplot(1, 2, 1, projection="3d")
    positions, first, points = episode["position"], episode["first_seen_by"], episode["points"]
    M = positions.shape[1]
    colors = [f"C{i}" for i in range(M)]
    u, v = np.mgrid[0:2 * np.pi:24j, 0:np.pi:12j]  # the chief (its points are on the map at the right)
    ax.plot_surface(CHIEF_RADIUS * np.cos(u) * np.sin(v), CHIEF_RADIUS * np.sin(u) * np.sin(v), CHIEF_RADIUS * np.cos(v),
                    color="0.6", alpha=0.5, linewidth=0)
    for i in range(M):
        ax.plot(*positions[:, i].T, lw=1, color=colors[i], label=f"deputy {i}")
        ax.scatter(*positions[0, i], marker="o", s=15, color=colors[i])
    equal_3d(ax, np.concatenate([positions.reshape(-1, 3), points]))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(fontsize=7, loc="upper left")
    chart = figure.add_subplot(1, 2, 2)
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    elevation = np.degrees(np.arcsin(np.clip(points[:, 2] / np.linalg.norm(points, axis=1), -1, 1)))
    never = first < 0
    chart.scatter(azimuth[never], elevation[never], s=30, c="0.75", label="never seen")
    for i in range(M):
        mine = first == i
        chart.scatter(azimuth[mine], elevation[mine], s=30, color=colors[i], label=f"deputy {i} ({mine.sum()})")
    chart.set_xlabel("azimuth (deg)")
    chart.set_ylabel("elevation (deg)")
    chart.set_xlim(-185, 185)
    chart.set_ylim(-95, 95)
    chart.set_title("the chief's points, by the deputy that saw them first", fontsize=9)
    chart.legend(fontsize=7, loc="lower left")
    figure.suptitle(title, fontsize=10)
    figure.subplots_adjust(wspace=0.3)
    return figure


def _plain(metrics: Mapping[str, torch.Tensor]) -> dict:
    return {k: v.tolist() for k, v in metrics.items()}


def evaluate_team_runs(root: str | Path, episodes: int = 100, seed: int = EVALUATION_SEED,
                       rta_modes: Sequence[str] = RTA_SETTINGS, in_training_env: bool = False,
                       max_steps: int | None = None, figures: bool = True, progress: str | bool = "auto",
                       progress_every: float = 30, bootstrap_reps: int = 2000, discrete_dt: float | None = None) -> dict:
    """Evaluate every team run under ``root`` (module doc); returns ``{"folder", "rows", "table"}``."""
    rta_modes = list(rta_modes)
    bad = [m for m in rta_modes if m not in RTA_SETTINGS]
    if bad or not rta_modes:
        raise EvaluationError(f"rta_modes must be a non-empty list of {list(RTA_SETTINGS)}, got {rta_modes!r}")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise EvaluationError(f"episodes must be an integer >= 1, got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise EvaluationError(f"seed must be an integer >= 0, got {seed!r}")
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1):
        raise EvaluationError(f"max_steps must be null or an integer >= 1, got {max_steps!r}")
    if discrete_dt is not None and (isinstance(discrete_dt, bool) or not isinstance(discrete_dt, (int, float))
                                    or not 0 < discrete_dt < math.inf):
        raise EvaluationError(f"discrete_dt must be null or a positive, finite number of seconds, got {discrete_dt!r}")
    root = Path(root)
    team_runs = find_team_runs(root)
    # every checkpoint is read before any work; a refused one is one line, and the others go on
    teams, refused = read_each(team_runs, lambda run: (*load_team_policy(run), load_team_checkpoint(run)), log)
    folder = (root if len(team_runs) > 1 or root != team_runs[0] else team_runs[0]) / FOLDER
    log.info("evaluating %d team run(s), settings %s, %d episodes each, into %s and <run>/%s", len(teams),
             ", ".join(rta_modes), episodes, runs.shown(folder), FOLDER)
    bar = Progress(len(teams) * len(rta_modes), f"evaluate teams, {episodes} episodes", unit="evaluation",
                   setting=progress, every=progress_every, logger=log)
    rows = []
    for run, (policy, keywords, checkpoint) in teams:
        per_setting = {}
        for setting in rta_modes:
            env = evaluation_env(keywords, setting, episodes, seed, in_training_env, max_steps, discrete_dt)
            metrics, recorded = run_team_episodes(policy, env, record=1 if figures else 0)
            summary = summarize({k: v if v.dim() == 1 else v.mean(-1) for k, v in metrics.items()})
            per_setting[setting] = {"summary": summary, "episodes": _plain(metrics)}
            row = {"run": runs.shown(run), "num_deputies": keywords["num_deputies"], "obs": keywords["obs"],
                   "algorithm": checkpoint["algorithm"], "policy": checkpoint["policy"],
                   "seed": checkpoint["config"].get("seed"), "finished": bool(checkpoint["finished"]), "rta": setting,
                   **run_scores({k: np.asarray(v).mean(-1) if np.ndim(v) == 2 else v
                                 for k, v in per_setting[setting]["episodes"].items()})}
            rows.append(row)
            if figures and recorded:
                from inspection.plots import save

                title = f"{runs.shown(run)}: M = {keywords['num_deputies']}, RTA {setting}"
                save(trajectory_figure(recorded[0], title), run / FOLDER / f"trajectories_{setting}")
            bar.update(1, run=run.name, rta=setting, n_p=round(row["num_inspected"], 1))
        evaluated = {"episodes": episodes, "seed": seed, "env": "training" if in_training_env else "paper",
                     "discrete_dt": discrete_dt, "settings": per_setting}
        atomic_text(run / FOLDER / "metrics.json", json.dumps(evaluated, indent=1, default=float) + "\n")
    bar.close()
    table = team_table(rows, reps=bootstrap_reps)
    where = "runs' own envs" if in_training_env else "paper env (crash 10 m, bounds 1000 m)"
    if discrete_dt is not None:
        where += f", the filter's discrete-time rows over {discrete_dt:g} s"
    header = (f"# Teams: Table 3's columns\n\n{episodes} deterministic episodes per run and setting from env seed "
              f"{seed}, in the {where}; "
              "each cell: the interquartile mean over runs of the runs' numbers (means; the minimum for the pair "
              "distance; counts for crashes and collisions) and its 95 % stratified-bootstrap interval.\n\n")
    refusals = "".join(f"\n- {reason}" for reason in refused)
    atomic_text(folder / "team_table.md", header + table + (f"\nRefused, not evaluated:\n{refusals}\n" if refused else ""))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    atomic_text(folder / "team_runs.csv", buffer.getvalue())
    return {"folder": folder, "rows": rows, "table": table}


team_schema.register()
runs.register_resolvers()


@hydra.main(version_base="1.3", config_path="../conf", config_name="team_evaluate")
@one_line_errors
def main(cfg: DictConfig) -> None:
    with discarded_on_failure():
        cfg = schema.checked(cfg, team_schema.TeamEvaluateConfig)
        torch.set_num_threads(int(cfg.num_threads))
        result = evaluate_team_runs(
            cfg.run, episodes=cfg.episodes, seed=cfg.seed, rta_modes=OmegaConf.to_container(cfg.rta_modes),
            in_training_env=bool(cfg.in_training_env), max_steps=cfg.max_steps, figures=bool(cfg.figures),
            progress=cfg.progress, progress_every=cfg.progress_every, discrete_dt=cfg.discrete_dt)
    print(result["table"])
    print(f"wrote {runs.shown(result['folder'])} (team_table.md, team_runs.csv) and */{FOLDER}/ per run")


if __name__ == "__main__":
    cli(main)
