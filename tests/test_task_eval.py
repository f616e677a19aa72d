"""Table 3's columns per task, the report's across-seed W and the tasks' trajectory figures (docs/tasks.md,
docs/reproduce.md), each against a value computed here: a numpy IQM, the weights' closed form, scipy's rotation."""

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from mpl_toolkits.mplot3d.art3d import Line3DCollection
from scipy.spatial.transform import Rotation

from inspection import chief, plots
from inspection.factory import make_env
from inspection.report import write_report
from inspection.rollout import constraint_violated, run_episodes

REPO = Path(__file__).resolve().parents[1]


def numpy_iqm(values) -> float:
    """The interquartile mean of 8 numbers: the mean of the middle 4 once sorted."""
    values = np.sort(np.asarray(values, dtype=np.float64))
    assert len(values) == 8
    return float(values[2:6].mean())


def test_the_reports_w_column_is_the_iqm_over_seeds_of_the_runs_mean_w(tmp_path):
    """Eight weighted runs' episodes.csv as the evaluation writes them: the across-seed W (and n_p, violations) of
    report.json and report.md is the IQM of the runs' means, the paper's columns are not the task's."""
    rng = np.random.default_rng(3)
    keys = ("num_inspected", "delta_v", "success", "reward", "return", "crash", "inspected_weight", "out_of_bounds",
            "length", "min_distance", "max_speed", "rta_intervention_rate", "rta_infeasible", "violations")
    means = {}
    for seed in range(8):
        run = tmp_path / "train" / f"obs-weighted_all_seed-{seed}"
        (run / "evaluation").mkdir(parents=True)
        rows = [{"rta": "off", "episode": i, **{k: float(rng.uniform(0, 1)) for k in keys}} for i in range(5)]
        for row in rows:
            row["violations"] = float(rng.integers(0, 9))
        means[seed] = {k: np.mean([r[k] for r in rows]) for k in keys}
        with open(run / "evaluation" / "episodes.csv", "w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        (run / "evaluation" / "metrics.json").write_text(json.dumps(
            {"obs": "weighted_all", "seed_eval": 2024, "env_eval": {"task": "weighted"}, "results": {"off": {}}}))
    selected = {"best_weighted_all": {"run": str(tmp_path / "train" / "obs-weighted_all_seed-0"), "reward": 1.0}}
    (tmp_path / "train" / "evaluation").mkdir()
    (tmp_path / "train" / "evaluation" / "selected.yaml").write_text(yaml.safe_dump({"episodes": 5, **selected}))
    write_report(tmp_path, None, bootstrap_reps=200)
    stats = json.loads((tmp_path / "report.json").read_text())["across_seeds"]["obs weighted_all, RTA off"]
    for key in ("inspected_weight", "num_inspected", "violations", "return"):
        assert stats[key]["iqm"] == pytest.approx(numpy_iqm([m[key] for m in means.values()]), rel=1e-12), key
        assert stats[key]["low"] <= stats[key]["iqm"] <= stats[key]["high"]
    assert "reward" not in stats  # the weighted task is scored by its own return
    report = (tmp_path / "report.md").read_text()
    header = next(line for line in report.splitlines() if line.startswith("| variant | RTA | runs |"))
    assert header.split(" | ")[3:6] == ["return", "n_p", "W"]
    row = next(line for line in report.splitlines() if line.startswith("| obs weighted_all | off | 8 |"))
    assert row.split(" | ")[5].startswith(f"{numpy_iqm([m['inspected_weight'] for m in means.values()]):.3g} [")


def test_a_violation_is_a_state_outside_one_of_the_constraints_themselves():
    n = 0.001027  # rad/s, the chief's mean motion: the speed limit 0.2 m/s + 2n·‖p‖
    cases = [((5.0, 0, 0), (0, 0, 0), True),  # inside the 10 m collision radius
             ((0, 11.0, 0), (0, 0, 0), False),
             ((50.0, 0, 0), (0, 0.2 + 2 * n * 50 - 0.005, 0), False), ((50.0, 0, 0), (0, 0.2 + 2 * n * 50 + 0.005, 0), True),
             ((900.0, 0, 0), (0, 0, 0.99), False), ((900.0, 0, 0), (0, 0, 1.01), True),  # |v_z| > 1 m/s
             ((0, 0, 1001.0), (0, 0, 0), True)]  # past the 1000 m bound
    position = torch.tensor([c[0] for c in cases], dtype=torch.float64)
    velocity = torch.tensor([c[1] for c in cases], dtype=torch.float64)
    assert constraint_violated(position, velocity).tolist() == [c[2] for c in cases]


def one_episode(task: str, policy, steps: int = 60):
    env = make_env("all", 1, env={"task": task, "max_steps": steps}, seed=11)
    return env, run_episodes(policy, env, record=1)[1][0]


def test_the_weighted_figure_colours_the_chiefs_points_by_the_closed_form_weights():
    env = make_env("all", 1, env={"task": "weighted", "max_steps": 60}, seed=11)
    priority = env.reset()["priority"][0].numpy()  # the seed draws the same p̂ at the rollout's reset
    _, episode = one_episode("weighted", lambda obs: torch.zeros(*obs.shape[:-1], 3))
    points = chief.inspection_points().numpy()
    theta = np.arccos(np.clip(points @ priority / np.linalg.norm(points, axis=1), -1.0, 1.0))
    weights = (1.0 - theta / math.pi) / (1.0 - theta / math.pi).sum()
    figure = plots.episode_figure(episode)
    scatters = [c for c in figure.axes[0].collections if c.get_array() is not None]
    assert len(scatters) == 1
    np.testing.assert_allclose(scatters[0].get_array(), weights, rtol=1e-12, atol=1e-15)
    assert any(ax.get_ylabel() == "point weight" for ax in figure.axes)  # the colorbar
    chief_only = [ax for ax in figure.axes if ax.get_title() == "the chief's points by weight"]  # legible at any scale
    assert len(chief_only) == 1
    np.testing.assert_allclose([c for c in chief_only[0].collections if c.get_array() is not None][0].get_array(),
                               weights, rtol=1e-12, atol=1e-15)
    assert max(abs(v) for v in chief_only[0].get_xlim() + chief_only[0].get_zlim()) <= 2 * chief.CHIEF_RADIUS
    paper_figure = plots.episode_figure(one_episode("inspection", lambda obs: torch.zeros(*obs.shape[:-1], 3))[1])
    assert all(c.get_array() is None for c in paper_figure.axes[0].collections)  # the paper's: green and red


def test_the_boresight_arrows_point_along_r_of_q_times_the_camera_axis():
    torque = torch.tensor([0.0, 0.0, 0.0, 0.3, -1.0, 0.6])  # a steady spin: q turns over the episode
    _, episode = one_episode("sixdof", lambda obs: torque.expand(*obs.shape[:-1], 6), steps=120)
    figure = plots.episode_figure(episode)
    arrows = [c for c in figure.axes[0].collections if isinstance(c, Line3DCollection)
              and str(c.get_label()).startswith("boresight")]
    assert len(arrows) == 1
    segments = np.asarray(arrows[0]._segments3d)
    position, quaternion = episode["position"], episode["quaternion"]
    shafts = []
    for segment in segments:
        for tail, tip in (segment, segment[::-1]):
            match = np.flatnonzero(np.abs(position - tail).max(-1) < 1e-9)
            if len(match):
                shafts.append((match[0], tip - tail))
                break
    assert len(shafts) >= 10  # arrows along the whole path, the heads' short lines match no position
    index = np.array([i for i, _ in shafts])
    assert index.max() > 0.8 * len(position)
    direction = np.array([d / np.linalg.norm(d) for _, d in shafts])
    expected = Rotation.from_quat(quaternion[index]).apply([1.0, 0.0, 0.0])  # scipy's (x, y, z, w), as ours
    assert np.ptp(expected, axis=0).max() > 0.5  # the boresight did turn
    np.testing.assert_allclose(direction, expected, atol=1e-9)


@pytest.mark.integration
def test_evaluate_gives_each_task_its_columns_and_the_rta_on_only_where_the_task_has_a_filter(tmp_path):
    from tests.conftest import train_one_iteration

    for task in ("weighted", "sixdof"):
        trained = train_one_iteration(task, tmp_path / "runs" / task, REPO)
        assert trained.returncode == 0, trained.stderr[-2000:]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    done = subprocess.run([sys.executable, "-m", "inspection.evaluate", f"run={tmp_path / 'runs'}", "episodes=2",
                           "max_steps=12", "progress=false", "export=false", "figures=false",
                           f"hydra.run.dir={tmp_path / 'eval'}"], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    table = (tmp_path / "runs" / "evaluation" / "table3.md").read_text()
    every = table.split("## Every run")[1]
    assert "| n_p | W | ΔV (m/s) | success |" in every and "| steps | violations | return |" in every
    for task in ("weighted", "sixdof"):  # each task's filter (the 6-DOF one at its sub-steps): RTA off and on
        assert sorted(line.split(" | ")[4] for line in every.splitlines() if line.startswith(f"| {task} |")) == \
            ["off", "on"]
    assert "RTA off only: " not in table
    for task in ("weighted", "sixdof"):
        episodes = list(csv.DictReader(open(tmp_path / "runs" / task / "evaluation" / "episodes.csv")))
        assert {"inspected_weight", "violations", "length"} <= set(episodes[0])
        assert all(0 <= float(e["violations"]) <= float(e["length"]) for e in episodes)
