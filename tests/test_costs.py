"""The per-constraint costs the env reports beside the reward (docs/training.md#costs): zero inside every row, the
rows' violation elsewhere, against h1..h6 and the pair barrier rebuilt here from docs/filter.md and docs/teams.md."""

import math

import pytest
import torch
from tensordict import TensorDict

from inspection.constants import GROUP
from inspection.dynamics import MEAN_MOTION
from inspection.env import InspectionEnv

A_MAX = 0.0781151463  # m/s², docs/filter.md "Constants"
R_C, R_MAX, V_MAX, NU0, NU1 = 10.0, 1000.0, 1.0, 0.2, 2 * MEAN_MOTION
R_PAIR = 10.0  # two deputy radii, docs/teams.md


def signed_root(gap, a):
    return math.copysign(math.sqrt(2 * a * abs(gap)), gap)


def rows(p, v):
    """h1..h6 of docs/filter.md's table at one state, in plain floats."""
    d = math.sqrt(sum(x * x for x in p))
    v_r = sum(a * b for a, b in zip(p, v)) / d
    speed = math.sqrt(sum(x * x for x in v) + 1e-5)
    return [signed_root(d - R_C, A_MAX) + v_r, signed_root(R_MAX - d, A_MAX) - v_r,
            NU0 + NU1 * math.sqrt(d * d + 1e-5) - speed, *(V_MAX**2 - x * x for x in v)]


def pair_row(p_i, v_i, p_j, v_j):
    dp = [a - b for a, b in zip(p_i, p_j)]
    dv = [a - b for a, b in zip(v_i, v_j)]
    d = math.sqrt(sum(x * x for x in dp))
    return signed_root(d - R_PAIR, 2 * A_MAX) + sum(a * b for a, b in zip(dp, dv)) / d


def violation(h):
    return [max(0.0, -x) for x in h]


# (position m, velocity m/s): inside every row; then states outside some
INSIDE = [((60.0, 0.0, 0.0), (0.01, 0.02, 0.0)), ((0.0, -300.0, 400.0), (0.3, -0.2, 0.1))]
OUTSIDE = [((5.0, 0.0, 0.0), (-0.5, 0.0, 0.0)),  # in the chief's sphere, closing, too fast for it: h1, h3
           ((0.0, 1100.0, 0.0), (0.0, 1.5, 0.2)),  # beyond r_max, y too fast: h2, h5
           ((30.0, 40.0, 0.0), (1.2, -1.1, 0.9))]  # too fast for the distance and on x, y: h3, h4, h5


def start(states, team: bool):
    p = torch.tensor([s[0] for s in states], dtype=torch.float64)
    v = torch.tensor([s[1] for s in states], dtype=torch.float64)
    if team:  # the given deputies as one team
        group = TensorDict({"position": p[None], "velocity": v[None]}, batch_size=[1, len(states)])
        return TensorDict({GROUP: group, "sun_angle": torch.zeros(1, 1, dtype=torch.float64)}, batch_size=[1])
    return TensorDict({"position": p, "velocity": v, "sun_angle": torch.zeros(len(states), 1, dtype=torch.float64)},
                      batch_size=[len(states)])


def test_one_deputy_costs_are_zero_inside_and_the_violation_outside():
    states = INSIDE + OUTSIDE
    td = InspectionEnv(batch_size=[len(states)], obs="none", seed=0, costs=True).reset(start(states, team=False))
    expected = torch.tensor([violation(rows(p, v)) for p, v in states], dtype=torch.float64)
    assert td["cost"].shape == (len(states), 6)
    assert (td["cost"][: len(INSIDE)] == 0).all()
    assert (expected[len(INSIDE):] > 0).sum() == 7  # the rows named beside OUTSIDE
    torch.testing.assert_close(td["cost"], expected, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(td["cost_total"], expected.sum(-1, keepdim=True), rtol=1e-9, atol=1e-12)


def test_the_cost_is_that_of_the_state_a_step_reaches():
    env = InspectionEnv(batch_size=[len(OUTSIDE)], obs="none", seed=0, costs=True)
    td = env.reset(start(OUTSIDE, team=False))
    td["action"] = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    out = env.step(td)["next"]
    expected = [violation(rows(p.tolist(), v.tolist())) for p, v in zip(out["position"], out["velocity"])]
    torch.testing.assert_close(out["cost"], torch.tensor(expected, dtype=torch.float64), rtol=1e-9, atol=1e-12)


def test_fresh_starts_cost_nothing():
    td = InspectionEnv(batch_size=[256], obs="none", seed=3, costs=True).reset()  # starts are drawn inside every row
    assert (td["cost"] == 0).all() and (td["cost_total"] == 0).all()


@pytest.mark.parametrize("M", [1, 3])
def test_a_team_s_costs_hold_its_own_rows_and_its_pair_rows(M):
    # deputies 0 and 1 6 m apart and closing (their pair row violated), deputy 2 far from both and too fast
    deputies = [((60.0, 0.0, 0.0), (-0.05, 0.0, 0.0)), ((60.0, 6.0, 0.0), (0.0, -0.1, 0.0)),
                ((0.0, 300.0, 0.0), (0.0, 0.0, 1.3))][:M]
    td = InspectionEnv(batch_size=[1], obs="none", num_deputies=M, seed=0, costs=True).reset(start(deputies, team=True))
    cost = td[GROUP, "cost"][0]
    assert cost.shape == (M, 6 + M - 1)
    pairs = [[violation([pair_row(*deputies[i], *deputies[j])])[0] for j in range(M) if j != i] for i in range(M)]
    expected = torch.tensor([violation(rows(*deputies[i])) + pairs[i] for i in range(M)], dtype=torch.float64)
    if M == 3:
        assert pairs[0][0] > 0 and pairs[1][0] == pairs[0][0] and pairs[0][1] == pairs[2][0] == 0
        assert expected[2, 5] > 0 and (expected[:2, :6] == 0).all()
    torch.testing.assert_close(cost, expected, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(td[GROUP, "cost_total"][0], expected.sum(-1, keepdim=True), rtol=1e-9, atol=1e-12)
    own, pair_once = expected[:, :6].sum(), sum(pairs[i][j - 1] for i in range(M) for j in range(i + 1, M))
    torch.testing.assert_close(td["cost_total"][0], (own + pair_once).reshape(1), rtol=1e-9, atol=1e-12)


def test_the_envs_value_only_costs_equal_the_filters_barriers():
    """The env's fast path (values, no gradients) against the filter's own CBF objects, on states far out, at the
    boundaries and near the chief's centre (the floors)."""
    from inspection.rta.cbf import (DeputyCollision, PlaneKeepOut, _pair_violations, barriers, paper_cbfs,
                                    violations)

    g = torch.Generator().manual_seed(5)
    state = torch.cat([torch.randn(4000, 6, dtype=torch.float64, generator=g) * torch.tensor([300.0] * 3 + [2.0] * 3,
                       dtype=torch.float64), torch.tensor([[10.0, 0, 0, 0, 0, 0], [0, 0, 0, 1, 1, 1],
                                                           [1000.0, 0, 0, 1.0, 0, 0], [1e-12, 0, 0, 0, 0, 0]],
                                                          dtype=torch.float64)])
    assert torch.allclose(violations(state), barriers(state, paper_cbfs())[0].neg().clamp_min(0.0),
                          rtol=1e-13, atol=1e-13)
    pair = DeputyCollision(name="deputy_collision", alpha_linear=0.01, alpha_cubic=0.001)
    assert torch.allclose(_pair_violations(state), pair.value_and_gradient(state)[0].neg().clamp_min(0.0),
                          rtol=1e-13, atol=1e-13)
    # the filter's value-only path (a step past an episode's end, a reset) is its full path's h, bit for bit
    for cbf in (*paper_cbfs(), pair, PlaneKeepOut("plane", 0.01, 0.001, normal=(1.0, 2.0, -2.0), offset=5.0)):
        assert torch.equal(cbf.value(state), cbf.value_and_gradient(state)[0]), cbf.name
    h, none = barriers(state, paper_cbfs(), gradient=False)
    assert none is None and torch.equal(h, barriers(state, paper_cbfs())[0])


def test_the_costs_are_there_only_when_asked_for_and_lagrangian_asks():
    from inspection.runs import register_resolvers
    from inspection.schema import env_keywords

    for M in (None, 2):
        keys = set(InspectionEnv(batch_size=[2], obs="none", num_deputies=M, seed=0).rollout(2).keys(True, True))
        assert not [k for k in keys if "cost" in str(k)], keys
    register_resolvers()
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"env": {"dt": 10.0}, "learn": {"way": "lagrangian"}})
    assert env_keywords(cfg) == {"dt": 10.0, "costs": True}
    assert env_keywords(OmegaConf.merge(cfg, {"learn": {"way": "env"}})) == {"dt": 10.0}
    with pytest.raises(ValueError, match="costs must be one of"):
        InspectionEnv(batch_size=[1], costs="yes")
