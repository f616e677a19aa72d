"""The team filter on the team env's action path (inspection.rta.transform.SafetyFilter on a team env)."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from inspection.env import GROUP, InspectionEnv
from inspection.rollout import run_episodes
from inspection.rta.transform import SafetyFilter
from inspection.transforms import observation_norm


def toward_teammate(magnitude: float):
    """Each deputy pushed at ``magnitude`` toward its nearest teammate and toward the chief (the issue's adversary)."""
    def push(p):
        gap = p.unsqueeze(2) - p.unsqueeze(1)  # [B, i, j, 3] = p_i - p_j
        d = gap.norm(dim=-1) + torch.eye(p.shape[1], dtype=p.dtype) * 1e12
        nearest = d.argmin(-1)
        to_mate = -torch.take_along_dim(gap, nearest[..., None, None].expand(-1, -1, 1, 3), dim=2).squeeze(2)
        u = magnitude * (to_mate / to_mate.norm(dim=-1, keepdim=True) - p / p.norm(dim=-1, keepdim=True))
        return u.to(torch.float32)
    return TensorDictModule(push, in_keys=[(GROUP, "position")], out_keys=[(GROUP, "action")])


def team(M, filtered, mode="decentralized", B=8, dt=0.2, steps=1500, seed=0):
    base = InspectionEnv(batch_size=[B], num_deputies=M, obs="none", dt=dt, max_steps=steps, seed=seed)
    chain = ([SafetyFilter(mode=mode)] if filtered else []) + [observation_norm(group=GROUP)]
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
    crashed, _ = run_episodes(toward_teammate(magnitude), collision_course(team(3, False, B=2, steps=150)))
    assert crashed["deputy_collision"].tolist() == [1.0, 1.0]
    metrics, _ = run_episodes(toward_teammate(magnitude), collision_course(team(3, True, mode, B=2, steps=150)))
    assert metrics["deputy_collision"].sum() == 0 and metrics["crash"].sum() == 0
    assert metrics["min_pair_distance"].min() >= 10.0 and metrics["min_chief_distance"].min() >= 10.0
    assert metrics["length"].tolist() == [150.0, 150.0]


@pytest.mark.slow
@pytest.mark.parametrize("mode,magnitude", [("decentralized", 1.0), ("centralized", 1e12)])
def test_the_filter_holds_random_teams_at_10_m_where_the_adversary_collides(mode, magnitude):
    """M = 3, 0.2 s steps, 100 s: unfiltered the push collides (in most teams: where the pushes toward the chief and
    toward the teammate cancel, a team coasts); filtered no sample comes within 10 m of a teammate or of the chief.
    (benchmarks/team_filter_closed_loop.py: M = 2, 3, 5, 200 episodes of 2000 s.)"""
    crashed, _ = run_episodes(toward_teammate(magnitude), team(3, False, B=6, steps=500))
    assert (crashed["deputy_collision"] + crashed["crash"]).clamp_max(1).sum() >= 4
    metrics, _ = run_episodes(toward_teammate(magnitude), team(3, True, mode, B=6, steps=500))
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


def pushed_team(M: int, B: int = 16, seed: int = 3):
    """A team env's reset [B] with actions of up to 5 N toward the chief and a teammate (the filter intervenes)."""
    env = InspectionEnv(batch_size=[B], num_deputies=M, obs="none", seed=seed)
    td = toward_teammate(5.0)(env.reset()) if M > 1 else env.reset()
    if M == 1:
        p = td[GROUP, "position"]
        td[GROUP, "action"] = (-5.0 * p / p.norm(dim=-1, keepdim=True)).to(torch.float32)
    return env, td


@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_on_a_team_env_the_one_filter_gives_team_rtas_answers(mode):
    """SafetyFilter on a team of 3 (the agent group's keys) writes what an independent TeamRTA call on the same
    states and actions returns, bit for bit: the applied action (the env receives it as float32), the interventions,
    the infeasible flags, each deputy's six h and the pair barriers."""
    from inspection.rta.team import TeamRTA

    env, td = pushed_team(3)
    states = torch.cat([td[GROUP, "position"], td[GROUP, "velocity"]], -1)
    u = td[GROUP, "action"].to(torch.float64)
    expected = TeamRTA(mode, discrete_dt=10.0)(states, u)
    filtered = TransformedEnv(env, SafetyFilter(mode=mode, discrete_dt=10.0))
    sent = filtered.transform._inv_call(td.clone())  # what the base env receives
    out = filtered.step(td.clone())["next"]
    assert torch.equal(out[GROUP, "action_applied"], expected["action"])
    assert torch.equal(sent[GROUP, "action"], expected["action"].to(torch.float32))
    assert torch.equal(out[GROUP, "rta_intervened"][..., 0], expected["intervened"])
    assert torch.equal(out["rta_infeasible"][:, 0], expected["infeasible"])
    assert torch.equal(out[GROUP, "h"], expected["h"]) and torch.equal(out["h_pair"], expected["h_pair"])
    assert expected["intervened"].float().mean() > 0.3  # the pushes are filtered: not a pass-through


@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_a_team_past_its_episodes_end_is_not_filtered_and_the_others_are_as_alone(mode):
    """Teams that the step's input marks past_end (a rollout stepping on until every episode is over): zero thrust, no
    flags, h and h_pair NaN (not computed: nothing reads them); the others get what TeamRTA gives the whole
    batch: bit for bit decentralized, within 1e-12 N centralized (its joint QP's batched algebra rounds by batch)."""
    from inspection.rta.team import TeamRTA

    env, td = pushed_team(3)
    done = torch.zeros(16, 1, dtype=torch.bool)
    done[[1, 5, 6]] = True
    td["past_end"] = done
    states = torch.cat([td[GROUP, "position"], td[GROUP, "velocity"]], -1)
    expected = TeamRTA(mode)(states, td[GROUP, "action"].to(torch.float64))
    out = TransformedEnv(env, SafetyFilter(mode=mode)).step(td.clone())["next"]
    run, end = ~done[:, 0], done[:, 0]
    same = torch.equal if mode == "decentralized" else lambda a, b: torch.allclose(a, b, rtol=0, atol=1e-12)
    assert same(out[GROUP, "action_applied"][run], expected["action"][run])
    assert torch.equal(out[GROUP, "rta_intervened"][run, ..., 0], expected["intervened"][run])
    assert torch.equal(out[GROUP, "h"][run], expected["h"][run])
    assert torch.equal(out["h_pair"][run], expected["h_pair"][run])
    assert torch.equal(out[GROUP, "action_applied"][end], torch.zeros(3, 3, 3, dtype=torch.float64))
    assert not out[GROUP, "rta_intervened"][end].any() and not out["rta_infeasible"][end].any()
    assert out[GROUP, "h"][end].isnan().all() and out["h_pair"][end].isnan().all()
    assert expected["intervened"][end].any()  # a filtered step would have moved them


def test_a_team_of_one_is_the_single_filter():
    """M = 1 of a team (either mode) filters as the single deputy's SafetyFilter on the flat keys, bit for bit."""
    from tensordict import TensorDict

    _, td = pushed_team(1)
    flat = TensorDict({"position": td[GROUP, "position"][:, 0], "velocity": td[GROUP, "velocity"][:, 0],
                       "action": td[GROUP, "action"][:, 0]}, batch_size=td.batch_size)
    single = SafetyFilter(discrete_dt=10.0)._inv_call(flat)
    assert single["rta_intervened"].float().mean() > 0.3
    for mode in ("decentralized", "centralized"):
        team = SafetyFilter(mode=mode, discrete_dt=10.0)._inv_call(td.clone())
        assert torch.equal(team[GROUP, "action_applied"][:, 0], single["action_applied"])
        assert torch.equal(team[GROUP, "action"][:, 0], single["action"])
        assert torch.equal(team[GROUP, "rta_intervened"][:, 0], single["rta_intervened"])
        assert torch.equal(team["rta_infeasible"], single["rta_infeasible"])
        assert torch.equal(team[GROUP, "h"][:, 0], single["h"])


def test_the_single_filters_options_are_refused_on_a_team_by_name():
    _, td = pushed_team(2, B=2)
    with pytest.raises(ValueError, match="solver='qpth' is the single filter's backend"):
        SafetyFilter(solver="qpth")._inv_call(td.clone())
    from inspection.rta.filter import InspectionRTA

    with pytest.raises(ValueError, match="needs rta=TeamRTA"):
        SafetyFilter(rta=InspectionRTA())._inv_call(td.clone())


def test_the_filter_settings_of_one_deputy_and_of_a_team():
    """off | on | decentralized | centralized: for one deputy each is off or on (its filter has no mode), for a team
    off or a mode (on: the configured one); each evaluated once, in order."""
    from inspection.rta.transform import resolved_settings

    assert resolved_settings(["off", "on"]) == ["off", "on"]
    assert resolved_settings(["off", "decentralized", "centralized"]) == ["off", "on"]
    assert resolved_settings(["centralized", "off"], "decentralized") == ["centralized", "off"]
    assert resolved_settings(["off", "on", "centralized"], "decentralized") == ["off", "decentralized", "centralized"]
    assert resolved_settings(["on", "centralized"], "centralized") == ["centralized"]
    with pytest.raises(ValueError, match="rta_settings must list some of"):
        resolved_settings(["maybe"])
