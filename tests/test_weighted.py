"""The weighted inspection task (docs/tasks.md): weights against their closed form, W, the reward by hand, the
observation, the sensor on weighted points, the starts, Gymnasium and SB3, and training through the entry point."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import gymnasium
import gymnasium.utils.env_checker
import numpy as np
import pytest
import torch
from tensordict import TensorDict

import inspection  # noqa: F401  (registers the gymnasium envs)
from inspection import dynamics
from inspection.env import InspectionEnv

REPO = Path(__file__).resolve().parents[1]
R, EPS = 10.0, 1e-5  # the chief's radius and the lighting test's lift (docs/chief.md)


def unit_points() -> np.ndarray:
    """The 99 points' directions, built here from Deserno's rings (3, 9, 13, 16, 17, 16, 13, 9, 3)."""
    out = []
    for m, count in enumerate((3, 9, 13, 16, 17, 16, 13, 9, 3)):
        theta = math.pi * (m + 0.5) / 9
        out += [[math.sin(theta) * math.cos(2 * math.pi * k / count), math.sin(theta) * math.sin(2 * math.pi * k / count),
                 math.cos(theta)] for k in range(count)]
    return np.array(out)


def closed_form_weights(priority: np.ndarray, half: bool = False) -> np.ndarray:
    """w_i ∝ 1 − θ_i/π, θ_i = atan2(|p̂ × x̂_i|, p̂·x̂_i); half: 0 where p̂·x̂_i < 0."""
    x = unit_points()
    theta = np.arctan2(np.linalg.norm(np.cross(priority, x), axis=-1), x @ priority)
    w = 1.0 - theta / math.pi
    if half:
        w = np.where(x @ priority < 0, 0.0, w)
    return w / w.sum()


def start(env: InspectionEnv, position, velocity, sun_angle, priority=None) -> TensorDict:
    B = env.batch_size[0]
    key = (lambda k: ("deputies", k)) if env.num_deputies else (lambda k: k)
    given = {key("position"): torch.tensor(position, dtype=torch.float64).reshape(B, *([env.num_deputies] if env.num_deputies else []), 3),
             key("velocity"): torch.tensor(velocity, dtype=torch.float64).reshape(B, *([env.num_deputies] if env.num_deputies else []), 3),
             "sun_angle": torch.tensor(sun_angle, dtype=torch.float64).reshape(B, 1)}
    if priority is not None:
        given["priority"] = torch.tensor(priority, dtype=torch.float64).reshape(B, 3)
    return env.reset(TensorDict(given, batch_size=[B]))


def seen_by_hand(position: np.ndarray, sun_angle: float, illumination: bool = True) -> np.ndarray:
    """§3's test, written here: visible n̂·c ≥ r (c the position), lit n̂·ŝ ≥ −√(2rε + ε²)/(r + ε)."""
    x = unit_points()
    seen = x @ position >= R
    if illumination:
        sun = np.array([math.cos(sun_angle), -math.sin(sun_angle), 0.0])
        seen &= x @ sun >= -math.sqrt(2 * R * EPS + EPS**2) / (R + EPS)
    return seen


@pytest.mark.parametrize("half", [False, True])
def test_weights_are_the_closed_form_sum_to_one_and_half_weighted_zeroes_the_far_hemisphere(half):
    rng = np.random.default_rng(0)
    priority = rng.normal(size=(6, 3))
    priority[0] = [0.0, 0.0, 1.0]
    priority /= np.linalg.norm(priority, axis=-1, keepdims=True)
    env = InspectionEnv(6, obs="all", task="weighted", half_weighted=half, seed=0)
    td = start(env, [[60.0, 0.0, 0.0]] * 6, [[0.0] * 3] * 6, [[0.0]] * 6, priority)
    weights = td["weights"].numpy()
    expected = np.stack([closed_form_weights(p, half) for p in priority])
    np.testing.assert_allclose(weights, expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(weights.sum(-1), 1.0, rtol=1e-12)
    far = unit_points() @ priority.T < 0  # [99, 6]
    assert (weights.T[far] == 0).all() == half and far.sum(0).min() > 30
    if not half:  # p̂ = +z: ring m weighs 1 − (m + ½)/9 before normalising, and the rings sum to 99/2 (symmetry)
        np.testing.assert_allclose(weights[0, :3], (17 / 18) / 49.5, rtol=1e-12)
        np.testing.assert_allclose(weights[0, -3:], (1 / 18) / 49.5, rtol=1e-12)


def test_w_is_the_sum_of_the_weights_of_the_inspected_points_at_every_step_of_a_rollout():
    env = InspectionEnv(8, obs="all", task="weighted", seed=1)
    td = env.reset()
    generator = torch.Generator().manual_seed(0)
    keys = ("priority", "weights", "inspected", "inspected_weight", "success")
    states = [td.select(*keys).clone()]
    for _ in range(40):
        td["action"] = torch.rand(8, 3, generator=generator) * 2 - 1
        td = env.step(td)["next"].exclude("reward", "done", "terminated", "truncated")
        states.append(td.select(*keys).clone())
    rollout = torch.stack(states, dim=1)  # [8, 41]
    weights, inspected = rollout["weights"].numpy(), rollout["inspected"].numpy()
    W = rollout["inspected_weight"][..., 0].numpy()
    np.testing.assert_allclose(W, np.where(inspected, weights, 0.0).sum(-1), rtol=1e-13, atol=1e-15)
    assert (rollout["success"][..., 0].numpy() == (W >= 0.95)).all()
    assert (np.diff(W, axis=1) >= 0).all() and W[:, -1].max() > 0.1
    # p̂ stays what the reset drew; its weights are its closed form
    priority = rollout["priority"].numpy()
    assert (priority == priority[:, :1]).all()
    np.testing.assert_allclose(rollout["weights"][:, 0].numpy(), np.stack([closed_form_weights(p) for p in priority[:, 0]]),
                               rtol=1e-12, atol=1e-15)


def test_the_reward_is_the_weight_gain_less_0_001_per_m_s_by_hand():
    env = InspectionEnv(1, obs="none", task="weighted", seed=0)
    priority = np.array([0.6, 0.0, 0.8])
    td = start(env, [[70.0, 20.0, -10.0]], [[0.0, 0.1, 0.0]], [[1.0]], priority)
    weights = closed_form_weights(priority)
    thrust = [[1.0, -0.5, 0.0], [0.0, 0.0, 3.0], [-0.25, 0.25, 0.25]]  # 3 N clips to 1 N
    delta_v = [1.5 / 12 * 10, 1.0 / 12 * 10, 0.75 / 12 * 10]  # Σ|u|/m·dt
    inspected = np.zeros(99, dtype=bool)  # what is seen at reset is paid at the first step
    inspected |= seen_by_hand(td["position"][0].numpy(), 1.0)
    W_before = 0.0
    for step, (u, dv) in enumerate(zip(thrust, delta_v)):
        td["action"] = torch.tensor([u], dtype=torch.float32)
        out = env.step(td)["next"]
        sun = 1.0 + dynamics.MEAN_MOTION * env.dt * (step + 1)
        inspected |= seen_by_hand(out["position"][0].numpy(), sun)
        W = weights[inspected].sum()
        assert out["inspected_weight"].item() == pytest.approx(W, rel=1e-12)
        assert out["reward"].item() == pytest.approx((W - W_before) - 0.001 * dv, rel=1e-10, abs=1e-14)
        W_before, td = W, out.exclude("reward", "done", "terminated", "truncated")


def test_a_crash_costs_one_and_success_pays_one():
    # 12 m out, falling in at 1 m/s: inside the 10 m crash radius after one step, no thrust
    env = InspectionEnv(1, obs="all", task="weighted", illumination=False, seed=0)
    td = start(env, [[12.0, 0.0, 0.0]], [[-1.0, 0.0, 0.0]], [[0.0]], [1.0, 0.0, 0.0])
    weights = closed_form_weights(np.array([1.0, 0.0, 0.0]))
    td["action"] = torch.zeros(1, 3)
    out = env.step(td)["next"]
    inspected = seen_by_hand(np.array([12.0, 0, 0]), 0.0, False) | seen_by_hand(out["position"][0].numpy(), 0.0, False)
    assert out["crash"].item() and out["terminated"].item() and not out["success"].item()
    assert out["reward"].item() == pytest.approx(weights[inspected].sum() - 1.0, rel=1e-12)
    # six deputies 100 m out along ±x, ±y, ±z see every point (the corners are 54.7° from the nearest axis, the caps
    # 84°): W = 1 at reset, paid at the first step with the success bonus, each deputy charged its own Δv
    team = InspectionEnv(1, obs="all", task="weighted", num_deputies=6, illumination=False, seed=0)
    axes = np.concatenate([np.eye(3), -np.eye(3)]) * 100.0
    td = start(team, axes, np.zeros((6, 3)), [[0.0]], [0.0, 0.0, 1.0])
    assert td["inspected_weight"].item() == pytest.approx(1.0, rel=1e-12) and td["success"].item()
    thrust = torch.tensor([[[1.0, 0, 0], [0, 0.5, 0], [0, 0, 0], [0, 0, -1], [0.2, 0.2, 0.2], [0, 0, 0]]])
    td["deputies", "action"] = thrust
    out = team.step(td)["next"]
    expected = 1.0 + 1.0 - 0.001 * thrust.double().abs().sum(-1) / 12 * 10
    assert torch.allclose(out["deputies", "reward"][..., 0], expected, rtol=1e-12, atol=0)
    assert out["success"].item() and out["terminated"].item()


def test_the_observation_ends_with_priority_and_w_for_one_deputy_and_each_deputy_of_a_team():
    priority = np.array([0.0, -0.6, 0.8])
    for obs, size in (("none", 6), ("all", 11)):
        env = InspectionEnv(1, obs=obs, task="weighted", seed=0)
        td = start(env, [[0.0, 80.0, 0.0]], [[0.0] * 3], [[0.5]], priority)
        o = td["observation"][0].numpy()
        assert o.shape == (size + 4,) and env.obs == f"weighted_{obs}"
        W = closed_form_weights(priority)[seen_by_hand(np.array([0.0, 80.0, 0.0]), 0.5)].sum()
        np.testing.assert_allclose(o[size:], [*priority, W], rtol=1e-12)
        np.testing.assert_allclose(o[:3], [0.0, 0.8, 0.0])
        team = InspectionEnv(1, obs=obs, task="weighted", num_deputies=2, seed=0)
        td = start(team, [[0.0, 80.0, 0.0], [0.0, -80.0, 0.0]], np.zeros((2, 3)), [[0.5]], priority)
        o = td["deputies", "observation"][0].numpy()
        assert o.shape == (2, size + 4 + 6)
        np.testing.assert_allclose(o[:, size:size + 3], [priority, priority], rtol=1e-12)
        assert o[0, size + 3] == o[1, size + 3] == pytest.approx(td["inspected_weight"].item())


def test_the_cluster_sensor_clusters_only_uninspected_lit_points_of_nonzero_weight():
    env = InspectionEnv(16, obs="all", task="weighted", half_weighted=True, seed=3)
    td = env.reset()
    for _ in range(3):
        td["action"] = torch.zeros(16, 3)
        td = env.step(td)["next"].exclude("reward", "done", "terminated", "truncated")
        priority = td["priority"].numpy()
        for i in range(16):
            sun = td["sun_angle"][i].item()
            light = unit_points() @ np.array([math.cos(sun), -math.sin(sun), 0]) >= -math.sqrt(2 * R * EPS + EPS**2) / (R + EPS)
            near = unit_points() @ priority[i] >= 0
            eligible = ~td["inspected"][i].numpy() & light & near
            assert (td["cluster_eligible"][i].numpy() == eligible).all()
            centers = td["cluster_centers"][i].numpy()
            active = np.abs(centers).sum(-1) > 0
            assert active.sum() == math.ceil(eligible.sum() / 10)
            assert (centers[active] @ priority[i] > 0).all()  # means of near-hemisphere points


def test_starts_and_priority_are_uniform_on_the_sphere():
    env = InspectionEnv(1, obs="none", task="weighted", seed=0)
    position, velocity, _ = env.sample_initial_states(40_000)
    priority = InspectionEnv(40_000, obs="none", task="weighted", seed=1).reset()["priority"]
    for x in (position, velocity, priority):
        z = (x[:, 2] / x.norm(dim=-1)).numpy()
        # uniform on the sphere: z ~ U[-1, 1] (E|z| = 1/2); uniform in elevation angle gives E|z| = 2/π
        assert abs(np.abs(z).mean() - 0.5) < 0.01 and abs((z > 0.5).mean() - 0.25) < 0.01
    translational = InspectionEnv(1, obs="none", seed=0).sample_initial_states(40_000)[0]
    assert abs((translational[:, 2] / translational.norm(dim=-1)).abs().mean().item() - 2 / math.pi) < 0.01


def test_bad_task_settings_are_refused_by_name():
    with pytest.raises(ValueError, match=r"task must be one of \['inspection', 'weighted', 'sixdof'\], got 'weigthed'"):
        InspectionEnv(1, task="weigthed")
    with pytest.raises(ValueError, match="reward term new_weight pays the inspected weight"):
        InspectionEnv(1, reward="weighted")
    with pytest.raises(ValueError, match="obs 'weighted_all' is the 'weighted' task's variant"):
        InspectionEnv(1, obs="weighted_all")
    env = InspectionEnv(1, task="weighted")
    with pytest.raises(ValueError, match="priority must be nonzero"):
        start(env, [[60.0, 0, 0]], [[0.0] * 3], [[0.0]], [0.0, 0.0, 0.0])


@pytest.mark.parametrize("obs, size", [("none", 10), ("all", 15)])
def test_weighted_inspection_v0_passes_gymnasiums_and_sb3s_checkers(obs, size):
    env = gymnasium.make("inspection/WeightedInspection-v0", obs=obs)
    gymnasium.utils.env_checker.check_env(env.unwrapped)
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3.check_env(env.unwrapped, warn=True)
    space = env.observation_space
    assert space.shape == (size,) and np.isfinite(space.low).all() and np.isfinite(space.high).all()
    assert (space.low[-4:] == [-1, -1, -1, 0]).all() and (space.high[-4:] == 1).all()
    o, info = env.reset(seed=0, options={"position": [0.0, 80.0, 0.0], "velocity": [0.0] * 3, "sun_angle": [0.5],
                                         "priority": [0.0, 0.0, 2.0]})
    assert space.contains(o) and (o[-4:-1] == [0, 0, 1]).all() and o[-1] == pytest.approx(info["inspected_weight"])
    o, r, terminated, truncated, info = env.step(np.zeros(3, dtype=np.float32))
    assert {"inspected_weight", "is_success", "num_inspected"} <= set(info) and info["is_success"] is False
    short = gymnasium.make("inspection/WeightedInspection-v0", obs=obs, max_steps=2, max_episode_steps=2)
    short.reset(seed=0)
    short.step(np.zeros(3, dtype=np.float32))
    *_, truncated, info = short.step(np.zeros(3, dtype=np.float32))
    assert truncated and info["episode_metrics"]["inspected_weight"] == info["inspected_weight"] > 0


@pytest.mark.integration
def test_training_on_the_weighted_task_writes_a_checkpoint_that_evaluates(tmp_path):
    from inspection.checkpoint import load_checkpoint, load_policy

    run_dir = tmp_path / "run"
    from conftest import evaluate_briefly, train_one_iteration

    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    train = train_one_iteration("weighted", run_dir, REPO)
    assert train.returncode == 0, train.stdout[-2000:] + train.stderr[-3000:]
    checkpoint = load_checkpoint(run_dir)
    assert checkpoint["finished"] and checkpoint["iteration"] == 1 and checkpoint["obs"] == "weighted_all"
    policy = load_policy(run_dir)
    assert policy.observation_size == 15 and policy.composition.env["task"] == "weighted"
    assert policy.composition.build(2, seed=0).reset()["observation"].shape == (2, 15)
    # the evaluation's default env (paper): the run keeps its task, and the paper reward becomes the task's own
    evaluate_briefly(run_dir, tmp_path / "eval", REPO, env)


def test_the_pettingzoo_team_env_takes_the_weighted_task():
    from pettingzoo.test import parallel_api_test

    from inspection.team.pettingzoo import InspectionParallelEnv

    env = InspectionParallelEnv(num_deputies=2, obs="all", task="weighted")
    parallel_api_test(env, num_cycles=50)
    observations, _ = env.reset(seed=0)
    space = env.observation_space("deputy_0")
    assert space.shape == (15 + 6,) and all(space.contains(o) for o in observations.values())
    np.testing.assert_allclose(observations["deputy_0"][11:15], observations["deputy_1"][11:15])
    assert np.linalg.norm(observations["deputy_0"][11:14]) == pytest.approx(1.0, rel=1e-6)


@pytest.mark.integration
def test_the_weighted_reward_on_the_translational_task_is_refused_in_one_line_before_any_work(tmp_path):
    env = {**os.environ, "HYDRA_FULL_ERROR": "0"}
    out = subprocess.run([sys.executable, "-m", "inspection.train", "+obs=all", "env.reward=weighted",
                          f"hydra.run.dir={tmp_path / 'run'}"], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and not (tmp_path / "run" / "checkpoints").exists()
    assert "error: env.reward term new_weight needs a weighted task (env.task=weighted), got env.task=inspection" \
        in out.stdout + out.stderr, out.stderr[-2000:]


def test_an_evaluation_keeps_a_runs_task_and_gives_it_its_tasks_reward():
    from inspection.evaluate import on_its_task

    weighted = {"task": "weighted", "half_weighted": True, "reward": "weighted", "crash_radius": 15.0}
    paper = {"task": "inspection", "half_weighted": False, "reward": "paper", "crash_radius": 10.0}
    assert on_its_task(paper, weighted) == {"task": "weighted", "half_weighted": True, "reward": "weighted",
                                            "crash_radius": 10.0}
    assert on_its_task({**paper, "reward": "act3"}, weighted)["reward"] == "weighted"
    assert on_its_task({**paper, "reward": {"new_weight": 2.0, "new_point": 0}}, weighted)["reward"] == \
        {"new_weight": 2.0, "new_point": 0}  # a mapping is the user's own: kept
    assert on_its_task(paper, {**weighted, "task": "sixdof"})["reward"] == "sixdof"
    assert on_its_task({**paper, "reward": "act3"}, {"task": "inspection"})["reward"] == "act3"
    assert on_its_task({**weighted, "reward": "weighted"}, {"reward": "act3"}) == \
        {"reward": "paper", "crash_radius": 15.0}  # an earlier run (no task stored): the paper's task
