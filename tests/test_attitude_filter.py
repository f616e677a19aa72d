"""SixDofRTA (inspection/rta/sixdof.py): the rows hold at the filtered action (checked along the flow, by finite
differences of the integrated attitude, and through the Hill-frame rows), the action is cvxpy's solution of the same
QPs, the identity where nothing binds, huge and NaN commands, a hand-computed infeasible case, gradients against
finite differences, and a short adversarial closed loop."""

import math
import sys
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest
import torch

from inspection import attitude, dynamics
from inspection.chief import sun_vector
from inspection.rta import InspectionRTA
from inspection.rta.attitude import torque_rows
from inspection.rta.cbf import constraint_rows
from inspection.rta.hold import FILTER_DT, filtered_hold
from inspection.rta.sixdof import SixDofRTA

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import attitude_closed_loop  # noqa: E402

F64 = torch.float64
J, TAU_MAX, RATE_MAX = 0.0573, 1e-3, math.radians(2.0)
RTA = SixDofRTA()
K1, K2 = RTA.params.sun_gains
COS_CONE = math.cos(RTA.params.keep_out + RTA.sun_margin)


def cases(n: int, seed: int, huge: float = 1e3):
    """(state [n, 13], sun_angle [n, 1], action [n, 6]): 12-40 m out, half closing; rates within the limit; every
    barrier positive (starts of the closed loop's sampler); commands: ``huge`` × (toward the chief, toward the Sun)
    for half, random in the boxes for the rest."""
    g = torch.Generator().manual_seed(seed)
    state, sun_angle = attitude_closed_loop.starts(n, RTA, g)
    scale = (12 + 28 * torch.rand(n, 1, dtype=F64, generator=g)) / state[:, :3].norm(dim=-1, keepdim=True)
    state[:, :3] *= scale
    state[:, 10:] = RATE_MAX * (2 * torch.rand(n, 3, dtype=F64, generator=g) - 1)
    keep = (RTA(state, torch.zeros(n, 6, dtype=F64), sun_angle)["h"] > 0).all(-1)
    state, sun_angle = state[keep], sun_angle[keep]
    m = state.shape[0]
    hostile = attitude_closed_loop.adversary(state, sun_angle, torch.zeros(m, 3, dtype=F64),
                                             torch.ones(m, dtype=torch.bool)) * (huge / 1e3)
    mild = torch.cat([2 * torch.rand(m, 3, dtype=F64, generator=g) - 1,
                      TAU_MAX * (2 * torch.rand(m, 3, dtype=F64, generator=g) - 1)], -1)
    return state, sun_angle, torch.where(torch.arange(m)[:, None] % 2 == 0, hostile, mild)


def sun_h0(q, sun_angle):
    """cos(keep_out + margin) − cos(angle from the boresight R(q) e1 to the Sun)."""
    return COS_CONE - (attitude.rotation_matrix(q)[..., :, 0] * sun_vector(sun_angle)).sum(-1)


def test_rows_hold_at_the_filtered_action():
    """At every unflagged answer: ḣ + α(h) ≥ 0 for §6's six rows (the Hill rows on R(q) u), the rate rows (by hand)
    and the Sun's high-order row, whose ḣ0 and ḧ0 are finite differences of h0 along the integrated attitude."""
    state, sun_angle, action = cases(3000, seed=1)
    out = RTA(state, action, sun_angle)
    ok = ~out["infeasible"]
    assert ok.float().mean() > 0.95 and out["intervened"].float().mean() > 0.4
    state, sun_angle, u = state[ok], sun_angle[ok], out["action"][ok]
    A, B = dynamics.cw_matrices()
    G, b, _ = constraint_rows(state[:, :6], A, B, RTA.translation.cbfs)
    hill_thrust = attitude.rotate(state[:, 6:10], u[:, :3])
    assert ((G @ hill_thrust[..., None])[..., 0] - b).amax() <= 1e-9 * (1 + b.abs().amax())
    rate, torque = state[:, 10:], u[:, 3:]
    h_rate = RATE_MAX**2 - rate**2
    assert (-2 * rate * torque / J + 0.5 * h_rate).amin() >= -1e-12
    delta = 1e-3  # s: one-sided differences of second order; truncation ~ delta^2 |h0 (4)| ~ 1e-10, rounding ~ 1e-10
    h = [sun_h0(state[:, 6:10], sun_angle)]
    for k in (1, 2, 3):
        q, _ = attitude.rotation_step(state[:, 6:10], rate, torque, k * delta)
        h.append(sun_h0(q, sun_angle + dynamics.MEAN_MOTION * k * delta))
    h0_dot = (-11 * h[0] + 18 * h[1] - 9 * h[2] + 2 * h[3]) / (6 * delta)
    h0_ddot = (2 * h[0] - 5 * h[1] + 4 * h[2] - h[3]) / delta**2
    condition = h0_ddot + (K1 + K2) * h0_dot + K1 * K2 * h[0]
    assert condition.amin() >= -1e-8
    # the Sun row is active somewhere: the check has teeth
    assert (condition.abs() < 1e-5).sum() > 20


def _cvxpy_qp(G: np.ndarray, b: np.ndarray, target: np.ndarray, bound: float) -> np.ndarray | None:
    u = cp.Variable(3)
    # each row divided by its norm (the same half-space): rate rows at ω ≈ 0 are tiny, which Clarabel's tolerances read
    # as loose
    size = np.maximum(np.linalg.norm(G, axis=1), 1e-12)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(u - target)), [(G / size[:, None]) @ u <= b / size,
                                                                    u <= bound, -u <= bound])
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return None if problem.status != cp.OPTIMAL else u.value


def test_the_action_is_cvxpy_s_solution_of_both_qps():
    """Thrust: min ‖u − clip(u_des)‖² s.t. the Hill rows on R(q) u and |u_j| ≤ 1 N; torque: the rate and Sun rows
    (``torque_rows`` at the filter's cone) and |τ_j| ≤ 0.001 N·m, in units of 0.001 N·m; each QP by cvxpy."""
    state, sun_angle, action = cases(150, seed=2)
    out = RTA(state, action, sun_angle)
    A, B = dynamics.cw_matrices()
    G_t, b_t, _ = constraint_rows(state[:, :6], A, B, RTA.translation.cbfs)
    G_t = G_t @ attitude.rotation_matrix(state[:, 6:10])
    G_r, b_r, _ = torque_rows(state[:, 6:10], state[:, 10:], sun_angle, RTA.row_params)
    thrust_des, torque_des = action[:, :3].clamp(-1, 1), action[:, 3:].clamp(-TAU_MAX, TAU_MAX) / TAU_MAX
    compared = 0
    for i in range(state.shape[0]):
        thrust = _cvxpy_qp(G_t[i].numpy(), b_t[i].numpy(), thrust_des[i].numpy(), 1.0)
        torque = _cvxpy_qp(G_r[i].numpy() * TAU_MAX, b_r[i].numpy(), torque_des[i].numpy(), 1.0)
        assert (thrust is None) == bool(out["thrust_infeasible"][i])
        assert (torque is None) == bool(out["torque_infeasible"][i])
        if thrust is not None and torque is not None:
            np.testing.assert_allclose(out["action"][i, :3].numpy(), thrust, atol=1e-6)
            np.testing.assert_allclose(out["action"][i, 3:].numpy() / TAU_MAX, torque, atol=1e-6)
            compared += 1
    assert compared > 100


def test_the_identity_where_no_row_binds():
    """Far out, at rest, the Sun behind the camera: commands inside the boxes pass bit for bit, not intervened."""
    n = 64
    g = torch.Generator().manual_seed(3)
    position = 300 * torch.nn.functional.normalize(torch.randn(n, 3, dtype=F64, generator=g), dim=-1)
    sun_angle = 2 * math.pi * torch.rand(n, 1, dtype=F64, generator=g)
    # q turns the boresight to −ŝ: a half turn about z from e1 to −ŝ (ŝ in the x-y plane)
    half = 0.5 * (torch.atan2(sun_vector(sun_angle)[:, 1], sun_vector(sun_angle)[:, 0]) + math.pi)
    q = torch.stack([torch.zeros_like(half), torch.zeros_like(half), torch.sin(half), torch.cos(half)], -1)
    state = torch.cat([position, torch.zeros(n, 3, dtype=F64), q, torch.zeros(n, 3, dtype=F64)], -1)
    action = torch.cat([0.9 * (2 * torch.rand(n, 3, dtype=F64, generator=g) - 1),
                        0.9 * TAU_MAX * (2 * torch.rand(n, 3, dtype=F64, generator=g) - 1)], -1)
    out = RTA(state, action, sun_angle)
    assert torch.equal(out["action"], action)
    assert not out["intervened"].any() and not out["infeasible"].any()


def test_at_identity_attitude_the_thrust_is_inspection_rta_s():
    """q = 1: the body thrust QP is the translational filter's (another solver path: its axis rows as bounds)."""
    state, sun_angle, action = cases(2000, seed=4)
    state[:, 6:10] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64)
    action[:, :3] = 1e3 * torch.nn.functional.normalize(-state[:, :3], dim=-1) + 0.3 * action[:, 3:] / TAU_MAX
    out = RTA(state, action, sun_angle)
    ref = InspectionRTA(RTA.translation.params)(state[:, :6], action[:, :3])
    assert torch.equal(out["thrust_infeasible"], ref["infeasible"])
    assert (out["action"][:, :3] - ref["action"]).abs().max() <= 1e-9
    assert (ref["action"] != action[:, :3].clamp(-1, 1)).any(-1).float().mean() > 0.3


def test_huge_commands_are_clipped_and_filtered_like_the_box_s_edge():
    """A torque or thrust of 1e300 gives the answer of the same command at the box's edge, and counts as
    intervened; NaN or inf anywhere is refused, naming the input."""
    state, sun_angle, _ = cases(500, seed=5)
    g = torch.Generator().manual_seed(6)
    direction = torch.randn(state.shape[0], 6, dtype=F64, generator=g)
    direction = direction.sign() * direction.abs().clamp_min(0.01)
    edge = RTA(state, torch.cat([direction[:, :3].sign(), TAU_MAX * direction[:, 3:].sign()], -1), sun_angle)
    out = RTA(state, 1e300 * direction, sun_angle)
    assert torch.isfinite(out["action"]).all()
    assert torch.equal(out["action"], edge["action"]) and torch.equal(out["infeasible"], edge["infeasible"])
    assert out["intervened"].all()
    assert (out["action"][:, 3:].abs() <= TAU_MAX).all() and (out["action"][:, :3].abs() <= 1).all()
    for bad in (math.nan, math.inf):
        action = torch.zeros(2, 6, dtype=F64)
        action[1, 4] = bad
        with pytest.raises(ValueError, match=r"action must be finite; rows \[1\]"):
            RTA(state[:2], action, sun_angle[:2])
        broken = state[:2].clone()
        broken[0, 11] = bad
        with pytest.raises(ValueError, match=r"state must be finite; rows \[0\]"):
            RTA(broken, torch.zeros(2, 6, dtype=F64), sun_angle[:2])


def test_a_rate_over_the_limit_is_flagged_and_braked_at_full_torque():
    """ω_x = 0.1 rad/s: the rate row asks τ_x ≤ 0.5 h J / (2 ω_x) = −1.26e-3 N·m, past the box: infeasible, and the
    least violation brakes with the full −0.001 N·m, whatever the command."""
    state = torch.tensor([[300.0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0.1, 0, 0]], dtype=F64)  # boresight at −x
    sun_angle = torch.zeros(1, 1, dtype=F64)  # the Sun at +x, behind the camera
    assert 0.5 * (RATE_MAX**2 - 0.1**2) * J / 0.2 < -TAU_MAX
    out = RTA(state, torch.tensor([[0.0, 0, 0, 5e-4, 2e-4, 0]], dtype=F64), sun_angle)
    assert bool(out["torque_infeasible"]) and not bool(out["thrust_infeasible"])
    assert out["action"][0, 3].item() == pytest.approx(-TAU_MAX, abs=1e-12)
    assert out["action"][0, 4].item() == pytest.approx(2e-4, abs=1e-9)


def test_gradients_through_both_qps_match_finite_differences():
    """d action / d (state, command) by autograd through the active sets against central differences, at states
    where rows are active (thrust and torque)."""
    state, sun_angle, action = cases(400, seed=7)
    out = RTA(state, action, sun_angle)
    moved = (out["action"] - action.clamp(torch.tensor([-1.0] * 3 + [-TAU_MAX] * 3, dtype=F64),
                                          torch.tensor([1.0] * 3 + [TAU_MAX] * 3, dtype=F64))).abs()
    pick = ((moved[:, :3].amax(-1) > 1e-3) & (moved[:, 3:].amax(-1) > 1e-6) & ~out["infeasible"]).nonzero()[:4, 0]
    assert pick.numel() == 4
    scale = torch.tensor([1.0] * 3 + [1e3] * 3, dtype=F64)  # the torque in mN·m, so one step size fits both

    def f(s, a):
        return RTA(s, a / scale, sun_angle[pick])["action"] * scale

    s0, a0 = state[pick].clone().requires_grad_(), (action[pick].clamp(-1e3, 1e3) * scale).requires_grad_()
    y = f(s0, a0)
    for k in range(6):
        grad_s, grad_a = torch.autograd.grad(y[:, k].sum(), (s0, a0), retain_graph=True)
        for x, grad in ((s0, grad_s), (a0, grad_a)):
            for j in range(x.shape[1]):
                step = torch.zeros_like(x)
                step[:, j] = 1e-7
                args_plus = (s0 + step, a0) if x is s0 else (s0, a0 + step)
                args_minus = (s0 - step, a0) if x is s0 else (s0, a0 - step)
                with torch.no_grad():
                    numeric = (f(*args_plus)[:, k] - f(*args_minus)[:, k]) / 2e-7
                assert torch.allclose(grad[:, j], numeric, rtol=1e-4, atol=1e-5), (k, j)


def test_filtered_hold_equals_filtering_step_by_step():
    """``filtered_hold`` is the loop it says: filter, ``attitude.step`` for filter_dt, the Sun advanced."""
    state, sun_angle, action = cases(32, seed=8)
    hold = filtered_hold(RTA, state, action, sun_angle, 2.0, FILTER_DT)
    s, a, flag = state, sun_angle, torch.zeros(state.shape[0], dtype=torch.bool)
    applied = []
    for _ in range(4):
        out = RTA(s, action, a)
        applied.append(out["action"])
        s, a, flag = attitude.step(s, out["action"], FILTER_DT), a + dynamics.MEAN_MOTION * FILTER_DT, flag | out["intervened"]
    assert torch.equal(hold["state"], s) and torch.equal(hold["sun_angle"], a) and torch.equal(hold["intervened"], flag)
    applied = torch.stack(applied)  # [4, N, 6]
    assert torch.allclose(hold["action"], applied.mean(0), rtol=0, atol=1e-15)
    # ΔV by hand: (|ux| + |uy| + |uz|) / m per second of each sub-step
    assert torch.allclose(hold["delta_v"], applied[..., :3].abs().sum((0, -1)) * FILTER_DT / dynamics.MASS, rtol=1e-14)
    with pytest.raises(ValueError, match=r"dt must be a whole number \(1 to 1000\) of filter_dt"):
        filtered_hold(RTA, state, action, sun_angle, 10.0, 3.0)


@pytest.mark.integration
def test_closed_loop_holds_every_limit_at_the_filter_rate():
    """16 episodes of 600 s, full thrust toward the chief, full torque about a random axis or toward the Sun, the
    filter every FILTER_DT s, sampled every 0.1 s: no rate over the limit, no sample inside the Sun cone, none
    inside 10 m or over 1 m/s per axis."""
    result = attitude_closed_loop.simulate(16, 600.0, FILTER_DT, seed=9)
    assert result["rate_over_limit_deg_s"] <= 1e-9
    assert result["sun_angle_minus_cone_deg"] > 0
    assert result["chief_distance_minus_10m"] > 0 and result["speed_under_1m_s"] > 0
    assert result["intervened_steps"] > 0
