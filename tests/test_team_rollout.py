"""Team episodes and their metrics (inspection.rollout) against numbers computed apart from the env."""

import math

import pytest
import torch
from tensordict import TensorDict

from inspection.env import GROUP, InspectionEnv
from inspection.rollout import run_episodes

N, MASS = 0.001027, 12.0


def constant(thrust):
    return lambda observation: torch.tensor(thrust, dtype=torch.float32).expand(*observation.shape[:-1], 3).clone()


def cw_A():
    A = torch.zeros(6, 6, dtype=torch.float64)
    A[0, 3] = A[1, 4] = A[2, 5] = 1.0
    A[3, 0], A[3, 4], A[4, 3], A[5, 2] = 3 * N * N, 2 * N, -2 * N, -N * N
    return A


def test_constant_thrust_team_metrics_add_up():
    env = InspectionEnv(batch_size=[6], num_deputies=3, obs="none", max_steps=25, seed=2)
    metrics, episodes = run_episodes(constant([0.5, -0.25, 0.0]), env, record=2)
    step_dv = (0.5 + 0.25) / MASS * 10.0
    length = metrics["length"]
    assert torch.allclose(metrics["deputy_delta_v"], (step_dv * length).unsqueeze(-1).expand(6, 3), rtol=1e-12)
    assert torch.allclose(metrics["delta_v"], 3 * step_dv * length, rtol=1e-12)
    assert torch.allclose(metrics["reward"], 0.1 * metrics["num_inspected"] - 0.1 * metrics["delta_v"], rtol=1e-12)
    assert torch.equal(torch.isnan(metrics["steps_to_success"]), metrics["success"] == 0)
    assert episodes[0]["position"].shape == (int(length[0]) + 1, 3, 3)
    assert episodes[0]["thrust"].shape == (int(length[0]), 3, 3)
    seen = episodes[0]["first_seen_by"]
    assert ((seen >= -1) & (seen < 3)).all() and (seen >= 0).sum() == int(metrics["num_inspected"][0])


def test_a_collision_course_ends_at_the_step_the_relative_cw_motion_predicts():
    """Both deputies coast: their difference follows the CW flow too, Δx(t) = e^{At} Δx(0); the team's episode
    ends at the first 10 s sample where |Δp| < 10 m, with a deputy collision and that minimum pair distance."""
    p = torch.tensor([[[120.0, 30.0, 0.0], [120.0, -30.0, 5.0]]], dtype=torch.float64)
    v = torch.tensor([[[0.0, -0.6, 0.0], [0.0, 0.6, 0.0]]], dtype=torch.float64)
    start = TensorDict({GROUP: TensorDict({"position": p, "velocity": v}, batch_size=[1, 2]),
                        "sun_angle": torch.zeros(1, 1, dtype=torch.float64)}, batch_size=[1])
    env = InspectionEnv(batch_size=[1], num_deputies=2, obs="none", illumination=False, seed=0)
    env.reset = lambda *a, **k: InspectionEnv.reset(env, start)  # the rollout's reset starts there
    metrics, _ = run_episodes(constant([0.0, 0.0, 0.0]), env)
    dx0 = torch.cat([p[0, 0] - p[0, 1], v[0, 0] - v[0, 1]])
    for k in range(1, 100):
        gap = (torch.linalg.matrix_exp(cw_A() * 10.0 * k) @ dx0)[:3].norm().item()
        if gap < 10.0:
            break
    assert metrics["deputy_collision"].item() == 1 and metrics["length"].item() == k
    assert metrics["min_pair_distance"].item() == pytest.approx(gap, rel=1e-9)
    assert metrics["crash"].item() == 0 and math.isnan(metrics["steps_to_success"].item())


def test_a_batch_where_no_episode_ended_has_empty_metrics():
    """A collected batch may end no episode (one deputy's or a team's): every metric is then empty, [0] ([0, M])."""
    from inspection.trainer import finished_episodes

    for M in (None, 3):
        env = InspectionEnv(batch_size=[2], num_deputies=M, obs="none", seed=0)
        data = env.rollout(3, break_when_any_done=False)  # [B, T]: 30 s, no episode ends
        assert not data["next", "done"].any()
        metrics = finished_episodes(data)
        assert metrics["length"].shape == (0,) and metrics["reward"].shape == (0,)
        if M is not None:
            assert metrics["deputy_delta_v"].shape == (0, 3)
