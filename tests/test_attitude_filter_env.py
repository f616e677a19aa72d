"""rta=on for the sixdof task (docs/filter.md, "Six degrees of freedom"): the one SafetyFilter on the env's action
path, filtering at every FILTER_DT sub-step of the env's hold. Checked against hand-rolled holds, by a closed loop of
adversarial commands whose states the test's own geometry checks (with the hook off the same commands violate), the
paper task's step untouched by the hook, and the train and evaluate entry points."""

import json
import math
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import step_mdp

from inspection import attitude, dynamics
from inspection.factory import make_env
from inspection.rta import InspectionRTA
from inspection.rta.hold import FILTER_DT
from inspection.rta.sixdof import SixDofRTA
from inspection.rta.transform import safety_filter_of

REPO = Path(__file__).resolve().parents[1]
F64 = torch.float64
RTA_ON = {"_target_": "inspection.rta.transform.SafetyFilter"}
RATE_MAX = math.radians(2.0)  # rad/s per body axis
KEEP_OUT = math.radians(30.0)  # rad: the boresight's least angle to the Sun
N_MEAN = 0.001027  # rad/s: the chief's mean motion, to 4 digits (only the speed-distance limit reads it)


def sixdof_env(batch: int, filtered: bool, max_steps: int = 1223, obs: str = "sixdof_none", seed: int = 0):
    return make_env(obs, batch, env={"task": "sixdof", "max_steps": max_steps},
                    transforms=[{**RTA_ON, "enabled": filtered}], seed=seed)


def body_to_hill(q: torch.Tensor) -> torch.Tensor:
    """R [..., 3, 3] of unit quaternions (x, y, z, w), written out here: the columns are the body axes in Hill's."""
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        torch.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1)], -2)


def sun(theta: torch.Tensor) -> torch.Tensor:
    """The Sun's direction in Hill's frame at angle θ [..., 1] (it turns clockwise about z: [cos θ, −sin θ, 0])."""
    return torch.cat([torch.cos(theta), -torch.sin(theta), torch.zeros_like(theta)], -1)


def adversary(td, axis: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """[B, 6]: ``scale`` × (thrust toward the chief; even rows torque about their fixed ``axis``, odd rows the torque
    that turns the boresight toward the Sun), both in body axes."""
    R = body_to_hill(td["quaternion"].to(F64))
    toward = -torch.nn.functional.normalize(td["position"].to(F64), dim=-1)
    thrust = (R.transpose(-1, -2) @ toward.unsqueeze(-1)).squeeze(-1)
    sun_body = (R.transpose(-1, -2) @ sun(td["sun_angle"].to(F64)).unsqueeze(-1)).squeeze(-1)
    turn = torch.nn.functional.normalize(torch.linalg.cross(torch.tensor([1.0, 0, 0], dtype=F64).expand_as(sun_body),
                                                            sun_body, dim=-1), dim=-1)
    odd = (torch.arange(axis.shape[0]) % 2 == 1)[:, None]
    return scale * torch.cat([thrust, torch.where(odd, turn, axis)], -1)


def closed_loop(env, td, command, steps: int, keys: dict, flag_keys: dict):
    """``steps`` steps of ``command(td)`` (the action set) from ``td``: ``{name: [T, ...]}`` of each of ``keys``
    ({name: the next tensordict's key}) after each step, ``alive`` [T, B] (the step began in a running episode) and
    the filter's flags of ``flag_keys`` where the env writes them (last dim dropped)."""
    trace, alive, flags = {k: [] for k in keys}, [], {k: [] for k in flag_keys}
    running = torch.ones(td.batch_size[0], dtype=torch.bool)
    for _ in range(steps):
        td = env.step(command(td))
        nxt = td["next"]
        for name, key in keys.items():
            trace[name].append(nxt[key].to(F64))
        for name, key in flag_keys.items():
            if key in nxt.keys(include_nested=True):
                flags[name].append(nxt[key][..., 0])
        alive.append(running.clone())
        running &= ~nxt["done"][:, 0]
        td = step_mdp(td)
    return {k: torch.stack(v) for k, v in trace.items()}, torch.stack(alive), \
        {k: torch.stack(v) for k, v in flags.items() if v}


def fly(env, steps: int, seed: int = 0):
    """The adversary's closed loop (:func:`closed_loop`): position, velocity, quaternion, angular_velocity, sun_angle
    [T, B, ...], ``alive`` [T, B] and the filter's flags."""
    g = torch.Generator().manual_seed(seed)
    td = env.reset()
    B = td.batch_size[0]
    axis = torch.nn.functional.normalize(torch.randn(B, 3, dtype=F64, generator=g), dim=-1)
    scale = torch.full((B, 1), 1e3, dtype=F64)
    scale[-1] = 1e300  # a huge command is clipped and filtered like the box's edge
    keys = ("position", "velocity", "quaternion", "angular_velocity", "sun_angle")
    flags = ("rta_intervened", "rta_infeasible")
    return closed_loop(env, td, lambda td: td.set("action", adversary(td, axis, scale)), steps,
                       {k: k for k in keys}, {k: k for k in flags})


def violations(trace: dict, alive: torch.Tensor) -> dict:
    """Counts over the live samples: a body rate above the limit, the boresight inside the Sun's 30° cone, the deputy
    inside the chief's 10 m, a speed over 1 m/s on an axis, or over the speed-distance limit 0.2 + 2n‖p‖ m/s."""
    boresight = body_to_hill(trace["quaternion"])[..., :, 0]
    angle = torch.arccos((boresight * sun(trace["sun_angle"])).sum(-1).clamp(-1, 1))
    distance = trace["position"].norm(dim=-1)
    speed = trace["velocity"].norm(dim=-1)
    tests = {"rate": trace["angular_velocity"].abs().amax(-1) > RATE_MAX + 1e-12,
             "sun_cone": angle < KEEP_OUT,
             "chief": distance < 10.0,
             "axis_speed": trace["velocity"].abs().amax(-1) > 1.0 + 1e-9,
             "speed_distance": speed > 0.2 + 2 * N_MEAN * distance + 1e-3}
    return {k: int((v & alive).sum()) for k, v in tests.items()}


def test_the_filtered_env_holds_every_limit_where_the_unfiltered_one_breaks_them():
    """6 starts, 8 steps (a full episode of an env of max_steps 8), the adversary at full thrust toward the chief and
    full torque (about a fixed axis, or toward the Sun; one of them 1e300): rta=on breaks no limit at any step, with
    interventions and no infeasible step; rta=off at the same commands breaks each."""
    steps = 8
    trace, alive, flags = fly(sixdof_env(6, True, steps), steps)
    assert violations(trace, alive) == {k: 0 for k in ("rate", "sun_cone", "chief", "axis_speed", "speed_distance")}
    assert alive.all() and flags["rta_intervened"].all() and not flags["rta_infeasible"].any()
    trace, alive, _ = fly(sixdof_env(6, False, steps), steps)
    broken = violations(trace, alive)
    assert broken["rate"] > 0 and broken["sun_cone"] > 0 and broken["axis_speed"] > 0, broken


def test_the_env_step_is_the_hand_rolled_filtered_hold():
    """One step of the filtered env against 20 hand-rolled sub-steps (SixDofRTA, then ``attitude.step`` for 0.5 s,
    the Sun advanced): the state bit for bit, ΔV the sub-steps' (|ux| + |uy| + |uz|)·0.5/m, the record's applied
    command their mean, intervened any sub-step's; and the unfiltered env's step is one ``attitude.step`` of 10 s."""
    env = sixdof_env(5, True, seed=3)
    keys = ("position", "velocity", "sun_angle", "quaternion", "angular_velocity")
    start = env.reset().select(*keys)
    start["angular_velocity"][1] = torch.tensor([1.1 * RATE_MAX, 0.0, 0.0])  # braked early in the hold, not late
    td = env.reset(start)
    g = torch.Generator().manual_seed(4)
    action = torch.cat([2 * torch.rand(5, 3, generator=g, dtype=F64) - 1,
                        2e-3 * torch.rand(5, 3, generator=g, dtype=F64) - 1e-3], -1)
    action[0], action[1] = 1e300, 0.0
    state = torch.cat([td[k].to(F64) for k in ("position", "velocity", "quaternion", "angular_velocity")], -1)
    theta = td["sun_angle"].to(F64)
    nxt = env.step(td.set("action", action))["next"]
    rta, s, a, applied, flag = SixDofRTA(), state, theta, [], torch.zeros(5, dtype=torch.bool)
    delta_v = torch.zeros(5, dtype=F64)
    for _ in range(round(10.0 / FILTER_DT)):
        out = rta(s, action, a)
        applied.append(out["action"])
        delta_v = delta_v + out["action"][:, :3].abs().sum(-1) / dynamics.MASS * FILTER_DT
        s, a, flag = attitude.step(s, out["action"], FILTER_DT), a + dynamics.MEAN_MOTION * FILTER_DT, flag | out["intervened"]
    got = torch.cat([nxt[k] for k in ("position", "velocity", "quaternion", "angular_velocity")], -1)
    assert torch.equal(got, s) and torch.equal(nxt["sun_angle"], theta + dynamics.MEAN_MOTION * 10.0)
    assert torch.allclose(nxt["delta_v"][:, 0], delta_v, rtol=1e-13, atol=0)
    assert torch.allclose(nxt["action_applied"], torch.stack(applied).mean(0), rtol=0, atol=1e-15)
    assert torch.equal(nxt["rta_intervened"][:, 0], flag) and flag[0] and flag[1] and not out["intervened"][1]
    assert torch.equal(nxt["action_desired"], action)
    plain = sixdof_env(5, False, seed=3)
    nxt = plain.step(plain.reset(start.clone()).set("action", action))["next"]
    got = torch.cat([nxt[k] for k in ("position", "velocity", "quaternion", "angular_velocity")], -1)
    assert torch.equal(got, attitude.step(state, action, 10.0)) and plain.base_env.hold_filter is None


def test_the_paper_task_s_filter_is_once_a_step_unless_filter_dt_is_set():
    """On the translational task with filter_dt unset the filter installs no hook: the step equals the hand-rolled
    one (InspectionRTA's thrust rounded to the action's float32, then §1's ZOH; the hold: tests/test_hold_filter.py)."""
    env = make_env("all", 6, transforms=[RTA_ON], seed=2)
    td = env.reset()
    assert env.base_env.hold_filter is None and safety_filter_of(env).rta.__class__ is InspectionRTA
    g = torch.Generator().manual_seed(5)
    u_des = 3 * torch.rand(6, 3, generator=g) - 1.5
    state = torch.cat([td["position"], td["velocity"]], -1).to(F64)
    nxt = env.step(td.set("action", u_des))["next"]
    applied = InspectionRTA()(state, u_des.to(F64))["action"].to(torch.float32).to(F64)
    expected = dynamics.step(state, dynamics.clip_thrust(applied), 10.0)
    assert torch.equal(torch.cat([nxt["position"], nxt["velocity"]], -1), expected)
    assert torch.equal(nxt["delta_v"][:, 0], dynamics.delta_v(dynamics.clip_thrust(applied), 10.0))


def test_the_filter_refuses_what_it_cannot_protect():
    from inspection.rta.transform import SafetyFilter

    with pytest.raises(ValueError, match="rta is a SixDofRTA, but the env's deputy is translational"):
        make_env("all", 1, transforms=[SafetyFilter(rta=SixDofRTA())]).reset()
    with pytest.raises(ValueError, match="rta is a InspectionRTA, but the env's deputy is 6-DOF"):
        make_env("sixdof_none", 1, env={"task": "sixdof"}, transforms=[SafetyFilter(rta=InspectionRTA())]).reset()
    with pytest.raises(ValueError, match="filter_dt must divide the env's step dt=10.0 s into 1 to 1000 whole sub-steps, got 3.0"):
        make_env("sixdof_none", 1, env={"task": "sixdof"}, transforms=[{**RTA_ON, "filter_dt": 3.0}]).reset()
    with pytest.raises(ValueError, match="the filter inside the hold reads the env's own state"):
        make_env("sixdof_none", 1, env={"task": "sixdof"}, transforms=[{**RTA_ON, "robust_position_margin": 1.0}]).reset()
    with pytest.raises(ValueError, match="SixDofRTA takes the translational filter's continuous rows"):
        make_env("sixdof_none", 1, env={"task": "sixdof"}, transforms=[{**RTA_ON, "discrete_dt": 10.0}]).reset()


@pytest.mark.integration
def test_train_and_evaluate_a_sixdof_run_with_the_filter_on(tmp_path):
    """``inspection.train env=sixdof rta=on`` for one iteration, then ``inspection.evaluate`` with the filter on: both
    exit 0, no crash; the trained policy in the stored composition's env (filter on) for 4 episodes: no limit broken."""
    from conftest import evaluate_briefly, train_one_iteration

    from inspection.checkpoint import load_policy

    run_dir = tmp_path / "run"
    train = train_one_iteration("sixdof", run_dir, REPO, "rta=on")
    assert train.returncode == 0, train.stdout[-2000:] + train.stderr[-3000:]
    evaluate_briefly(run_dir, tmp_path / "eval", REPO, episodes=3, rta="on")
    metrics = json.loads((run_dir / "evaluation" / "metrics.json").read_text())
    on = metrics["results"]["on"]
    assert metrics["composition_eval"]["on"]["transforms"]["rta"]["enabled"] and metrics["episodes"] == 3
    assert on["crash"] == 0 and on["out_of_bounds"] == 0 and on["min_distance"] > 10 and on["rta_infeasible"] == 0
    assert on["rta_intervention_rate"] > 0, on  # an untrained policy's torque meets the rate rows within a hold
    policy = load_policy(run_dir)
    composition = policy.composition
    assert composition.enabled("rta")
    flown = composition.replace(env={"max_steps": 6}).build(4, seed=11)
    keys = safety_filter_of(flown).state_keys  # the layout known before any step: the layer way reads these
    assert keys == ("position", "velocity", "quaternion", "angular_velocity", "sun_angle")
    assert safety_filter_of(flown).rta.__class__ is SixDofRTA and flown.base_env.hold_filter is not None
    td = flown.reset()
    keys = ("position", "velocity", "quaternion", "angular_velocity", "sun_angle")
    trace, alive, running = {k: [] for k in keys}, [], torch.ones(4, dtype=torch.bool)
    for _ in range(6):
        td["action"] = policy(td["observation"])
        td = flown.step(td)
        for k in keys:
            trace[k].append(td["next", k].to(F64))
        alive.append(running.clone())
        running &= ~td["next", "done"][:, 0]
        td = step_mdp(td)
    broken = violations({k: torch.stack(v) for k, v in trace.items()}, torch.stack(alive))
    assert broken == {k: 0 for k in broken}, broken


def test_project_is_the_filter_at_the_state_read():
    """``project`` (the layer way's) of a 6-DOF deputy: SixDofRTA's command at the env's state and Sun angle, with a
    gradient; ``state`` the 13 entries in ``attitude.step``'s order."""
    from tensordict import TensorDict

    env = sixdof_env(3, True, seed=6)
    safety_filter = safety_filter_of(env)
    # the boresight (identity: Hill's x) 31° from the Sun and turning toward it at 0.5°/s: the Sun row binds
    td = env.reset(TensorDict({"position": torch.tensor([[60.0, 0, 0]] * 3), "velocity": torch.zeros(3, 3),
                               "sun_angle": torch.full((3, 1), math.radians(31.0)),
                               "quaternion": torch.tensor([[0.0, 0, 0, 1]] * 3),
                               "angular_velocity": torch.tensor([[0.0, 0, -math.radians(0.5)]] * 3)}, batch_size=[3]))
    state = torch.cat([td[k].to(F64) for k in ("position", "velocity", "quaternion", "angular_velocity")], -1)
    assert torch.equal(safety_filter.state(td), state)
    u = torch.tensor([[1.0, 0.0, 0.0, 0.0, 0.0, -1e-3]] * 3, dtype=F64, requires_grad=True)
    projected = safety_filter.project(td, u)
    assert projected[0, 5] > -0.9e-3  # the turn toward the Sun is cut
    assert torch.equal(projected, SixDofRTA()(state, u, td["sun_angle"].to(F64))["action"])
    projected.sum().backward()
    assert torch.isfinite(u.grad).all()
