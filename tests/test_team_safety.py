"""The team filter on the team env's action path (inspection.team.transforms.TeamSafetyFilter)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from inspection.env import GROUP, InspectionEnv
from inspection.team.rollout import run_team_episodes
from inspection.team.transforms import TeamSafetyFilter
from inspection.transforms import observation_norm


def toward_teammate(magnitude: float):
    """Each deputy pushed at ``magnitude`` toward its nearest teammate and toward the chief (the issue's adversary)."""
    def policy(td):
        p = td[GROUP, "position"]
        gap = p.unsqueeze(2) - p.unsqueeze(1)  # [B, i, j, 3] = p_i - p_j
        d = gap.norm(dim=-1) + torch.eye(p.shape[1], dtype=p.dtype) * 1e12
        nearest = d.argmin(-1)
        to_mate = -torch.take_along_dim(gap, nearest[..., None, None].expand(-1, -1, 1, 3), dim=2).squeeze(2)
        u = magnitude * (to_mate / to_mate.norm(dim=-1, keepdim=True) - p / p.norm(dim=-1, keepdim=True))
        td[GROUP, "action"] = u.to(torch.float32)
        return td
    return policy


def team(M, filtered, mode="decentralized", B=8, dt=0.2, steps=1500, seed=0):
    base = InspectionEnv(batch_size=[B], num_deputies=M, obs="none", dt=dt, max_steps=steps, seed=seed)
    chain = ([TeamSafetyFilter(mode)] if filtered else []) + [observation_norm(group=GROUP)]
    return TransformedEnv(base, Compose(*chain))


@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_check_env_specs_with_the_filter(mode):
    check_env_specs(team(3, True, mode, B=4), seed=0)


def collision_course(env):
    """Start ``env`` (B = 2 teams of 3) on a collision course: deputies 0 and 1 are 30 m apart, 60 m from the chief;
    the second team's are closing at 0.5 m/s."""
    p = torch.tensor([[60.0, 0.0, 0.0], [60.0, 30.0, 0.0], [60.0, -45.0, 10.0]], dtype=torch.float64)
    v = torch.tensor([[0.0, 0.25, 0.0], [0.0, -0.25, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    start = TensorDict({GROUP: TensorDict({"position": torch.stack([p, p]), "velocity": torch.stack([0 * v, v])},
                                          batch_size=[2, 3]),
                        "sun_angle": torch.zeros(2, 1, dtype=torch.float64)}, batch_size=[2])
    env.reset = lambda *args, **kwargs: TransformedEnv.reset(env, start)
    return env


@pytest.mark.integration
@pytest.mark.parametrize("mode,magnitude", [("decentralized", 1.0), ("decentralized", 1e12), ("centralized", 1e12)])
def test_the_filter_holds_a_collision_course_at_10_m(mode, magnitude):
    """M = 3, 0.2 s steps, 30 s: unfiltered the push collides both teams; filtered no sample comes within 10 m of a
    teammate or of the chief."""
    crashed, _ = run_team_episodes(toward_teammate(magnitude), collision_course(team(3, False, B=2, steps=150)))
    assert crashed["deputy_collision"].tolist() == [1.0, 1.0]
    metrics, _ = run_team_episodes(toward_teammate(magnitude), collision_course(team(3, True, mode, B=2, steps=150)))
    assert metrics["deputy_collision"].sum() == 0 and metrics["crash"].sum() == 0
    assert metrics["min_pair_distance"].min() >= 10.0 and metrics["min_chief_distance"].min() >= 10.0
    assert metrics["length"].tolist() == [150.0, 150.0]


@pytest.mark.slow
@pytest.mark.parametrize("mode,magnitude", [("decentralized", 1.0), ("centralized", 1e12)])
def test_the_filter_holds_random_teams_at_10_m_where_the_adversary_collides(mode, magnitude):
    """M = 3, 0.2 s steps, 100 s: unfiltered the push collides (in most teams: where the pushes toward the chief and
    toward the teammate cancel, a team coasts); filtered no sample comes within 10 m of a teammate or of the chief.
    (benchmarks/team_filter_closed_loop.py: M = 2, 3, 5, 200 episodes of 2000 s.)"""
    crashed, _ = run_team_episodes(toward_teammate(magnitude), team(3, False, B=6, steps=500))
    assert (crashed["deputy_collision"] + crashed["crash"]).clamp_max(1).sum() >= 4
    metrics, _ = run_team_episodes(toward_teammate(magnitude), team(3, True, mode, B=6, steps=500))
    assert metrics["deputy_collision"].sum() == 0 and metrics["crash"].sum() == 0
    assert metrics["min_pair_distance"].min() >= 10.0 and metrics["min_chief_distance"].min() >= 10.0
    assert metrics["rta_intervention_rate"].min() > 0


def test_the_rollout_keeps_the_policy_action_and_the_env_gets_the_filtered_one():
    env = team(2, True, B=3, dt=10.0, steps=5)
    td = env.reset()
    td = toward_teammate(5.0)(td)
    raw = td[GROUP, "action"].clone()
    out = env.step(td)
    assert torch.equal(out[GROUP, "action"], raw)
    nxt = out["next"]
    assert torch.equal(nxt[GROUP, "action_desired"], raw.double())
    applied = nxt[GROUP, "action_applied"]
    assert applied.abs().max() <= 1.0
    # the env's Δv is that of the applied (filtered) thrust, not of the raw command
    expected = applied.float().double().abs().sum(-1, keepdim=True) / 12.0 * 10.0
    assert torch.allclose(nxt[GROUP, "delta_v"], expected, rtol=1e-6)
    assert nxt[GROUP, "rta_intervened"].all()
