"""The selection of the baseline and best NNCs and the paper's Table 3, from the evaluation's rows.

A row: one run and RTA mode, :func:`run_info` and each of :data:`METRICS`' mean and ``<key>_std``. Only finished
runs are selected unless ``unfinished``. Why: docs/training.md#seeds-and-selection.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from inspection.rollout import PAPER_TABLE_3

if TYPE_CHECKING:
    from inspection.networks import DeterministicPolicy


# (per-episode key, Table 3 label); the first four are the paper's columns.
METRICS = (
    ("num_inspected", "n_p"),
    ("delta_v", "ΔV (m/s)"),
    ("success", "success"),
    ("reward", "reward"),
    ("min_distance", "min distance (m)"),
    ("max_speed", "max speed (m/s)"),
    ("rta_intervention_rate", "RTA intervention rate"),
    ("rta_infeasible", "RTA infeasible steps"),
)
# A task other than the paper's (docs/tasks.md): its rows carry ``violations``, W where its points are weighted,
# and are scored by the task's own ``return``, not the paper's reward formula.
TASK_METRICS = (("length", "steps"), ("violations", "violations"), ("return", "return"))
WEIGHT_METRIC = ("inspected_weight", "W")


def row_metrics(row: Mapping) -> tuple[tuple[str, str], ...]:
    """Table 3's columns of a row: :data:`METRICS`, for another task with W (weighted) and
    :data:`TASK_METRICS`."""
    if "violations" not in row:
        return METRICS
    weight = (WEIGHT_METRIC,) if WEIGHT_METRIC[0] in row else ()
    return METRICS[:1] + weight + METRICS[1:] + TASK_METRICS


def score_key(row: Mapping) -> str:
    """The ranking key: the paper's reward for the paper task, else the task's return."""
    return "reward" if "violations" not in row else "return"


def run_info(run: Path, policy: DeterministicPolicy) -> dict:
    """A run's identity in the tables: name, obs, seed, preset, env, training rta."""
    config = policy.config or {}
    choices = policy.metadata.get("choices") or {}
    return {
        "run": str(run),
        "name": run.name,
        "obs": policy.obs,
        "seed": config.get("seed"),
        "preset": choices.get("ppo", "?"),
        "env": choices.get("env", "?"),
        "train_rta": "on" if policy.composition.enabled("rta") else "off",
        "steps": policy.metadata.get("collected_steps"),
        "finished": bool(policy.metadata.get("finished")),
    }


def shown_name(row: Mapping) -> str:
    """A run's table name, marked when unfinished."""
    return row["name"] if row.get("finished", True) else f"{row['name']} (unfinished)"


def select(rows: Sequence[Mapping], unfinished: bool = False) -> dict[str, dict]:
    """``best``/``baseline`` per obs variant from the RTA-off rows, by :func:`score_key` (as ``reward``)."""
    selected = {}
    for obs in dict.fromkeys(r["obs"] for r in rows):  # every variant present, in the order of the rows
        runs = sorted((r for r in rows if r["obs"] == obs and r["rta"] == "off"
                       and (unfinished or r.get("finished", True))), key=lambda r: r[score_key(r)])
        if not runs:
            continue
        best = runs[-1]
        pool = runs[:-1] or runs
        baseline = pool[(len(pool) - 1) // 2]
        selected[f"best_{obs}"] = {"run": best["run"], "reward": best[score_key(best)]}
        selected[f"baseline_{obs}"] = {"run": baseline["run"], "reward": baseline[score_key(baseline)]}
    return selected


SELECTED = ("baseline_none", "best_none", "baseline_all", "best_all")
TABLE3_HEADER = (
    "| NNC | run | RTA | n_p | ΔV (m/s) | success | reward | paper n_p | paper ΔV | paper success | paper reward |",
    "|---|---|---|---|---|---|---|---|---|---|---|",
)


def cell(row: Mapping, key: str) -> str:
    """``mean ± std`` of ``row[key]`` and ``row[key + "_std"]``; success in %."""
    if key == "success":
        return f"{100 * row[key]:.0f} %"
    return f"{row[key]:.3g} ± {row[key + '_std']:.3g}"


def table3_row(nnc: str, run: str, row: Mapping) -> str:
    """A row under :data:`TABLE3_HEADER` for ``nnc`` ("best all") and its ``run``; RTA off: the paper's
    beside it."""
    ours = [cell(row, key) for key in ("num_inspected", "delta_v", "success", "reward")]
    if row["rta"] == "off":
        p = PAPER_TABLE_3[nnc]
        paper = [f"{p[0][0]} ± {p[0][1]}", f"{p[1][0]} ± {p[1][1]}", f"{p[2]} %", f"{p[3][0]} ± {p[3][1]}"]
    else:
        paper = [""] * 4
    return f"| {nnc} | {run} | {row['rta']} | " + " | ".join(ours + paper) + " |"


def task_header(metrics: Sequence[tuple[str, str]]) -> tuple[str, str]:
    """The selected NNCs' header for another task (no paper columns)."""
    return ("| NNC | run | RTA | " + " | ".join(label for _, label in metrics) + " |",
            "|---|---|---|" + "---|" * len(metrics))


def task_row(nnc: str, run: str, row: Mapping, metrics: Sequence[tuple[str, str]]) -> str:
    """A row under :func:`task_header` ``(metrics)`` for ``nnc`` ("best weighted_all") and its ``run``."""
    return f"| {nnc} | {run} | {row['rta']} | " + " | ".join(cell(row, k) for k, _ in metrics) + " |"


def selected_names(selected: Mapping) -> list[str]:
    """:data:`SELECTED`, then other variants' names."""
    return [n for n in SELECTED if n in selected] + [n for n in selected if n not in SELECTED]


def table3(rows: Sequence[Mapping], selected: Mapping[str, Mapping]) -> str:
    """Markdown: the selected NNCs beside the paper's Table 3, then every run."""
    paper = any(row_metrics(r) is METRICS for r in rows)  # the paper's header whenever a paper task's run is there
    lines = ["# Table 3: NNC performance", "", *(TABLE3_HEADER if paper or not rows else ())]
    by_run = {(r["run"], r["rta"]): r for r in rows}
    other = []  # the selected rows of another task than the paper's
    for name in selected_names(selected):
        for rta in ("off", "on"):
            row = by_run.get((selected[name]["run"], rta))
            if row is not None and row_metrics(row) is METRICS:
                if name in SELECTED:  # the paper's Table 3 has its four
                    lines.append(table3_row(name.replace("_", " "), shown_name(row), row))
            elif row is not None:
                other.append((name.replace("_", " "), row))
    for metrics in dict.fromkeys(row_metrics(row) for _, row in other):
        lines += ([""] if lines[-1] else []) + [*task_header(metrics)] + [
            task_row(nnc, shown_name(row), row, metrics) for nnc, row in other if row_metrics(row) == metrics]
    if not selected and rows and not any(r["rta"] == "off" for r in rows):
        lines += ["", "No selection: it is made on the RTA-off evaluation, and this one ran only "
                      f"rta_settings={sorted({r['rta'] for r in rows})} (every run is below)."]
    unselected = [obs for obs in dict.fromkeys(r["obs"] for r in rows)
                  if f"best_{obs}" not in selected and any(r["obs"] == obs and r["rta"] == "off" for r in rows)]
    if unselected:
        lines += ["", f"No selection for obs {' and '.join(unselected)}: none of its runs finished training "
                      "(select_unfinished=true selects among them)."]
    alone = [obs for obs in dict.fromkeys(["none", "all", *(r["obs"] for r in rows)])
             if f"best_{obs}" in selected and selected[f"best_{obs}"]["run"] == selected[f"baseline_{obs}"]["run"]]
    if alone:
        lines += ["", f"Note: only one run with obs {' and '.join(alone)}: its baseline and best are that same run "
                      "(the selection needs several seeds per variant; the paper trained 10)."]
    lines += ["", "## Every run"]
    for metrics in dict.fromkeys(row_metrics(r) for r in rows):  # one table per task's columns
        lines += ["", "| run | obs | seed | preset | RTA | " + " | ".join(label for _, label in metrics) + " |",
                  "|---|---|---|---|---|" + "---|" * len(metrics)]
        for r in (r for r in rows if row_metrics(r) == metrics):
            values = [cell(r, key) for key, _ in metrics]
            lines.append(f"| {shown_name(r)} | {r['obs']} | {r['seed']} | {r['preset']} | {r['rta']} | "
                         + " | ".join(values) + " |")
    return "\n".join(lines) + "\n"
