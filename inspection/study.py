"""The learning study's part of the reproduction report (``scale.ways``): ``data["study"]``, figures, markdown.

What it reports: docs/reproduce.md#the-learning-study.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from inspection import plots
from inspection.results import stamp
from inspection.report import band_over_seeds, interval, iqm_with_interval, metric_bands, read_curves, read_episodes, \
    write_learning_tensorboard

# the evaluation's per-episode metrics the study reports (interventions: rta_intervention_rate × length)
METRICS = (("return", "return"), ("delta_v", "ΔV (m/s)"), ("success", "success"),
           ("interventions", "interventions / ep"), ("violations", "violations / ep"))
SUCCESS_TAG, VIOLATING_TAG = "episode/success", "train/violating_steps"  # inspection.trainer's scalars
SUCCESS_LEVEL = 0.9
CURVES = (("episode/return", "return"), (SUCCESS_TAG, "success"), (VIOLATING_TAG, "violating steps per iteration"))
RUN_NAME = re.compile(r"obs-(?P<obs>\w+?)_way-(?P<way>\w+?)_seed-(?P<seed>\d+)")


def filter_in_training(way: str) -> str:
    """The filter a way trains with (inspection.schema: ``lagrangian`` without it, the others with it)."""
    return "off" if way == "lagrangian" else "on"


def learner_and_way(way: str) -> tuple[str, str]:
    """A study way (``layer``, ``sac_layer``, ...) as (``learn.learner``, ``learn``)."""
    learner, _, learn = way.rpartition("_")
    return learner or "ppo", learn


def episode_scores(episodes: Sequence[Mapping], rta: str) -> dict[str, float] | None:
    """One run's means of :data:`METRICS` over its evaluation episodes with the filter ``rta`` (None: none); a
    metric the episodes lack (``violations`` without the env's costs) is NaN."""
    rows = [e for e in episodes if e["rta"] == rta]
    if not rows:
        return None
    value = {key: np.array([e.get(key, np.nan) for e in rows], dtype=np.float64) for key, _ in METRICS}
    value["interventions"] = np.array([e["rta_intervention_rate"] * e["length"] for e in rows])
    return {key: float(v.mean()) for key, v in value.items()}


def steps_to_success(curve: tuple[np.ndarray, np.ndarray] | None, level: float = SUCCESS_LEVEL) -> float | None:
    """The first env step at which the logged success reached ``level``, compared as float32 (the events' dtype: a
    logged 0.9 reaches 0.9); None when it never did or nothing was logged."""
    if curve is None:
        return None
    steps, values = curve
    reached = np.flatnonzero(values >= np.float32(level))
    return float(steps[reached[0]]) if reached.size else None


def study_data(root: Path, ways: Sequence[str], reps: int) -> dict:
    """The study's numbers from ``<root>/train/obs-<obs>_way-<way>_seed-<seed>``; also writes the figure and the
    TensorBoard runs."""
    runs: dict[tuple[str, str], list[Path]] = {}
    for folder in sorted((root / "train").glob("obs-*_way-*_seed-*")):
        match = RUN_NAME.fullmatch(folder.name)
        if match and match["way"] in ways and (folder / "evaluation" / "episodes.csv").is_file():
            runs.setdefault((match["obs"], match["way"]), []).append(folder)
    cells, training, bands, curves_by = [], [], {}, {}
    observations = [o for o in ("none", "all") if any(obs == o for obs, _ in runs)]
    for obs in observations:
        for rta in ("off", "on"):
            for way in ways:
                scores = [s for run in runs.get((obs, way), []) if (s := episode_scores(read_episodes(run), rta))]
                if scores:
                    cells.append({"obs": obs, "way": way, "train_filter": filter_in_training(way), "test_filter": rta,
                                  **_estimates({key: [s[key] for s in scores] for key, _ in METRICS}, reps)})
        for way in ways:
            folders = runs.get((obs, way), [])
            if not folders:
                continue
            curves = [read_curves(run, [tag for tag, _ in CURVES]) for run in folders]
            reached = [s for c in curves if (s := steps_to_success(c.get(SUCCESS_TAG))) is not None]
            violating = [float(c[VIOLATING_TAG][1].sum()) for c in curves if VIOLATING_TAG in c]
            training.append({"obs": obs, "way": way, "runs": len(folders), "reached": len(reached),
                             **_estimates({"steps_to_success": reached, "violating_steps": violating}, reps)})
            curves_by[obs, way] = {tag: band for tag, _ in CURVES
                                   if (band := band_over_seeds([c[tag] for c in curves if tag in c]))}
            bands[f"{obs}_way-{way}"] = metric_bands(folders)
    figures = root / "figures"
    if curves_by:
        plots.save(learning_by_way(curves_by), figures / "learning_by_way")
        write_learning_tensorboard(root / "tensorboard", bands)
    return {"ways": list(ways), "level": SUCCESS_LEVEL, "cells": cells, "training": training,
            "figure": "figures/learning_by_way.png" if curves_by else None, "stamp": stamp()}


def _estimates(values: Mapping[str, Sequence[float]], reps: int) -> dict:
    """Per key: the runs' values' IQM and its 95 % stratified-bootstrap interval (None without values), and n."""
    out = {}
    for key, each in values.items():
        each = [v for v in each if np.isfinite(v)]
        if not each:
            out[key] = None
            continue
        iqm, low, high = iqm_with_interval(np.array(each)[:, None], reps=reps)[:, 0]
        out[key] = {"iqm": float(iqm), "low": float(low), "high": float(high), "n": len(each)}
    return out


def learning_by_way(curves: Mapping[tuple[str, str], Mapping[str, Mapping[str, np.ndarray]]]) -> Figure:
    """curves[obs, way][tag] (bands over seeds) -> a row per obs, a panel per tag, a line per way."""
    observations = list(dict.fromkeys(obs for obs, _ in curves))
    ways = list(dict.fromkeys(way for _, way in curves))  # a way's colour is the same in every panel
    figure = Figure(figsize=(4.2 * len(CURVES), 3.2 * len(observations)))
    axes = np.atleast_2d(figure.subplots(len(observations), len(CURVES)))
    for row, obs in zip(axes, observations):
        for ax, (tag, label) in zip(row, CURVES):
            for (o, way), per_tag in curves.items():
                band = per_tag.get(tag)
                if o != obs or not band:
                    continue
                color = f"C{ways.index(way)}"
                ax.plot(band["step"], band["mean"], lw=1.5, color=color, label=f"{way} ({int(band['runs'])} runs)")
                ax.fill_between(band["step"], band["low"], band["high"], color=color, alpha=0.2, lw=0)
            # e.g. a filtered way whose 1223-step episodes outlast a short budget
            missing = [way for (o, way), per_tag in curves.items() if o == obs and not per_tag.get(tag)]
            if tag == SUCCESS_TAG:
                ax.axhline(SUCCESS_LEVEL, color="k", lw=0.8, ls=":")
            ax.set_title(f"obs {obs}: {label}" + (f"\nno training episode ended: {', '.join(missing)}" if missing else ""),
                         fontsize=9)
            ax.set_xlabel("env steps")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    figure.suptitle("training by way to learn with the filter: mean over seeds, 95 % bootstrap band of the mean")
    figure.tight_layout()
    return figure


def study_markdown(root: Path, study: Mapping) -> list[str]:
    """The report's section of the study (``study``: :func:`study_data`'s)."""
    level = f"{100 * study['level']:.0f} %"
    lines = ["## The learning study: ways to learn with the filter", "",
             f"Ways {', '.join(study['ways'])} (conf/learn; `<learner>_<way>`: `learn.learner=<learner> learn=<way>`): "
             "`lagrangian` trained without the filter, the others with it, "
             "every run with the env's costs on; each evaluated with the filter off and on at test time in the paper's "
             "env. Per run the mean over its episodes; over the seeds the IQM and a 95 % stratified-bootstrap interval "
             "(rliable). Violations: steps ending in a state that breaks one of the six constraints (h < 0, the env's "
             "cost > 0); interventions: steps at which the filter changed the action.", "",
             "| obs | way | trained with filter | filter at test | runs | " + " | ".join(l for _, l in METRICS) + " |",
             "|---|---|---|---|---|" + "---|" * len(METRICS)]
    for c in study["cells"]:
        runs = next(s["n"] for key, _ in METRICS if (s := c[key]) is not None)
        lines.append(f"| {c['obs']} | {c['way']} | {c['train_filter']} | {c['test_filter']} | {runs} | "
                     + " | ".join(interval(c[key], key == "success") for key, _ in METRICS) + " |")
    lines += ["", f"Training: the first env step at which the mean success of the training episodes ended in an "
              f"iteration (`{SUCCESS_TAG}`) reached {level} (IQM over the runs that reached it; the others: not "
              f"reached within the budget), and the steps at which a row was violated during training "
              f"(`{VIOLATING_TAG}` summed over the run).", "",
              f"| obs | way | runs | reached {level} success | steps to {level} success | violating steps in training |",
              "|---|---|---|---|---|---|"]
    for t in study["training"]:
        steps = "not reached" if t["steps_to_success"] is None else interval(t["steps_to_success"])
        lines.append(f"| {t['obs']} | {t['way']} | {t['runs']} | {t['reached']} of {t['runs']} | {steps} | "
                     f"{interval(t['violating_steps'])} |")
    if study["figure"]:
        lines += ["", f"Learning curves by way (also in TensorBoard: `tensorboard --logdir "
                      f"{os.path.relpath(root / 'tensorboard', Path.cwd())}`, runs `obs-<obs>_way-<way>`).", "",
                  f"![learning by way]({study['figure']})"]
    return lines + ["", "```json", json.dumps(study["stamp"], indent=1), "```"]
