"""The reproduction's report: ``<root>/report.md``, ``report.json``, ``figures/``, TensorBoard in ``tensorboard/``.

Recomputed from ``<run>/evaluation/episodes.csv``, training events and the lab's ``summary.json``; intervals of
:data:`BOOTSTRAP_REPS` resamples, fixed seed. Why: docs/reproduce.md#the-report.
"""

from __future__ import annotations

import csv
import json
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import yaml
from matplotlib.figure import Figure

from inspection import plots
from inspection.results import stamp
from inspection.runs import atomic_text, composed_group
from inspection.selection import METRICS as RUN_METRICS
from inspection.selection import SELECTED, TABLE3_HEADER, row_metrics, selected_names, table3_row, task_header, \
    task_row

METRICS = (("reward", "reward"), ("num_inspected", "n_p"), ("delta_v", "ΔV (m/s)"), ("success", "success"))
# another task's across-seed columns (docs/tasks.md): its own return, W where its points are weighted, steps,
# interventions and violations (:func:`inspection.selection.row_metrics`)
TASK_METRICS = (("return", "return"), ("num_inspected", "n_p"), ("inspected_weight", "W"), ("delta_v", "ΔV (m/s)"),
                ("success", "success"), ("length", "steps"), ("rta_intervention_rate", "RTA intervention rate"),
                ("violations", "violations"))


def report_metrics(episode: Mapping) -> tuple[tuple[str, str], ...]:
    """A run's across-seed columns: :data:`METRICS` for the paper task, else its :data:`TASK_METRICS`."""
    return METRICS if row_metrics(episode) is RUN_METRICS else tuple(m for m in TASK_METRICS if m[0] in episode)
BOOTSTRAP_REPS = 10000
BOOTSTRAP_SEED = 0
CURVE_POINTS = 100
LAB_COLUMNS = (("points_inspected", "points"), ("delta_v", "ΔV (m/s)"), ("min_distance_m", "min ‖p‖ (m)"),
               ("rta_interventions", "RTA interventions"), ("lab_rta_interventions", "lab-RTA interventions"),
               ("thrust_total_variation", "thrust total variation"), ("tracking_error_lab_cm", "tracking error (lab cm)"))


# -------------------------------------------------------------------- reading
def read_episodes(run: Path) -> list[dict]:
    """``<run>/evaluation/episodes.csv`` as rows of floats (``rta`` kept as text)."""
    with open(run / "evaluation" / "episodes.csv", newline="") as file:
        return [{k: (v if k == "rta" else float(v)) for k, v in row.items()} for row in csv.DictReader(file)]


def run_means(runs: Mapping[str, Sequence[dict]], rta: str, metrics=METRICS) -> dict[str, dict[str, float]]:
    """Per run: each of ``metrics``' mean over its episodes with RTA ``rta``."""
    out = {}
    for name, episodes in runs.items():
        rows = [e for e in episodes if e["rta"] == rta]
        if rows:
            out[name] = {key: float(np.mean([e[key] for e in rows])) for key, _ in metrics}
    return out


def iqm_with_interval(scores: np.ndarray, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> np.ndarray:
    """Scores [runs, metrics] -> [3, metrics] (IQM, low, high): 95 % stratified-bootstrap interval."""
    import logging
    import warnings

    from rliable import library as rly
    from rliable import metrics as rly_metrics

    scores = np.asarray(scores, dtype=np.float64)
    scores = scores.reshape(len(scores), -1)

    def per_column(sample: np.ndarray) -> np.ndarray:
        return np.array([rly_metrics.aggregate_iqm(sample[:, j]) for j in range(sample.shape[1])])

    absl = logging.getLogger("absl")
    level = absl.level
    absl.setLevel(logging.WARNING)  # rliable logs a line per call
    try:
        with warnings.catch_warnings():  # arch deprecating the random_state rliable hands it
            warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
            point, interval = rly.get_interval_estimates({"x": scores}, per_column, reps=reps,
                                                         random_state=np.random.RandomState(seed))
    finally:
        absl.setLevel(level)
    return np.stack([point["x"], interval["x"][0], interval["x"][1]])


def read_curves(run: Path, tags: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The training scalars ``tags`` of a run folder: tag -> (steps, values)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    scalars: dict[str, list] = {}  # tag -> its events of every file, in the files' order
    for events in sorted(run.glob("events.out.tfevents.*")):
        if ".evaluation" in events.name:  # an evaluation's file (.evaluation, .evaluation-closed_loop, ...)
            continue
        accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
        accumulator.Reload()
        for tag in tags:
            if tag in accumulator.Tags()["scalars"]:
                scalars.setdefault(tag, []).extend(accumulator.Scalars(tag))
    curves = {}
    for tag, points in scalars.items():  # a resumed run's events: later files win at equal steps
        steps = np.array([p.step for p in points], dtype=np.float64)
        values = np.array([p.value for p in points], dtype=np.float64)
        order = np.argsort(steps, kind="stable")
        steps, values = steps[order], values[order]
        last = np.r_[steps[1:] != steps[:-1], True]
        curves[tag] = (steps[last], values[last])
    return curves


def band_over_seeds(curves: Sequence[tuple[np.ndarray, np.ndarray]], points: int = CURVE_POINTS,
                    reps: int = 2000, seed: int = BOOTSTRAP_SEED) -> dict[str, np.ndarray]:
    """Runs' curves on a common step grid: ``step``, ``mean``, ``low``/``high`` (95 % bootstrap)."""
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return {}
    start = max(float(s[0]) for s, _ in curves)
    end = min(float(s[-1]) for s, _ in curves)
    grid = np.linspace(start, end, points) if end > start else np.array([end])
    values = np.stack([np.interp(grid, s, v) for s, v in curves])  # [runs, points]
    rng = np.random.default_rng(seed)
    resampled = values[rng.integers(0, len(values), size=(reps, len(values)))].mean(axis=1)  # [reps, points]
    return {"step": grid, "mean": values.mean(axis=0), "low": np.percentile(resampled, 2.5, axis=0),
            "high": np.percentile(resampled, 97.5, axis=0), "runs": np.array(len(values))}


def metric_bands(runs: Sequence[Path]) -> dict[str, dict[str, np.ndarray]]:
    """:func:`band_over_seeds` of each logged metric of :data:`METRICS`."""
    per_run = [read_curves(run, [f"episode/{key}" for key, _ in METRICS]) for run in runs]
    return {key: band for key, _ in METRICS
            if (band := band_over_seeds([c[f"episode/{key}"] for c in per_run if f"episode/{key}" in c]))}


# -------------------------------------------------------------------- figures
def learning_figure(bands: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]], prefix: str = "obs ",
                    title: str = "training episodes: mean over seeds, 95 % bootstrap band of the mean") -> Figure:
    """bands[variant][metric] -> figure of mean and band vs env steps."""
    figure = Figure(figsize=(12, 7.5))
    axes = figure.subplots(2, 2).ravel()
    for ax, (key, label) in zip(axes, METRICS):
        for variant, per_metric in bands.items():
            band = per_metric.get(key)
            if not band:
                continue
            line, = ax.plot(band["step"], band["mean"], lw=1.5, label=f"{prefix}{variant} ({int(band['runs'])} runs)")
            ax.fill_between(band["step"], band["low"], band["high"], color=line.get_color(), alpha=0.25, lw=0)
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def interval_figure(stats: Mapping[str, Mapping[str, Mapping[str, float]]], metrics=METRICS) -> Figure:
    """stats[row label][metric] -> figure of IQM with interval."""
    labels = list(stats)
    figure = Figure(figsize=(3.3 * len(metrics), 0.55 * len(labels) + 1.6))
    axes = figure.subplots(1, len(metrics))
    for ax, (key, label) in zip(np.atleast_1d(axes), metrics):
        for i, row in enumerate(labels):
            s = stats[row][key]
            ax.plot([s["low"], s["high"]], [i, i], lw=6, alpha=0.5, solid_capstyle="butt")
            ax.plot([s["iqm"]], [i], "k|", ms=14)
        ax.set_yticks(range(len(labels)), labels if ax is np.atleast_1d(axes)[0] else [""] * len(labels), fontsize=8)
        ax.set_title(f"IQM {label}", fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    figure.tight_layout()
    return figure


def write_learning_tensorboard(folder: Path, bands: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]]) -> None:
    """One TensorBoard run per variant, ``learning/<metric>/{mean, low, high}`` per env step,
    and a margin chart per metric."""
    from torch.utils.tensorboard import SummaryWriter

    layout = {"reproduction: learning curves (mean over seeds, 95 % bootstrap band)": {
        label: ["Margin", [f"learning/{key}/mean", f"learning/{key}/low", f"learning/{key}/high"]]
        for key, label in METRICS}}
    for variant, per_metric in bands.items():
        run = folder / f"obs-{variant}"
        for old in run.glob("events.out.tfevents.*"):
            old.unlink()
        writer = SummaryWriter(str(run))
        for key, band in per_metric.items():
            for i, step in enumerate(band["step"]):
                for part in ("mean", "low", "high"):
                    writer.add_scalar(f"learning/{key}/{part}", float(band[part][i]), int(round(step)))
        writer.add_custom_scalars(layout)
        writer.close()


# -------------------------------------------------------------------- tables
def _number(value: float) -> str:
    return f"{value:.3g}"


def interval(s: Mapping[str, float] | None, percent: bool = False) -> str:
    """An IQM and its interval ``s`` (``iqm``, ``low``, ``high``) as ``iqm [low, high]`` (3 significant digits;
    ``percent``: a rate in whole %); ``–`` for None."""
    if s is None:
        return "–"
    if percent:
        return f"{100 * s['iqm']:.0f} % [{100 * s['low']:.0f}, {100 * s['high']:.0f}]"
    return f"{_number(s['iqm'])} [{_number(s['low'])}, {_number(s['high'])}]"


def evaluation_setting(metrics: Mapping) -> str:
    """What a run was evaluated in, in words, from ``evaluation/metrics.json``: env (the paper's if
    ``conf/env/paper.yaml``'s keywords, episode length aside), lab noise, seed, RTA modes."""
    env, noise = metrics.get("env_eval") or {}, metrics.get("lab_noise_eval")
    paper = composed_group("env", "paper")
    # a keyword it lacks is InspectionEnv's default, which is the paper's
    is_paper = noise is None and all(env.get(k, v) == v for k, v in paper.items() if k != "max_steps")
    parts = []
    for key, text in (("crash_radius", "crash radius {:g} m"), ("max_distance", "bounds {:g} m"),
                      ("max_steps", "{}-step episodes")):
        if env.get(key) is not None:
            parts.append(text.format(env[key]))
    if "illumination" in env:
        parts.append(f"illumination {'on' if env['illumination'] else 'off'}")
    if "reward" in env:
        reward = env["reward"]
        parts.append("the paper's reward formula" if reward == "paper" else
                     f"the {reward} reward" if isinstance(reward, str) else f"the reward terms {reward}")
    parts.append("no lab noise" if noise is None else
                 f"lab noise {str(noise.get('_target_', '?')).rsplit('.', 1)[-1]}" if isinstance(noise, Mapping)
                 else f"lab noise {noise!r}")
    modes = " and ".join(metrics.get("results", {})) or "?"
    where = "the paper's env" if is_paper else "an env other than the paper's"
    return f"{where} ({', '.join(parts)}) from seed {metrics.get('seed_eval', '?')}, RTA {modes}"


def _stage_times(root: Path) -> dict[str, float]:
    times = {}
    for stage in ("train", "evaluate", "lab", "report"):
        try:
            stamp = json.loads((root / "stages" / f"{stage}.json").read_text())
            times[stage] = float(stamp.get("total_wall_s", stamp.get("wall_s", float("nan"))))
        except (OSError, ValueError):
            pass
    return times


def write_report(root: str | Path, cfg: Mapping | None = None, bootstrap_reps: int = BOOTSTRAP_REPS,
                 study=None) -> Path:
    """Write ``<root>/report.md`` (+ ``report.json``, figures, TensorBoard); returns its path. ``cfg``: the
    reproduction's config; ``study``: :mod:`inspection.study`, its section replacing Table 3 with ``scale.ways``."""
    root = Path(root)
    data: dict = {"root": str(root), "written": time.strftime("%Y-%m-%d %H:%M:%S"), "stage_wall_s": _stage_times(root),
                  "bootstrap_reps": bootstrap_reps}
    if cfg is not None:
        scale = cfg["scale"]
        data["scale"] = {"name": scale["name"], "seeds": cfg["seeds"], "ppo": scale["train"]["ppo"],
                         "env": scale["train"]["env"], "total_steps": scale["train"]["total_steps"]}
        task = composed_group("env", scale["train"]["env"]).get("task", "inspection")
        if task != "inspection":  # the paper task's report.json keeps its keys
            data["scale"].update(task=task, rta_on_refused=None)
    if study is not None and cfg is not None and cfg["scale"].get("ways"):  # the study's runs, in their own section
        data["study"] = study.study_data(root, cfg["scale"]["ways"], bootstrap_reps)
    elif cfg is None or cfg["observations"]:
        _single_deputy(root, data)
    if cfg is not None and cfg["scale"]["teams"]["sizes"]:
        table = root / "teams" / "team_evaluation" / "team_table.md"
        data["teams"] = {**cfg["scale"]["teams"], "table": table.read_text() if table.is_file() else None,
                         "stamp": stamp()}
    atomic_text(root / "report.json", json.dumps(data, indent=2) + "\n")
    atomic_text(root / "report.md", _markdown(root, data, study))
    return root / "report.md"


def _single_deputy(root: Path, data: dict) -> None:
    evaluation = root / "train" / "evaluation"
    selected_file = evaluation / "selected.yaml"
    if not selected_file.is_file():
        raise FileNotFoundError(f"{selected_file} is missing: run the evaluate stage first (stages=[evaluate,report])")
    selected = yaml.safe_load(selected_file.read_text())
    runs = sorted(p.parent.parent for p in (root / "train").glob("*/evaluation/episodes.csv"))
    info = {run.name: json.loads((run / "evaluation" / "metrics.json").read_text()) for run in runs}
    episodes = {run.name: read_episodes(run) for run in runs}
    figures = root / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    variants = [v for v in ("none", "all") if any(i["obs"] == v for i in info.values())] + \
        sorted({i["obs"] for i in info.values()} - {"none", "all"})  # another task's: weighted_all, ...
    settings: dict[str, list[str]] = {}  # what the runs were evaluated in -> the runs
    for name, metrics in info.items():
        settings.setdefault(evaluation_setting(metrics), []).append(name)
    data["evaluation"] = [{"setting": setting, "runs": names} for setting, names in settings.items()]
    data["unfinished"] = sorted(name for name, metrics in info.items() if not metrics.get("finished", True))

    # ---- Table 3: the selected NNCs
    table3 = []
    for name in selected_names({k: v for k, v in selected.items() if isinstance(v, Mapping)}):
        run = Path(selected[name]["run"]).name
        for rta in ("off", "on"):
            rows = [e for e in episodes[run] if e["rta"] == rta]
            if not rows:
                continue
            columns = row_metrics(rows[0])
            if columns is RUN_METRICS:  # the paper task's: its Table 3's four NNCs, its four columns
                if name not in SELECTED:
                    continue
                columns = METRICS
            table3.append({"nnc": name.replace("_", " "), "run": run, "rta": rta, "episodes": len(rows),
                           **{key: float(np.mean([e[key] for e in rows])) for key, _ in columns},
                           **{f"{key}_std": float(np.std([e[key] for e in rows])) for key, _ in columns},
                           **({} if columns is METRICS else {"columns": [list(c) for c in columns]})})
    data["table3"] = table3

    # ---- across seeds: IQM and intervals
    stats, columns = {}, METRICS
    for variant in variants:
        for rta in ("off", "on"):
            chosen = {n: e for n, e in episodes.items() if info[n]["obs"] == variant}
            columns = report_metrics(next(iter(chosen.values()))[0])
            means = run_means(chosen, rta, columns)
            if not means:
                continue
            label = f"obs {variant}, RTA {rta}"
            stats[label] = {"runs": len(means), "variant": variant, "rta": rta,
                            **({} if columns is METRICS else {"columns": [list(c) for c in columns]})}
            scores = np.array([[m[key] for key, _ in columns] for m in means.values()])  # [runs, metrics]
            estimates = iqm_with_interval(scores, reps=data["bootstrap_reps"])
            for j, (key, _) in enumerate(columns):
                stats[label][key] = {"iqm": float(estimates[0, j]), "low": float(estimates[1, j]),
                                     "high": float(estimates[2, j]), "mean": float(scores[:, j].mean())}
    data["across_seeds"] = stats
    if stats:
        plots.save(interval_figure(stats, columns), figures / "iqm_intervals")  # one task per reproduction

    # ---- learning curves
    bands = {variant: metric_bands([root / "train" / name for name in info if info[name]["obs"] == variant])
             for variant in variants}
    if any(bands.values()):
        plots.save(learning_figure(bands), figures / "learning_curves")
        write_learning_tensorboard(root / "tensorboard", bands)
    data["learning_curves"] = {v: {k: {p: np.asarray(b[p]).tolist() for p in ("step", "mean", "low", "high")}
                                   for k, b in per.items()} for v, per in bands.items()}

    # ---- the lab
    lab_rows = []
    for summary_file in sorted((root / "lab").glob("experiment-*/summary.json")):
        summaries = json.loads(summary_file.read_text())
        for loop, summary in summaries.items():
            if not isinstance(summary, dict) or "experiment" not in summary:
                continue
            figure_files = [summary_file.parent / loop / f for f in summary.get("figures", []) if f.endswith(".png")]
            lab_rows.append({"experiment": summary["experiment"], "loop": loop,
                             "controller": (summary.get("policy") or summary.get("controller") or "?").replace("_", " "),
                             **{key: summary.get(key) for key, _ in LAB_COLUMNS},
                             "without_rta": summary.get("without_rta"),
                             "figures": [os.path.relpath(f, root) for f in figure_files]})
    data["lab"] = lab_rows


def _markdown(root: Path, data: dict, study=None) -> str:
    scale, teams = data.get("scale", {}), data.get("teams")
    lines = [f"# Reproduction: scale {scale.get('name', '?')}", ""]
    if scale:
        per = "observation variant" if "table3" in data else "observation variant and way" if "study" in data else "team size"
        lines += [f"`python -m inspection.reproduce scale={scale['name']}`: {scale['seeds']} seeds per {per}, the "
                  f"{scale['ppo']} preset trained in the {scale['env']} env for {scale['total_steps']} steps each.", ""]
    if "task" in scale:
        lines += [f"Task {scale['task']} (docs/tasks.md): Table 3 has its own columns (W beside n_p where the points "
                  "are weighted, steps, violations of the safety constraints, the task's return, which also selects); "
                  "the lab is skipped (it flies the paper task's NNCs).", ""]
    evaluated = data.get("evaluation", [])
    if len(evaluated) == 1:
        lines += [f"Every run evaluated in {evaluated[0]['setting']} (each run's `evaluation/metrics.json`).", ""]
    elif evaluated:
        lines += ["The runs were not all evaluated in the same settings (each run's `evaluation/metrics.json`):", ""]
        lines += [f"- {e['setting']}: {', '.join(e['runs'])}" for e in evaluated] + [""]
    if data.get("unfinished"):
        lines += [f"Unfinished runs (never selected; counted in the statistics across seeds): "
                  f"{', '.join(data['unfinished'])}.", ""]
    times = data["stage_wall_s"]
    if times:
        lines += ["Wall time per stage: " + ", ".join(f"{stage} {seconds / 60:.1f} min" for stage, seconds in times.items()), ""]
    if "table3" in data:
        lines += _single_markdown(root, data)
    if "study" in data:
        lines += study.study_markdown(root, data["study"])
    if teams:
        table = teams["table"] or "(no evaluation yet: stages=[evaluate,report])\n"
        lines += ([""] if lines[-1] else []) + [
            f"## Teams of {teams['sizes']} deputies", "",
            f"Obs {teams['obs']}, trained as the scale says (its budget in team steps) into `teams/`; evaluated with "
            f"the team filter {' | '.join(teams['rta_settings'])} (`teams/team_evaluation/team_table.md`).", "",
            table.split("\n", 2)[2] if table.startswith("# ") else table,
            "```json", json.dumps(teams["stamp"], indent=1), "```"]
    return "\n".join(lines) + "\n"


def _single_markdown(root: Path, data: dict) -> list[str]:
    stats, table3, lab_rows = data["across_seeds"], data["table3"], data["lab"]
    paper = [row for row in table3 if "columns" not in row]
    if paper or not table3:
        lines = ["## Table 3: the selected NNCs beside the paper's", "",
                 "Mean ± std over the evaluation episodes (best: highest mean reward of its variant, RTA off; baseline: "
                 "the median run). The paper's columns are its Table 3 (\"NNC expected performance\"; it does not say "
                 "whether the RTA was on), beside our RTA-off rows.", "", *TABLE3_HEADER]
    else:  # another task's (docs/tasks.md): the paper has no numbers for it
        lines = ["## Table 3: the selected NNCs", "", "Mean ± std over the evaluation episodes (best: highest mean "
                 "return of its variant, RTA off; baseline: the median run)."]
    lines += [table3_row(row["nnc"], row["run"], row) for row in paper]
    for columns in dict.fromkeys(tuple(map(tuple, row["columns"])) for row in table3 if "columns" in row):
        lines += ["", *task_header(columns)] + [
            task_row(row["nnc"], row["run"], row, columns)
            for row in table3 if tuple(map(tuple, row.get("columns", ()))) == columns]

    lines += ["", "## Across seeds: interquartile mean and 95 % interval", "",
              "Each run's mean over its episodes; over the runs of a variant the IQM and a 95 % stratified-bootstrap "
              "interval (rliable). The paper reports only its selected NNCs (rows above).", ""]
    columns = [tuple(c) for c in next(iter(stats.values()), {}).get("columns", METRICS)]  # one task per reproduction
    lines += ["| variant | RTA | runs | " + " | ".join(label for _, label in columns) + " |",
              "|---|---|---|" + "---|" * len(columns)]
    for label, s in stats.items():
        lines.append(f"| obs {s['variant']} | {s['rta']} | {s['runs']} | " + " | ".join(
            interval(s[key], key == "success") for key, _ in columns) + " |")
    if stats:
        lines += ["", "![IQM and intervals](figures/iqm_intervals.png)"]
    if data["learning_curves"]:
        lines += ["", "## Learning curves", "",
                  "Training episodes that ended in each iteration (mean over seeds, 95 % bootstrap band of the mean); "
                  f"also in TensorBoard: `tensorboard --logdir {os.path.relpath(root / 'tensorboard', Path.cwd())}` "
                  "(CUSTOM SCALARS, margin charts).", "", "![learning curves](figures/learning_curves.png)"]
    boxplots = root / "train" / "evaluation" / "boxplots.png"
    if boxplots.is_file():
        lines += ["", "Per-run values across seeds (RTA off):", "", f"![box plots]({os.path.relpath(boxplots, root)})"]

    if lab_rows:
        lines += ["", "## The lab: the paper's nine runs", "",
                  "Flown with this reproduction's NNCs (`policies/` of this folder); space units unless marked.", "",
                  "| exp | loop | controller | " + " | ".join(label for _, label in LAB_COLUMNS) + " | figures |",
                  "|---|---|---|" + "---|" * (len(LAB_COLUMNS) + 1)]
        for row in lab_rows:
            values = [row[key] for key, _ in LAB_COLUMNS]
            cells = ["" if v is None else f"{v}" if isinstance(v, int) else _number(v) for v in values]
            links = " ".join(f"[{Path(f).stem}]({f})" for f in row["figures"])
            lines.append(f"| {row['experiment']} | {row['loop']} | {row['controller']} | " + " | ".join(cells) + f" | {links} |")
        for row in lab_rows:
            if row["without_rta"]:
                w = row["without_rta"]
                lines += ["", f"Experiment {row['experiment']} ({row['loop']} loop) without the RTA: min ‖p‖ "
                              f"{_number(w['min_distance_m'])} m ({'collided' if w['collided'] else 'no collision'})."]
    return lines


# -------------------------------------------------------------------- curves of chosen runs
def curves_main(argv: Sequence[str] | None = None) -> Path:
    """``python -m inspection.report --run LABEL=FOLDER ... --out FIGURE``: the training curves of chosen runs
    (a folder holding several runs: their mean and band)."""
    import argparse

    from inspection.checkpoint import find_runs

    parser = argparse.ArgumentParser(prog="python -m inspection.report", description=curves_main.__doc__.split("\n")[0])
    parser.add_argument("--run", action="append", required=True, metavar="LABEL=FOLDER",
                        help="a training run folder, or a folder of runs (averaged; symbolic links are not followed), "
                             "under a label; repeatable")
    parser.add_argument("--out", required=True, help="the figure's path without suffix (.png and .pdf are written)")
    parser.add_argument("--title", default="training episodes (each run's own env and reward)")
    args = parser.parse_args(argv)
    chosen = {}
    for text in args.run:
        label, sep, folder = text.partition("=")
        if not sep or not label or not folder:
            parser.error(f"--run takes LABEL=FOLDER, got {text!r}")
        try:
            chosen[label] = find_runs(folder)
        except FileNotFoundError as error:
            parser.error(f"--run {label}={folder}: {error}")
    bands = {label: metric_bands(runs) for label, runs in chosen.items()}
    out = Path(args.out)
    plots.save(learning_figure(bands, prefix="", title=args.title), out)
    print(f"wrote {out}.png")
    return out


if __name__ == "__main__":
    import sys

    curves_main(sys.argv[1:])
