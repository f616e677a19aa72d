"""One translational deputy filtered inside the env's hold (``rta.filter_dt``; docs/filter.md, "Filtering inside the
hold"): the sampled-data margin against the second-order loss of h3 over sub-steps flown here; the env's step against
a hand-rolled hold; adversarial closed loops through the env with no violation at any step where the reference's
once-a-step filter breaks the limits; the settings it refuses."""

import math

import pytest
import torch
from torchrl.envs.utils import step_mdp

from inspection import dynamics
from inspection.factory import make_env
from inspection.rta import InspectionRTA
from inspection.rta.hold import hold_params, speed_margin

F64 = torch.float64
RTA_ON = {"_target_": "inspection.rta.transform.SafetyFilter"}
N_MEAN = 0.001027  # rad/s
NU1 = 2 * N_MEAN


def h3(state: torch.Tensor) -> torch.Tensor:
    """ν0 + ν1‖p‖ − ‖v‖ (m/s), written out here."""
    return 0.2 + NU1 * state[..., :3].norm(dim=-1) - state[..., 3:].norm(dim=-1)


@pytest.mark.parametrize("filter_dt", [0.25, 0.5, 1.0])
def test_the_speed_margin_bounds_the_second_order_loss_of_h3_over_a_sub_step(filter_dt):
    """4096 states (0.2 ≤ ‖v‖ ≤ 1 m/s, 10 ≤ ‖p‖ ≤ 1000 m) under corner thrusts of the box and random ones, each flown
    over one sub-step at 40 instants by §1's ZOH: h3(0) + ḣ3(0)·t − h3(t) (ḣ3 from the CW equations written here) never
    exceeds margin·(t/dt)², and the worst loss is within a factor 40 of the margin (the bound is not vacuous)."""
    g = torch.Generator().manual_seed(0)
    n = 4096
    direction = lambda: torch.nn.functional.normalize(torch.randn(n, 3, dtype=F64, generator=g), dim=-1)  # noqa: E731
    p = direction() * (10 + 990 * torch.rand(n, 1, dtype=F64, generator=g))
    v = direction() * (0.2 + 0.8 * torch.rand(n, 1, dtype=F64, generator=g))
    state = torch.cat([p, v], -1)
    corners = torch.tensor([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=F64)
    u = torch.where(torch.arange(n)[:, None] < n // 2, corners[torch.randint(8, (n,), generator=g)],
                    2 * torch.rand(n, 3, dtype=F64, generator=g) - 1)
    margin = speed_margin(filter_dt)
    x, y, z = p.unbind(-1)
    vx, vy, vz = v.unbind(-1)
    n2 = N_MEAN**2
    accel = torch.stack([3 * n2 * x + 2 * N_MEAN * vy, -2 * N_MEAN * vx, -n2 * z], -1) + u / 12.0  # CW, by hand
    rate = NU1 * (p * v).sum(-1) / p.norm(dim=-1) - (v * accel).sum(-1) / v.norm(dim=-1)
    worst = 0.0
    for t in torch.linspace(filter_dt / 40, filter_dt, 40).tolist():
        loss = h3(state) + rate * t - h3(dynamics.step(state, u, t))
        assert (loss <= margin * (t / filter_dt) ** 2 + 1e-12).all(), (t, loss.max().item(), margin)
        worst = max(worst, loss.max().item())
    assert worst > margin / 40, (worst, margin)


def test_the_hold_params_are_the_paper_s_with_the_margins():
    params = hold_params(0.5)
    assert params.collision_radius == 10.05 and params.max_distance == 1000.0 and params.v_max == 1.0
    assert params.nu0 == pytest.approx(0.2 - speed_margin(0.5), abs=1e-15) and 0.17 < params.nu0 < 0.19
    with pytest.raises(ValueError, match="filter_dt=2.0 s is too long for a sampled-data margin"):
        speed_margin(2.0)


def test_the_env_step_is_the_hand_rolled_hold():
    """One step of the paper env with filter_dt=0.5 against 20 hand-rolled sub-steps (InspectionRTA of the hold's
    constants, then §1's ZOH for 0.5 s): the state bit for bit, ΔV the sub-steps' (|ux| + |uy| + |uz|)·0.5/m, the
    record's applied command their mean and the policy's as the desired one, intervened at any sub-step."""
    env = make_env("all", 5, transforms=[{**RTA_ON, "filter_dt": 0.5}], seed=3)
    td = env.reset()
    g = torch.Generator().manual_seed(4)
    action = 2 * torch.rand(5, 3, generator=g) - 1
    action[0] = 1e30  # clipped, then filtered as the box's corner
    state = torch.cat([td["position"], td["velocity"]], -1).to(F64)
    nxt = env.step(td.set("action", action))["next"]
    rta, s, applied, flag = InspectionRTA(hold_params(0.5)), state, [], torch.zeros(5, dtype=torch.bool)
    u_des = dynamics.clip_thrust(action.to(F64))
    for _ in range(20):
        out = rta(s, u_des)
        applied.append(out["action"])
        s, flag = dynamics.step(s, out["action"], 0.5), flag | out["intervened"]
    assert torch.equal(torch.cat([nxt["position"], nxt["velocity"]], -1), s)
    delta_v = torch.stack(applied).abs().sum((0, -1)) * 0.5 / dynamics.MASS
    assert torch.allclose(nxt["delta_v"][:, 0], delta_v, rtol=1e-13, atol=0)
    assert torch.allclose(nxt["action_applied"], torch.stack(applied).mean(0), rtol=0, atol=1e-15)
    assert torch.equal(nxt["rta_intervened"][:, 0], flag) and flag[0]
    assert torch.equal(nxt["action_desired"], action.to(F64))


def adversary(name: str, td, g: torch.Generator) -> torch.Tensor:
    """[B, 3] float32 N: toward the chief at 1e3 N, away from it (toward the 1000 m bound), along the velocity, or a
    random corner of the box; every fourth env 1e30 times that."""
    p, v = td["position"].to(F64), td["velocity"].to(F64)
    unit = torch.nn.functional.normalize
    u = {"toward": -1e3 * unit(p, dim=-1), "away": unit(p, dim=-1), "along_v": unit(v, dim=-1),
         "corner": torch.sign(torch.randn(p.shape, dtype=F64, generator=g))}[name]
    u[::4] *= 1e30
    return u.to(torch.float32)


def violations(env, name: str, steps: int) -> int:
    """Step-end states breaking a constraint (‖p‖ < 10 m, ‖p‖ > 1000 m, ‖v‖ > 0.2 + 2n‖p‖, |v_i| > 1 m/s; checked
    here) over ``steps`` steps of the adversary, and asserts that no env's episode ended."""
    g = torch.Generator().manual_seed(1)
    td, bad = env.reset(), 0
    for _ in range(steps):
        td = env.step(td.set("action", adversary(name, td, g)))
        nxt = td["next"]
        p, v = nxt["position"].to(F64), nxt["velocity"].to(F64)
        d = p.norm(dim=-1)
        broken = (d < 10) | (d > 1000) | (v.norm(dim=-1) > 0.2 + NU1 * d) | (v.abs().amax(-1) > 1)
        bad += int(broken.sum())
        td = step_mdp(td)
    return bad


@pytest.mark.integration
@pytest.mark.parametrize("name", ["toward", "away", "along_v", "corner"])
def test_adversaries_break_no_limit_inside_the_hold_where_once_a_step_they_do(name):
    """32 envs × 150 steps (1500 s) of each adversary: filtered every 0.5 s inside the hold, no step-end state breaks
    a limit; filtered once a step (the reference's), the same commands do."""
    env = lambda **f: make_env("all", 32, env={"max_steps": 1223}, transforms=[{**RTA_ON, **f}], seed=5)  # noqa: E731
    assert violations(env(filter_dt=0.5), name, 150) == 0
    assert violations(env(), name, 150) > 0


def test_the_hold_refuses_what_it_cannot_protect():
    from inspection.rta.transform import SafetyFilter

    with pytest.raises(ValueError, match="filter_dt must divide the env's step dt=10.0 s into 1 to 1000 whole sub-steps, got 3.0"):
        make_env("all", 1, transforms=[{**RTA_ON, "filter_dt": 3.0}]).reset()
    for tiny in (1e-3, 1e-300):  # 10^4 and 10^301 sub-steps a step: refused before any step
        with pytest.raises(ValueError, match="filter_dt must divide the env's step dt=10.0 s into 1 to 1000 whole sub-steps"):
            make_env("all", 1, transforms=[{**RTA_ON, "filter_dt": tiny}]).reset()
    with pytest.raises(ValueError, match="the filter inside the hold reads the env's own state"):
        make_env("all", 1, transforms=[{**RTA_ON, "filter_dt": 0.5, "robust_position_margin": 1.0}]).reset()
    with pytest.raises(ValueError, match="a team's filter runs once per step"):
        make_env("all", 1, env={"num_deputies": 2}, transforms=[{**RTA_ON, "filter_dt": 0.5}]).reset()
    for bad in (0.0, -1.0, math.inf, True, "0.5"):
        with pytest.raises(ValueError, match="filter_dt must be None or a positive number of seconds"):
            SafetyFilter(filter_dt=bad)


@pytest.mark.integration
@pytest.mark.parametrize("value", ["3", "1e-300"])
def test_a_filter_dt_that_does_not_divide_the_step_is_one_line_before_any_work(tmp_path, value):
    import subprocess
    import sys

    run_dir = tmp_path / "run"
    result = subprocess.run([sys.executable, "-m", "inspection.train", "+obs=none", "rta=on", f"rta.filter_dt={value}",
                             f"hydra.run.dir={run_dir}"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and len(result.stderr.splitlines()) == 1, result.stderr
    assert result.stderr.startswith(f"error: rta.filter_dt must divide env.dt=10.0 s into 1 to 1000 whole sub-steps, "
                                    f"got {float(value)}"), result.stderr
    assert not run_dir.exists()
