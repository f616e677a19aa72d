"""rta=on for a team of 6-DOF deputies (docs/teams.md, "Six degrees of freedom"): ``SixDofRTA(team=TeamRTA)`` flown
inside the team env's hold. Checked by an adversarial closed loop through the env whose states the test's own
geometry checks (with the filter off the same commands break every limit), the env's team step against a hand-rolled
hold, each deputy far from its teammates against the single 6-DOF filter, the pair row against finite differences of
the pair barrier (written here) along the flow with the thrust rotated by R(q), the refusals, and the train and
evaluate entry points."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from test_attitude_filter_env import KEEP_OUT, N_MEAN, RATE_MAX, body_to_hill, closed_loop, sun

from inspection import attitude, dynamics
from inspection.env import GROUP
from inspection.factory import make_env
from inspection.rta import InspectionRTA
from inspection.rta.attitude import start_attitudes
from inspection.rta.hold import FILTER_DT, hold_params
from inspection.rta.sixdof import SixDofRTA, turn_rate
from inspection.rta.team import TeamRTA
from inspection.rta.transform import safety_filter_of

REPO = Path(__file__).resolve().parents[1]
F64 = torch.float64
RTA_ON = {"_target_": "inspection.rta.transform.SafetyFilter"}
PAIR_RADIUS = 10.0  # m: two deputies' radii, the env's collision distance
STATE_KEYS = ("position", "velocity", "quaternion", "angular_velocity")
LIMITS = ("rate", "sun_cone", "chief", "pair", "axis_speed", "speed_distance")


def team_env(B: int, filtered: bool, max_steps: int = 1223, seed: int = 0, **rta):
    return make_env("sixdof_none", B, env={"task": "sixdof", "num_deputies": 3, "max_steps": max_steps},
                    transforms=[{**RTA_ON, "enabled": filtered, **rta}], seed=seed)


def close_start(env, seed: int) -> TensorDict:
    """B teams of 3 at rest near every limit at once: in odd teams a triangle of side 12.1 m whose centre is 18 to 40
    m from the chief, in even ones 120° apart around the chief, each 14 to 30 m from it; the cameras outside the
    Sun's cone, the rates up to 0.2°/s."""
    B = env.batch_size[0]
    g = torch.Generator().manual_seed(seed)
    drawn = env.reset()
    unit = lambda x: torch.nn.functional.normalize(x, dim=-1)  # noqa: E731
    e_a = unit(torch.randn(B, 1, 3, dtype=F64, generator=g))
    e_b = unit(torch.linalg.cross(e_a, torch.randn(B, 1, 3, dtype=F64, generator=g), dim=-1))
    angle = 2 * math.pi * torch.arange(3, dtype=F64)[:, None] / 3
    spread = torch.cos(angle) * e_a + torch.sin(angle) * e_b  # [B, 3, 3]: unit, 120° apart
    triangle = e_b.cross(e_a, dim=-1) * (18 + 22 * torch.rand(B, 1, 1, dtype=F64, generator=g)) + 7.0 * spread
    around = spread * (14 + 16 * torch.rand(B, 3, 1, dtype=F64, generator=g))
    odd = (torch.arange(B) % 2 == 1)[:, None, None]
    deputies = {"position": torch.where(odd, triangle, around), "velocity": torch.zeros(B, 3, 3, dtype=F64),
                "quaternion": start_attitudes(drawn["sun_angle"], g, (B, 3)),
                "angular_velocity": 0.0035 * (2 * torch.rand(B, 3, 3, dtype=F64, generator=g) - 1)}
    return TensorDict({GROUP: TensorDict(deputies, batch_size=[B, 3]), "sun_angle": drawn["sun_angle"],
                       "priority": drawn["priority"]}, batch_size=[B])


def adversary(td, axis: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """[B, 3, 6], body axes: ``scale`` × (thrust toward the chief in even teams, toward the nearest teammate in odd
    ones; torque about each deputy's fixed ``axis`` for deputies 0 and 2, the one that turns the boresight toward the
    Sun for deputy 1)."""
    p, q = td[GROUP, "position"].to(F64), td[GROUP, "quaternion"].to(F64)
    R = body_to_hill(q)
    offset = p[:, None] - p[:, :, None]  # [B, i, j, 3]: p_j - p_i
    distance = offset.norm(dim=-1) + torch.eye(3, dtype=F64) * 1e9
    nearest = offset.gather(2, distance.argmin(-1)[..., None, None].expand(-1, -1, 1, 3))[:, :, 0]
    odd = (torch.arange(p.shape[0]) % 2 == 1)[:, None, None]
    toward = torch.nn.functional.normalize(torch.where(odd, nearest, -p), dim=-1)
    thrust = (R.transpose(-1, -2) @ toward[..., None])[..., 0]
    sun_body = (R.transpose(-1, -2) @ sun(td["sun_angle"].to(F64))[:, None, :, None])[..., 0]
    e1 = torch.tensor([1.0, 0.0, 0.0], dtype=F64).expand_as(sun_body)
    turn = torch.nn.functional.normalize(torch.linalg.cross(e1, sun_body, dim=-1), dim=-1)
    torque = torch.where((torch.arange(3) == 1)[None, :, None], turn, axis)
    return scale * torch.cat([thrust, torque], -1)


def fly(env, steps: int, seed: int = 0):
    """The adversary's closed loop from ``close_start``: the states after each step [T, B, 3, ...], the Sun angle
    [T, B, 1], ``alive`` [T, B] (the step began in a running episode) and the filter's flags [T, B, ...]."""
    td = env.reset(close_start(env, seed))
    B = td.batch_size[0]
    g = torch.Generator().manual_seed(seed + 1)
    axis = torch.nn.functional.normalize(torch.randn(B, 3, 3, dtype=F64, generator=g), dim=-1)
    scale = torch.full((B, 3, 1), 1e3, dtype=F64)
    scale[0, 0] = 1e300  # a huge command is clipped and filtered like the box's edge
    keys = {**{k: (GROUP, k) for k in STATE_KEYS}, "sun_angle": "sun_angle"}
    flags = {"rta_intervened": (GROUP, "rta_intervened"), "rta_infeasible": "rta_infeasible"}
    return closed_loop(env, td, lambda td: td.set((GROUP, "action"), adversary(td, axis, scale)), steps, keys, flags)


def violations(trace: dict, alive: torch.Tensor) -> dict:
    """Counts over the live samples (a team's sample: any deputy's): a body rate above the limit, a boresight inside
    the Sun's 30° cone, a deputy inside the chief's 10 m or within 10 m of a teammate, a speed over 1 m/s on an axis
    or over 0.2 + 2n‖p‖ m/s."""
    boresight = body_to_hill(trace["quaternion"])[..., :, 0]
    angle = torch.arccos((boresight * sun(trace["sun_angle"])[:, :, None]).sum(-1).clamp(-1, 1))
    p, v = trace["position"], trace["velocity"]
    distance = p.norm(dim=-1)
    pair = (p[:, :, :, None] - p[:, :, None]).norm(dim=-1) + torch.eye(3, dtype=F64) * 1e9
    tests = {"rate": trace["angular_velocity"].abs().amax(-1) > RATE_MAX + 1e-12,
             "sun_cone": angle < KEEP_OUT,
             "chief": distance < 10.0,
             "pair": pair.amin(-1) < PAIR_RADIUS,
             "axis_speed": v.abs().amax(-1) > 1.0 + 1e-9,
             "speed_distance": v.norm(dim=-1) > 0.2 + 2 * N_MEAN * distance + 1e-3}
    return {k: int((t.any(-1) & alive).sum()) for k, t in tests.items()}


def test_the_filtered_team_holds_every_limit_where_the_unfiltered_one_breaks_them():
    """6 teams of 3 near every limit, 8 steps of the adversary (thrust toward the chief or the nearest teammate, full
    torque about a fixed axis or toward the Sun; one command 1e300): rta=on breaks no limit of any deputy at any step,
    intervening, never infeasible; rta=off at the same commands breaks each limit."""
    steps = 8
    trace, alive, flags = fly(team_env(6, True, steps), steps)
    assert violations(trace, alive) == {k: 0 for k in LIMITS}
    assert alive.all() and flags["rta_intervened"].all() and not flags["rta_infeasible"].any()
    trace, alive, _ = fly(team_env(6, False, steps), steps)
    broken = violations(trace, alive)
    assert all(broken[k] > 0 for k in LIMITS), broken


def test_the_env_s_team_step_is_the_hand_rolled_filtered_hold():
    """One step of 5 filtered teams of 3 against 20 hand-rolled sub-steps (the team's SixDofRTA on [B, 3, 13], then
    ``attitude.step`` for 0.5 s, the Sun advanced): the state bit for bit, each deputy's ΔV the sub-steps'
    (|ux| + |uy| + |uz|)·0.5/m, the applied command their mean, the flags at any sub-step, h and h_pair at the first."""
    env = team_env(5, True, seed=3)
    start = close_start(env, 7)
    start[GROUP, "angular_velocity"][2, 0] = torch.tensor([1.1 * RATE_MAX, 0.0, 0.0])  # braked early in the hold only
    td = env.reset(start)
    g = torch.Generator().manual_seed(4)
    action = torch.cat([2 * torch.rand(5, 3, 3, generator=g, dtype=F64) - 1,
                        2e-3 * torch.rand(5, 3, 3, generator=g, dtype=F64) - 1e-3], -1)
    action[0, 0], action[1] = 1e300, adversary(td, torch.tensor([0.0, 0.0, 1.0], dtype=F64), 1.0)[1]
    action[2, 0] = 0.0
    state = torch.cat([td[GROUP, k].to(F64) for k in STATE_KEYS], -1)
    theta = td["sun_angle"].to(F64)
    td[GROUP, "action"] = action
    nxt = env.step(td)["next"]
    params = hold_params(FILTER_DT, turn_rate(SixDofRTA().params))
    rta = SixDofRTA(InspectionRTA(params), team=TeamRTA("decentralized", params))
    s, a, applied, first = state, theta, [], None
    intervened, infeasible = torch.zeros(5, 3, dtype=torch.bool), torch.zeros(5, dtype=torch.bool)
    delta_v = torch.zeros(5, 3, dtype=F64)
    for _ in range(round(10.0 / FILTER_DT)):
        out = rta(s, action, a)
        first = out if first is None else first
        applied.append(out["action"])
        delta_v = delta_v + out["action"][..., :3].abs().sum(-1) / dynamics.MASS * FILTER_DT
        intervened, infeasible = intervened | out["intervened"], infeasible | out["infeasible"]
        s, a = attitude.step(s, out["action"], FILTER_DT), a + dynamics.MEAN_MOTION * FILTER_DT
    assert torch.equal(torch.cat([nxt[GROUP, k] for k in STATE_KEYS], -1), s)
    assert torch.equal(nxt["sun_angle"], theta + dynamics.MEAN_MOTION * 10.0)
    assert torch.allclose(nxt[GROUP, "delta_v"][..., 0], delta_v, rtol=1e-13, atol=0)
    assert torch.allclose(nxt[GROUP, "action_applied"], torch.stack(applied).mean(0), rtol=0, atol=1e-15)
    assert torch.equal(nxt[GROUP, "rta_intervened"][..., 0], intervened) and intervened[0, 0] and intervened[1].all()
    assert intervened[2, 0] and not out["intervened"][2, 0]
    assert torch.equal(nxt["rta_infeasible"][:, 0], infeasible)
    assert torch.equal(nxt[GROUP, "h"], first["h"]) and torch.equal(nxt["h_pair"], first["h_pair"])
    assert torch.equal(nxt[GROUP, "action_desired"], action)
    # the pair barrier of the state read, by hand: √(4 a_max (d − R)) + Δp·Δv/d (the start is at rest)
    d = (state[:, :, None, :3] - state[:, None, :, :3]).norm(dim=-1)
    a_max = dynamics.U_MAX / dynamics.MASS - 3 * N_MEAN**2 * 1000 - 2 * N_MEAN * 1.0
    off = ~torch.eye(3, dtype=torch.bool)
    torch.testing.assert_close(nxt["h_pair"][:, off], (4 * a_max * (d[:, off] - PAIR_RADIUS)).sqrt(), rtol=1e-6, atol=0)


def test_deputies_far_apart_are_each_filtered_as_a_single_six_dof_deputy():
    """Teammates 400 m apart bind no pair row: each deputy's action, flags and h are the single SixDofRTA's at its
    own state, bit for bit (huge and adversarial commands among them)."""
    g = torch.Generator().manual_seed(9)
    B = 16
    sun_angle = 2 * math.pi * torch.rand(B, 1, dtype=F64, generator=g)
    direction = torch.nn.functional.normalize(torch.randn(B, 3, 3, dtype=F64, generator=g), dim=-1)
    position = direction * 30.0 + torch.tensor([[-400.0, 0, 0], [0, 400.0, 0], [0, 0, 400.0]], dtype=F64)
    state = torch.cat([position, 0.3 * (2 * torch.rand(B, 3, 3, dtype=F64, generator=g) - 1) / 3,
                       start_attitudes(sun_angle, g, (B, 3)),
                       0.03 * (2 * torch.rand(B, 3, 3, dtype=F64, generator=g) - 1)], -1)
    action = torch.cat([3 * torch.randn(B, 3, 3, dtype=F64, generator=g),
                        3e-3 * torch.randn(B, 3, 3, dtype=F64, generator=g)], -1)
    action[0, 1] = 1e300
    team = SixDofRTA(team=TeamRTA())(state, action, sun_angle)
    single = SixDofRTA()(state.reshape(-1, 13), action.reshape(-1, 6), sun_angle.repeat_interleave(3, 0))
    for key in ("action", "intervened", "thrust_infeasible", "torque_infeasible", "h"):
        assert torch.equal(team[key].reshape(single[key].shape), single[key]), key
    assert torch.equal(team["infeasible"], single["infeasible"].reshape(B, 3).any(-1))
    assert single["intervened"].float().mean() > 0.5


def test_the_pair_row_is_the_pair_barrier_s_derivative_along_the_flow_with_the_thrust_rotated():
    """For random pairs of 6-DOF deputies 10.5 to 40 m apart, attitudes and body thrusts: the row G u ≤ b of deputy i
    with teammate j is G·u − b = −[ḣ(u) − ½ ḣ(0)] − ½ α(h), ḣ by central finite differences of the pair barrier
    (written here) along the CW flow with deputy i's thrust R(q_i) u (written here) and the teammate drifting;
    α(h) = 0.01 h + 0.001 h³."""
    g = torch.Generator().manual_seed(11)
    N = 64
    rel = torch.nn.functional.normalize(torch.randn(N, 3, dtype=F64, generator=g), dim=-1)
    rel = rel * (10.5 + 29.5 * torch.rand(N, 1, dtype=F64, generator=g))
    p_j = 100 * torch.randn(N, 3, dtype=F64, generator=g)
    v = 0.05 * torch.randn(N, 2, 3, dtype=F64, generator=g)
    q = attitude.random_quaternion((N, 2), g)
    position = torch.stack([p_j + rel, p_j], 1)
    state = torch.cat([position, v, q, torch.zeros(N, 2, 3, dtype=F64)], -1)
    u = 2 * torch.rand(N, 3, dtype=F64, generator=g) - 1
    G, b = SixDofRTA(team=TeamRTA()).pair_rows(state)  # [N, 2, 1, 3], [N, 2, 1]
    a_max = dynamics.U_MAX / dynamics.MASS - 3 * N_MEAN**2 * 1000 - 2 * N_MEAN * 1.0
    n = dynamics.MEAN_MOTION

    def h(x_i, x_j):
        dp, dv = x_i[:, :3] - x_j[:, :3], x_i[:, 3:] - x_j[:, 3:]
        d = dp.norm(dim=-1)
        return (4 * a_max * (d - PAIR_RADIUS)).sqrt() + (dp * dv).sum(-1) / d

    def flow(x, thrust_hill):  # Clohessy-Wiltshire, mass 12 kg
        p, w = x[:, :3], x[:, 3:]
        accel = torch.stack([3 * n * n * p[:, 0] + 2 * n * w[:, 1], -2 * n * w[:, 0], -n * n * p[:, 2]], -1)
        return torch.cat([w, accel + thrust_hill / dynamics.MASS], -1)

    x_i, x_j = state[:, 0, :6], state[:, 1, :6]
    thrust = (body_to_hill(q[:, 0]) @ u[:, :, None])[..., 0]

    def rate(thrust_hill, eps=1e-4):
        f_i, f_j = flow(x_i, thrust_hill), flow(x_j, torch.zeros_like(thrust_hill))
        return (h(x_i + eps * f_i, x_j + eps * f_j) - h(x_i - eps * f_i, x_j - eps * f_j)) / (2 * eps)

    h_now = h(x_i, x_j)
    expected = -(rate(thrust) - 0.5 * rate(torch.zeros_like(thrust))) - 0.5 * (0.01 * h_now + 0.001 * h_now**3)
    torch.testing.assert_close((G[:, 0, 0] * u).sum(-1) - b[:, 0, 0], expected, rtol=1e-6, atol=1e-9)


def test_what_the_team_filter_refuses():
    from inspection.rta.transform import SafetyFilter

    with pytest.raises(ValueError, match="a team of 6-DOF deputies is filtered decentralized"):
        team_env(1, True, mode="centralized").reset()
    with pytest.raises(ValueError, match="a team of 6-DOF deputies is filtered decentralized"):
        SixDofRTA(team=TeamRTA("centralized"))
    with pytest.raises(ValueError, match="rta is a SixDofRTA without a team, but the env is a team's"):
        make_env("sixdof_none", 1, env={"task": "sixdof", "num_deputies": 2},
                 transforms=[SafetyFilter(rta=SixDofRTA())]).reset()
    with pytest.raises(ValueError, match="rta is a SixDofRTA with a team, but the env is one deputy's"):
        make_env("sixdof_none", 1, env={"task": "sixdof"}, transforms=[SafetyFilter(rta=SixDofRTA(team=TeamRTA()))]).reset()
    rta, state = SixDofRTA(team=TeamRTA()), torch.zeros(2, 3, 13, dtype=F64)
    state[..., 9], state[..., 0] = 1.0, 50.0 * torch.arange(1, 4)
    action = torch.zeros(2, 3, 6, dtype=F64)
    action[1, 2, 4] = math.nan
    with pytest.raises(ValueError, match=r"action must be finite; rows \[1\] hold NaN or inf"):
        rta(state, action, torch.zeros(2, 1, dtype=F64))
    with pytest.raises(ValueError, match=r"state must have shape \[N, M, 13\]"):
        rta(state[:, 0], action[:, 0], torch.zeros(2, 1, dtype=F64))


@pytest.mark.integration
@pytest.mark.parametrize("override", ["rta.mode=centralized", "learn=layer"])
def test_the_train_entry_point_refuses_what_the_team_filter_cannot_do_before_any_work(override, tmp_path):
    train = subprocess.run([sys.executable, "-m", "inspection.train", "+obs=all", "env=sixdof", "team=3", "rta=on",
                            override, f"hydra.run.dir={tmp_path / 'run'}"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert train.returncode == 2 and train.stderr.count("\n") == 1, train.stderr
    assert "a team of 6-DOF deputies is filtered decentralized inside the env's hold" in train.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.integration
def test_a_team_of_3_six_dof_deputies_trains_and_evaluates_with_the_filter_on(tmp_path):
    """``inspection.train env=sixdof team=3 rta=on`` for one iteration, then ``inspection.evaluate`` with the filter
    on: both exit 0; the evaluation's episodes have no crash, collision or infeasible step; the stored composition
    replays the team's SixDofRTA inside the hold."""
    from conftest import evaluate_briefly, train_one_iteration

    from inspection.checkpoint import load_policy

    run_dir = tmp_path / "run"
    train = train_one_iteration("sixdof", run_dir, REPO, "obs=none", "team=3", "rta=on")
    assert train.returncode == 0, train.stdout[-2000:] + train.stderr[-3000:]
    evaluate_briefly(run_dir, tmp_path / "eval", REPO, rta="on")
    (metrics_file,) = run_dir.glob("team_*/metrics.json")
    metrics = json.loads(metrics_file.read_text())
    assert list(metrics["settings"]) == ["decentralized"]
    summary = metrics["settings"]["decentralized"]["summary"]
    assert summary["crash"] == 0 and summary["deputy_collision"] == 0 and summary["rta_infeasible"] == 0, summary
    assert summary["rta_intervention_rate"] > 0 and metrics["composition_eval"]["decentralized"]["env"]["task"] == "sixdof"
    policy = load_policy(run_dir)
    flown = policy.composition.replace(env={"max_steps": 4}).build(2, seed=11)
    flown.reset()
    assert isinstance(safety_filter_of(flown).rta.team, TeamRTA) and flown.base_env.hold_filter is not None


def test_a_filtered_team_of_one_is_the_filtered_single_six_dof_env_bit_for_bit():
    """8 steps of random and huge commands, with an auto reset: the group's state and record are the flat env's."""
    kwargs = dict(env={"task": "sixdof", "max_steps": 5}, transforms=[RTA_ON], seed=4)
    single = make_env("sixdof_none", 4, **kwargs)
    team = make_env("sixdof_none", 4, **{**kwargs, "env": {**kwargs["env"], "num_deputies": 1}})
    a, b = single.reset(), team.reset()
    g = torch.Generator().manual_seed(2)
    for t in range(8):
        action = (2 * torch.rand(4, 6, generator=g) - 1) * torch.tensor([1.0] * 3 + [1e-3] * 3) * (1e30 if t % 4 else 3)
        a["action"], b[GROUP, "action"] = action, action[:, None]
        out_a, a = single.step_and_maybe_reset(a)
        out_b, b = team.step_and_maybe_reset(b)
        for key in (*STATE_KEYS, "action_applied", "rta_intervened", "h", "delta_v"):
            assert torch.equal(out_a["next", key], out_b["next", GROUP, key][:, 0]), (t, key)
        assert torch.equal(out_a["next", "rta_infeasible"], out_b["next", "rta_infeasible"]), t
        assert out_b["next", "h_pair"].isinf().all()
