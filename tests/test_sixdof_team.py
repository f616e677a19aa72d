"""A team of 6-DOF deputies (docs/tasks.md#six-degrees-of-freedom), the sixdof task as a setting of the one env's
team layout, against independent computations: the single sixdof env (M = 1 bit for bit; each deputy of a pair as a
single env of its own), the camera by hand in numpy and scipy (tests/test_sixdof.py's), the union and the reward by
hand; PettingZoo's API test; training and evaluation of a team of 3 through the entry points."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from test_sixdof import camera_by_hand

from inspection.chief import inspection_points
from inspection.env import GROUP, InspectionEnv

REPO = Path(__file__).resolve().parents[1]
F64 = torch.float64
DEPUTY_KEYS = ("position", "velocity", "quaternion", "angular_velocity", "observation", "cluster_direction",
               "delta_v", "episode_delta_v", "episode_reward", "reward", "crash")
TEAM_KEYS = ("sun_angle", "inspected", "num_inspected", "inspected_weight", "weights", "priority", "cluster_centers",
             "step_count", "success", "crash", "out_of_bounds", "done", "terminated", "truncated")


def random_actions(B: int, M: int, g: torch.Generator, t: int) -> torch.Tensor:
    """[B, M, 6] float32: thrust N and torque N·m, every 5th step far outside both boxes."""
    action = torch.rand(B, M, 6, generator=g) * 2 - 1
    action = action * torch.tensor([1.0] * 3 + [1e-3] * 3) * (40.0 if t % 5 == 0 else 0.7)
    return action.float()


def test_a_team_of_one_is_the_single_sixdof_env_bit_for_bit():
    """40 steps with auto resets (after truncations at 15 steps): every number of the flat layout is the group's."""
    kwargs = dict(obs="all", task="sixdof", max_steps=15, seed=5)
    single, team = InspectionEnv(12, **kwargs), InspectionEnv(12, num_deputies=1, **kwargs)
    a, b = single.reset(), team.reset()
    g = torch.Generator().manual_seed(1)
    resets = 0
    for t in range(40):
        action = random_actions(12, 1, g, t)
        a["action"], b[GROUP, "action"] = action[:, 0], action
        out_a, a = single.step_and_maybe_reset(a)
        out_b, b = team.step_and_maybe_reset(b)
        for key in TEAM_KEYS:
            assert torch.equal(out_a["next", key], out_b["next", key]), (t, key)
        for key in DEPUTY_KEYS:
            assert torch.equal(out_a["next", key], out_b["next", GROUP, key].squeeze(1)), (t, key)
        for key in ("position", "quaternion", "angular_velocity", "observation"):  # the reset rows too
            assert torch.equal(a[key], b[GROUP, key].squeeze(1)), (t, key)
        resets += int(out_a["next", "done"].sum())
    assert resets >= 24  # two truncations of every env were compared, and the starts drawn after them


def team_start(position, velocity, sun_angle, quaternion, angular_velocity, priority) -> TensorDict:
    """A reset tensordict for B teams of M deputies: per-deputy [B, M, ...] under the group, the team's [B, ...]."""
    B, M = position.shape[:2]
    deputies = {"position": position, "velocity": velocity, "quaternion": quaternion,
                "angular_velocity": angular_velocity}
    return TensorDict({GROUP: TensorDict(deputies, batch_size=[B, M]), "sun_angle": sun_angle, "priority": priority},
                      batch_size=[B])


def single_start(td: TensorDict, k: int) -> TensorDict:
    """Deputy ``k``'s start of the team reset ``td`` as a single env's reset."""
    return TensorDict({**{key: td[GROUP, key][:, k] for key in ("position", "velocity", "quaternion",
                                                                "angular_velocity")},
                       "sun_angle": td["sun_angle"], "priority": td["priority"]}, batch_size=td.batch_size)


def test_a_team_of_two_moves_each_deputy_as_its_own_single_env_and_inspects_the_union_of_their_sights():
    """Two single sixdof envs started where the team's two deputies start and given their actions: each deputy's
    state is its single env's bit for bit, and at every step the team's inspected set is the union over deputies and
    steps of the camera by hand at the singles' states (and of the singles' own sets); W its weight, by hand."""
    B, steps = 16, 40
    drawn = InspectionEnv(B, obs="all", task="sixdof", num_deputies=2, seed=2).reset()  # safe, 20 m apart
    given = team_start(drawn[GROUP, "position"], drawn[GROUP, "velocity"], drawn["sun_angle"],
                       drawn[GROUP, "quaternion"], drawn[GROUP, "angular_velocity"], drawn["priority"])
    team = InspectionEnv(B, obs="all", task="sixdof", num_deputies=2, seed=0)
    singles = [InspectionEnv(B, obs="all", task="sixdof", seed=0) for _ in range(2)]
    td = team.reset(given)
    tds = [env.reset(single_start(given, k)) for k, env in enumerate(singles)]
    points = inspection_points().numpy()
    weights = tds[0]["weights"].numpy()

    def sights(states):
        return [camera_by_hand(s["position"].numpy(), s["quaternion"].numpy(), s["sun_angle"][:, 0].numpy(),
                               points)[0] for s in states]

    seen = sights(tds)
    union = seen[0] | seen[1]
    assert np.array_equal(td["inspected"].numpy(), union)
    g = torch.Generator().manual_seed(3)
    only_1 = 0  # points new to the team that only deputy 1 saw, after the reset
    for t in range(steps):
        action = random_actions(B, 2, g, t)
        td[GROUP, "action"] = action
        for k in range(2):
            tds[k]["action"] = action[:, k]
        td = team.step(td)["next"]
        tds = [env.step(s)["next"] for env, s in zip(singles, tds)]
        for k in range(2):
            for key in ("position", "velocity", "quaternion", "angular_velocity", "delta_v"):
                assert torch.equal(td[GROUP, key][:, k], tds[k][key]), (t, k, key)
            # deputy k observes its own p, v, ω and q as its single env does (22 entries), then its teammate's
            own, single = td[GROUP, "observation"][:, k], tds[k]["observation"]
            assert torch.equal(own[:, :6], single[:, :6]) and torch.equal(own[:, 11:18], single[:, 11:18]), (t, k)
            mate = tds[1 - k]
            relative = torch.cat([(mate["position"] - tds[k]["position"]) / 100, (mate["velocity"] - tds[k]["velocity"]) * 2], -1)
            torch.testing.assert_close(own[:, 22:], relative, rtol=1e-13, atol=1e-15)
        seen = sights(tds)
        only_1 += int((seen[1] & ~seen[0] & ~union).sum())
        union = union | seen[0] | seen[1]
        assert np.array_equal(td["inspected"].numpy(), union), t
        assert np.array_equal(union, (tds[0]["inspected"] | tds[1]["inspected"]).numpy()), t
        assert td["num_inspected"][:, 0].tolist() == union.sum(-1).tolist(), t
        np.testing.assert_allclose(td["inspected_weight"].numpy()[:, 0], np.where(union, weights, 0).sum(-1),
                                   rtol=1e-13, atol=1e-15)
        td = td.exclude("reward", "done", "terminated", "truncated")
        tds = [s.exclude("reward", "done", "terminated", "truncated") for s in tds]
    assert only_1 >= 10 and union.sum() > 2 * B, (only_1, union.sum())  # deputy 1's sights mattered, on steps


def turning_pair() -> tuple[InspectionEnv, TensorDict]:
    """Two deputies 12 m apart at x = 60 m, cameras looking away from the chief (+x), turning at π/20 rad/s about
    z: after one step they look along +y (nothing in view), after two along −x at the lit cap (Sun along +x)."""
    env = InspectionEnv(1, obs="all", task="sixdof", num_deputies=2, seed=0)
    position = torch.tensor([[[60.0, 6.0, 0.0], [60.0, -6.0, 0.0]]], dtype=F64)
    rate = torch.tensor([[[0.0, 0.0, math.pi / 20]] * 2], dtype=F64)
    quaternion = torch.tensor([[[0.0, 0.0, 0.0, 1.0]] * 2], dtype=F64)
    return env, env.reset(team_start(position, torch.zeros_like(position), torch.zeros(1, 1, dtype=F64), quaternion,
                                     rate, torch.tensor([[1.0, 0.0, 0.0]], dtype=F64)))


def test_a_point_in_both_deputies_view_in_the_same_step_counts_once():
    """At the second step both cameras see the same lit points for the first time: the team counts the union once, in
    n_p, in W and in every deputy's reward (ΔW, no thrust: ΔW + 0.001 + 0.0005·exp(−(f − 1)²/0.15), f by hand)."""
    env, td = turning_pair()
    points = inspection_points().numpy()
    assert td["num_inspected"].item() == 0
    for step in (1, 2):
        td[GROUP, "action"] = torch.zeros(1, 2, 6)
        td = env.step(td)["next"]
        p, q = td[GROUP, "position"][0].numpy(), td[GROUP, "quaternion"][0].numpy()
        sees = camera_by_hand(p, q, np.repeat(td["sun_angle"][0].numpy(), 2), points)[0]
        if step == 1:
            assert td["num_inspected"].item() == 0 and not sees.any()
            td = td.exclude("reward", "done", "terminated", "truncated")
    both = sees[0] & sees[1]
    union = sees[0] | sees[1]
    assert both.sum() >= 5 and union.sum() < sees[0].sum() + sees[1].sum()
    assert td["num_inspected"].item() == union.sum() and np.array_equal(td["inspected"][0].numpy(), union)
    weights = td["weights"][0].numpy()
    W = weights[union].sum()
    assert td["inspected_weight"].item() == pytest.approx(W, rel=1e-13) and W < weights[sees[0]].sum() + weights[sees[1]].sum()
    from scipy.spatial.transform import Rotation

    f = (Rotation.from_quat(q).apply([1.0, 0.0, 0.0]) * -p).sum(-1) / np.linalg.norm(p, axis=-1)
    expected = W + 0.001 + 0.0005 * np.exp(-(f - 1) ** 2 / 0.15)
    np.testing.assert_allclose(td[GROUP, "reward"][0, :, 0].numpy(), expected, rtol=0, atol=1e-14)
    assert td["first_seen_by"][0][torch.from_numpy(both)].eq(0).all()  # a tie goes to the lower index


@pytest.mark.parametrize("M", [1, 3])
def test_the_pettingzoo_api_test_passes_for_a_team_of_six_dof_deputies(M):
    from pettingzoo.test import parallel_api_test

    from inspection.team.pettingzoo import InspectionParallelEnv

    env = InspectionParallelEnv(num_deputies=M, obs="all", task="sixdof")
    parallel_api_test(env, num_cycles=100)
    space, action = env.observation_space("deputy_0"), env.action_space("deputy_0")
    assert space.shape == (22 + 6 * (M - 1),) and np.isfinite(space.low).all() and np.isfinite(space.high).all()
    assert action.shape == (6,) and (action.high == np.float32([1, 1, 1, 1e-3, 1e-3, 1e-3])).all()
    observations, infos = env.reset(seed=0)
    assert all(space.contains(o) for o in observations.values()) and "inspected_weight" in infos["deputy_0"]


@pytest.mark.integration
def test_a_team_of_3_six_dof_deputies_trains_and_evaluates_through_the_same_commands(tmp_path):
    run_dir = tmp_path / "run"
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    from conftest import evaluate_briefly, train_one_iteration

    train = train_one_iteration("sixdof", run_dir, REPO, "team=3")
    assert train.returncode == 0, train.stdout[-2000:] + train.stderr[-3000:]
    from inspection.checkpoint import load_policy

    policy = load_policy(run_dir)
    assert policy.composition.env["task"] == "sixdof" and policy.num_deputies == 3 and policy.obs == "sixdof_all"
    assert policy(torch.zeros(2, 3, 22 + 12)).shape == (2, 3, 6)  # each deputy's thrust and torque
    evaluate_briefly(run_dir, tmp_path / "eval", REPO, env)
    (metrics_file,) = run_dir.glob("team_*/metrics.json")
    metrics = json.loads(metrics_file.read_text())
    assert list(metrics["settings"]) == ["off"]  # RTA off (on: tests/test_sixdof_team_filter.py)
    stored = metrics["composition_eval"]["off"]["env"]
    assert stored["task"] == "sixdof" and stored["num_deputies"] == 3 and stored["reward"] == "sixdof"
    episodes = metrics["settings"]["off"]["episodes"]
    for column in ("num_inspected", "inspected_weight", "delta_v", "success", "crash", "deputy_collision",
                   "out_of_bounds", "length", "min_pair_distance"):
        assert len(episodes[column]) == 2, column
    assert episodes["length"] == [8.0, 8.0] and all(0 <= w <= 1 for w in episodes["inspected_weight"])
    for team, deputies in zip(episodes["delta_v"], episodes["deputy_delta_v"]):  # the team's ΔV: its deputies' sum
        assert len(deputies) == 3 and team == pytest.approx(sum(deputies), rel=1e-12)
    assert (run_dir / metrics_file.parent.name / "team_table.md").exists()
