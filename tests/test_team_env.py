"""The env's team layout (docs/teams.md): M = 1 is the flat layout bit for bit; shared inspection; reward terms;
starts; team ends."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from inspection import chief
from inspection.env import GROUP, InspectionEnv
from inspection.rta.cbf import barrier_values

N = 0.001027


def team_start(positions, velocities=None, sun_angle=0.0):
    """A reset tensordict for one team ([1] batch) at the given deputy positions (m) and velocities (m/s)."""
    p = torch.tensor([positions], dtype=torch.float64)
    v = torch.zeros_like(p) if velocities is None else torch.tensor([velocities], dtype=torch.float64)
    return TensorDict(
        {GROUP: TensorDict({"position": p, "velocity": v}, batch_size=[1, p.shape[1]]),
         "sun_angle": torch.full((1, 1), sun_angle, dtype=torch.float64)},
        batch_size=[1],
    )


def step_team(env, td, action):
    td[GROUP, "action"] = torch.as_tensor(action, dtype=torch.float32).reshape(env.batch_size[0], env.num_deputies, 3)
    return env.step(td)["next"]


@pytest.mark.parametrize("M", [1, 2, 3])
@pytest.mark.parametrize("obs", ["none", "all"])
def test_check_env_specs(M, obs):
    env = InspectionEnv(batch_size=[5], num_deputies=M, obs=obs, seed=0)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td[GROUP, "observation"].shape == (5, M, (6 if obs == "none" else 11) + 6 * (M - 1))
    assert env.action_keys == [(GROUP, "action")] and env.reward_keys == [(GROUP, "reward")]
    assert set(env.done_keys) >= {"done", (GROUP, "done")}


@pytest.mark.parametrize("obs,reward", [("all", "paper"), ("none", "paper"), ("all", "act3")])
def test_one_deputy_in_the_group_is_the_flat_layout_bit_for_bit(obs, reward):
    """One class, two layouts: ``num_deputies=1`` (the group at [B, 1]) and None (flat keys) run different code (the
    union over deputies, the broadcast reward, the per-deputy sensor, the sampler's squeeze). The same seed and
    actions (some far outside the box) through 300 steps with auto resets (after truncations and terminations):
    every number of the flat layout is the group's at M = 1."""
    kwargs = dict(obs=obs, reward=reward, max_steps=40, seed=11)
    single = InspectionEnv(batch_size=[16], **kwargs)
    team = InspectionEnv(batch_size=[16], num_deputies=1, **kwargs)
    a, b = single.reset(), team.reset()
    g = torch.Generator().manual_seed(0)
    pairs = {"position": (GROUP, "position"), "velocity": (GROUP, "velocity"),
             "observation": (GROUP, "observation"), "cluster_direction": (GROUP, "cluster_direction"),
             "delta_v": (GROUP, "delta_v"), "reward": (GROUP, "reward")}
    shared = ["sun_angle", "inspected", "num_inspected", "cluster_centers", "step_count", "episode_delta_v",
              "success", "crash", "out_of_bounds", "done", "terminated", "truncated"]
    ends = {"truncated": 0, "terminated": 0}
    for t in range(300):
        action = (torch.rand(16, 3, generator=g) * 2 - 1) * (3.0 if t % 7 == 0 else 0.4)
        a["action"] = action.float()
        b[GROUP, "action"] = action.float().unsqueeze(1)
        out_a, a = single.step_and_maybe_reset(a)
        out_b, b = team.step_and_maybe_reset(b)
        for key in shared:
            assert torch.equal(out_a["next", key], out_b["next", key]), (t, key)
        for key, team_key in pairs.items():
            assert torch.equal(out_a["next", key], out_b[("next", *team_key)].squeeze(1)), (t, key)
        for key in ("position", "observation", "sun_angle"):  # the reset rows too
            other = (GROUP, key) if key != "sun_angle" else key
            assert torch.equal(a[key], b[other].squeeze(1) if key != "sun_angle" else b[other]), (t, key)
        for key in ends:
            ends[key] += int(out_a["next", key].sum())
    assert min(ends.values()) > 0, ends  # both kinds of end, and the resets after them, were compared
    assert single.delta_v_scale.item() == team.delta_v_scale.item()


def _visible_by_hand(position):
    """The points a deputy at ``position`` (3 floats, m) sees, by the horizon test n·c >= r written out."""
    points = chief.inspection_points()
    out = []
    for k in range(points.shape[0]):
        n = points[k] / 10.0
        c = torch.tensor(position, dtype=torch.float64)
        out.append(float(n @ c) >= 10.0)
    return torch.tensor(out)


def test_a_point_seen_only_by_deputy_2_counts_once_for_the_team():
    positions = [[60.0, 0.0, 0.0], [-60.0, 0.0, 0.0], [0.0, 0.0, 60.0]]
    env = InspectionEnv(batch_size=[1], num_deputies=3, obs="all", illumination=False, seed=0)
    td = env.reset(team_start(positions))
    sees = [_visible_by_hand(p) for p in positions]
    union = sees[0] | sees[1] | sees[2]
    only_2 = sees[2] & ~sees[0] & ~sees[1]
    assert only_2.sum() > 0
    assert torch.equal(td["inspected"][0], union)
    assert td["num_inspected"].item() == int(union.sum()) < int(sees[0].sum() + sees[1].sum() + sees[2].sum())
    first = td["first_seen_by"][0]
    assert (first[only_2] == 2).all() and (first[~union] == -1).all()
    assert (first[sees[0]] == 0).all()  # a tie goes to the lower index
    nxt = step_team(env, td, torch.zeros(3, 3))
    # every point is paid once: the first step's team reward is 0.1 per point of the union (no thrust)
    assert nxt[GROUP, "reward"].flatten().tolist() == pytest.approx([0.1 * int(union.sum())] * 3, abs=1e-12)


def _sweep_by_hand(steps: int = 4):
    """Two deputies 30 m off the z axis, 60 m below the chief, rising at 3 m/s (no thrust, no illumination), and
    per step the points each deputy sees at the env's positions by ``_visible_by_hand``: (env's step outputs,
    by-hand sights [2, 99] per step, the reset's first)."""
    env = InspectionEnv(batch_size=[1], num_deputies=2, obs="all", illumination=False, seed=0)
    td = env.reset(team_start([[30.0, 0.0, -60.0], [0.0, 30.0, -60.0]], [[0.0, 0.0, 3.0], [0.0, 0.0, 3.0]]))
    outputs, sights = [td], [torch.stack([_visible_by_hand(p) for p in td[GROUP, "position"][0].tolist()])]
    for _ in range(steps):
        td = step_team(env, td, torch.zeros(2, 3))
        outputs.append(td)
        sights.append(torch.stack([_visible_by_hand(p) for p in td[GROUP, "position"][0].tolist()]))
    return outputs, sights


def test_shared_inspection_on_every_step_is_the_union_of_what_each_deputy_saw():
    """After each step: ``inspected`` is the union over deputies and over the steps so far of the by-hand sights,
    ``num_inspected`` its size, a point new to both deputies in one step counts once in the reward and goes to
    deputy 0, and a point only deputy 1 sees is the team's (and deputy 1's) on a step, not only at the reset."""
    outputs, sights = _sweep_by_hand()
    union = sights[0].any(0)
    first = torch.where(sights[0][0], 0, torch.where(sights[0][1], 1, -1))
    both_new_after_first = only_1_new = 0
    for t in range(1, len(outputs)):
        td, new = outputs[t], sights[t] & ~union
        first = torch.where(first >= 0, first, torch.where(new[0], 0, torch.where(new[1], 1, -1)))
        paid = 0 if t == 1 else int(union.sum())  # the reset's points are paid at the first step
        union = union | sights[t].any(0)
        assert torch.equal(td["inspected"][0], union), t
        assert td["num_inspected"].item() == int(union.sum()), t
        assert torch.equal(td["first_seen_by"][0], first), t
        # no thrust: the paper reward is 0.1 per point new to the team, the same for both deputies
        assert td[GROUP, "reward"].flatten().tolist() == pytest.approx([0.1 * (int(union.sum()) - paid)] * 2, abs=1e-12), t
        both_new_after_first += int((new[0] & new[1]).sum()) if t >= 2 else 0
        only_1_new += int((new[1] & ~new[0]).sum())
    assert both_new_after_first >= 3 and only_1_new >= 3, (both_new_after_first, only_1_new)  # the cases meant


def test_team_reward_sums_the_deputies_delta_v_and_act3_punishes_every_deputy_for_one_crash():
    positions = [[200.0, 0.0, 0.0], [-200.0, 0.0, 0.0]]
    env = InspectionEnv(batch_size=[1], num_deputies=2, illumination=False, seed=0)
    td = env.reset(team_start(positions))
    nxt = step_team(env, td, [[1.0, 0.0, 0.0], [0.0, -0.5, 0.5]])
    n_new = nxt["num_inspected"].item()
    dv = [10 / 12, 10 / 12]  # |u|_1 / m * dt
    expected = 0.1 * n_new - 0.1 * sum(dv)
    assert nxt[GROUP, "reward"].flatten().tolist() == pytest.approx([expected, expected], abs=1e-12)
    assert nxt[GROUP, "delta_v"].flatten().tolist() == pytest.approx(dv, abs=1e-15)
    assert nxt["episode_delta_v"].item() == pytest.approx(sum(dv), abs=1e-15)
    # act3: deputy 0 starts inside the chief's crash radius after one step: both get -1
    act3 = InspectionEnv(batch_size=[1], num_deputies=2, reward="act3", illumination=False, seed=0)
    td = act3.reset(team_start([[10.5, 0.0, 0.0], [-300.0, 0.0, 0.0]], [[-0.5, 0, 0], [0, 0, 0]]))
    nxt = step_team(act3, td, torch.zeros(2, 3))
    assert nxt["crash"].item() and nxt["terminated"].item()
    assert nxt[GROUP, "crash"].flatten().tolist() == [True, False]
    r = nxt[GROUP, "reward"].flatten()
    assert r.tolist() == pytest.approx([0.01 * nxt["num_inspected"].item() - 1.0] * 2, abs=1e-12)


def test_reward_terms_as_a_mapping_for_a_team():
    """Reward terms as data at M = 3: ``{new_point: 0.2, delta_v: 0}`` pays every deputy 0.2 per point new to the
    team, counted here from the ``inspected`` masks (points seen at reset paid at the first step)."""
    B, M = 8, 3
    env = InspectionEnv(batch_size=[B], num_deputies=M, obs="none", reward={"new_point": 0.2, "delta_v": 0.0}, seed=3)
    td = env.reset()
    paid = torch.zeros(B, chief.NUM_POINTS, dtype=torch.bool)
    g = torch.Generator().manual_seed(1)
    later = 0
    for t in range(12):
        td[GROUP, "action"] = (torch.rand(B, M, 3, generator=g) * 2 - 1) * 0.05
        nxt = env.step(td)["next"]
        assert not nxt["done"].any()
        assert (nxt["inspected"] | ~paid).all()  # a point once inspected stays so
        new = (nxt["inspected"] & ~paid).sum(-1).double()
        expected = (0.2 * new).reshape(B, 1, 1).expand(B, M, 1)
        assert torch.allclose(nxt[GROUP, "reward"], expected, rtol=0, atol=1e-12), t
        later += int(new.sum()) if t else 0
        paid, td = nxt["inspected"].clone(), nxt
    assert later > 0  # points new after the first step were paid too


@pytest.mark.parametrize("reward,own", [({"new_point": 0.0, "delta_v": 1.0, "team_delta_v": False}, True),
                                        ({"new_point": 0.0, "delta_v": 1.0, "team_delta_v": True}, False),
                                        ({"new_point": 0.0, "delta_v": 1.0}, False), ("paper", False), ("act3", True)])
def test_a_team_reward_charges_its_delta_v_as_the_team_sum_or_each_deputy_its_own(reward, own):
    """Δv_i = |u_i|_1 / m · dt (m = 12 kg, dt = 10 s) by hand; ``team_delta_v`` true (the default, "paper"): every
    deputy pays Σ_i Δv_i; false ("act3"): deputy i its own."""
    env = InspectionEnv(batch_size=[1], num_deputies=3, illumination=False, reward=reward, seed=0)
    td = env.reset(team_start([[200.0, 0.0, 0.0], [-200.0, 0.0, 0.0], [0.0, 0.0, 200.0]]))
    nxt = step_team(env, td, [[1.0, 0.0, 0.0], [0.0, -0.5, 0.5], [0.25, 0.25, 0.25]])
    dv = [10 / 12, 10 / 12, 7.5 / 12]
    # (per new point, per m/s): act3's adaptive s starts at 1e-3
    terms = {"paper": (0.1, 0.1), "act3": (0.01, 1e-3)}[reward] if isinstance(reward, str) else (0.0, 1.0)
    points = terms[0] * nxt["num_inspected"].item()
    expected = [points - terms[1] * (d if own else sum(dv)) for d in dv]
    assert nxt[GROUP, "reward"].flatten().tolist() == pytest.approx(expected, abs=1e-12)


def test_a_deputy_collision_ends_the_episode_for_the_team():
    env = InspectionEnv(batch_size=[1], num_deputies=3, illumination=False, seed=0)
    # deputies 0 and 1 are 14 m apart, closing at 1 m/s: 10 s later 4 m apart (< 10 m)
    td = env.reset(team_start([[100.0, 7.0, 0.0], [100.0, -7.0, 0.0], [-100.0, 0.0, 0.0]],
                              [[0.0, -0.5, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.0]]))
    assert td["min_pair_distance"].item() == pytest.approx(14.0)
    nxt = step_team(env, td, torch.zeros(3, 3))
    assert nxt["deputy_collision"].item() and nxt["terminated"].item() and nxt["done"].item()
    assert nxt[GROUP, "done"].flatten().tolist() == [True, True, True]
    assert not nxt["crash"].item()
    assert nxt["min_pair_distance"].item() < 10.0


def test_teammates_are_listed_nearest_first_relative_to_the_deputy():
    positions = [[100.0, 0.0, 0.0], [0.0, 300.0, 0.0], [130.0, 0.0, 0.0]]
    velocities = [[0.1, 0.0, 0.0], [0.0, -0.2, 0.0], [0.0, 0.0, 0.3]]
    env = InspectionEnv(batch_size=[1], num_deputies=3, obs="none", seed=0)
    o = env.reset(team_start(positions, velocities))[GROUP, "observation"][0]
    p, v = torch.tensor(positions, dtype=torch.float64), torch.tensor(velocities, dtype=torch.float64)
    # deputy 0: nearest is 2 (30 m), then 1; deputy 1: nearest is 0 (316 m) then 2 (328 m); deputy 2: 0 then 1
    for i, order in ((0, [2, 1]), (1, [0, 2]), (2, [0, 1])):
        expected = [p[i] / 100, v[i] / 0.5]
        for j in order:
            expected += [(p[j] - p[i]) / 100, (v[j] - v[i]) / 0.5]
        assert torch.allclose(o[i], torch.cat(expected), rtol=0, atol=1e-15), i


def test_starts_are_safe_and_at_least_20_m_apart():
    env = InspectionEnv(batch_size=[2000], num_deputies=8, obs="none", seed=4)
    td = env.reset()
    p, v = td[GROUP, "position"], td[GROUP, "velocity"]
    gap = torch.linalg.vector_norm(p.unsqueeze(1) - p.unsqueeze(2), dim=-1) + torch.eye(8) * 1e9
    assert gap.min() >= 20.0
    r = torch.linalg.vector_norm(p, dim=-1)
    assert r.min() >= 50.0 and r.max() <= 100.0
    assert (barrier_values(torch.cat([p, v], -1).reshape(-1, 6)) >= 0).all()
    assert td["min_pair_distance"].min() >= 20.0


def test_partial_reset_renews_only_the_finished_teams():
    env = InspectionEnv(batch_size=[4], num_deputies=2, obs="all", seed=1)
    td = env.reset()
    td = step_team(env, td, torch.zeros(4, 2, 3))
    keep = td[GROUP, "position"].clone()
    td["_reset"] = torch.tensor([[True], [False], [False], [True]])
    out = env.reset(td)
    assert torch.equal(out[GROUP, "position"][1:3], keep[1:3])
    assert not torch.equal(out[GROUP, "position"][0], keep[0])
    assert (out["step_count"][[0, 3]] == 0).all() and (out["step_count"][[1, 2]] == 1).all()


@pytest.mark.parametrize("kwargs,match", [
    ({"num_deputies": 0}, "num_deputies"), ({"num_deputies": 9}, "num_deputies"), ({"num_deputies": True}, "num_deputies"),
    ({"num_deputies": 2.0}, "num_deputies"), ({"start_separation": -1}, "start_separation"),
    ({"start_separation": math.nan}, "start_separation"), ({"collision_distance": 0}, "collision_distance"),
    ({"obs": "al"}, "obs"), ({"batch_size": 0}, "batch_size"),
])
def test_bad_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        InspectionEnv(**kwargs)


def test_bad_actions_and_starts_are_named_and_change_nothing():
    env = InspectionEnv(batch_size=[2], num_deputies=2, seed=0)
    td = env.reset()
    before = td[GROUP, "position"].clone()
    td[GROUP, "action"] = torch.tensor([[[0.0, math.nan, 0.0], [0, 0, 0]], [[0, 0, 0], [0, 0, 0]]])
    with pytest.raises(ValueError, match=r"finite; \[team, deputy\] \[\[0, 0\]\]"):
        env.step(td)
    assert torch.equal(td[GROUP, "position"], before)
    td[GROUP, "action"] = torch.zeros(2, 2, 2)
    with pytest.raises(ValueError, match="shape"):
        env._step(td)
    bad = team_start([[60.0, 0.0, 0.0], [0.0, 60.0, math.inf]])
    with pytest.raises(ValueError, match="finite"):
        InspectionEnv(batch_size=[1], num_deputies=2).reset(bad)
    with pytest.raises(ValueError, match="shape"):
        InspectionEnv(batch_size=[1], num_deputies=3).reset(team_start([[60.0, 0, 0], [0, 60.0, 0]]))
