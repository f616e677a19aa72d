"""The RTA filter on its own: CBF values and gradients, QP exactness (KKT, brute force, qpth), autograd,
flags, infeasible states, bad input. Independent checks: the KKT test and the brute-force solver below
rebuild the full 12-row QP (6 CBF rows + the 6 box rows) and share no code with the solver."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from inspection.controllers import lqr_control, lqr_gain, solve_care
from inspection.dynamics import MEAN_MOTION, cw_matrices
from inspection.rta import A_MAX, InspectionRTA, barrier_values, barrier_values_and_gradients
from inspection.rta.cbf import constraint_rows

F64 = torch.float64
A_CW, B_CW = cw_matrices()


def random_states(n: int, seed: int = 0) -> torch.Tensor:
    """[n, 6] states: a mix of the paper's start region, near-boundary and hard ones (incl. unsafe)."""
    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, dtype=F64, generator=g)  # noqa: E731
    direction = torch.randn(n, 3, dtype=F64, generator=g)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    kind = torch.randint(0, 5, (n,), generator=g)
    radius = torch.where(
        kind == 0,
        50 + 50 * rand(n),  # start region
        torch.where(
            kind == 1,
            9.9 + 2 * rand(n),  # around the collision radius
            torch.where(kind == 2, 995 + 10 * rand(n), torch.where(kind == 3, 10 + 990 * rand(n), 20 + 80 * rand(n))),
        ),
    )
    vel = (2 * rand(n, 3) - 1) * torch.where(kind[:, None] == 4, 1.02, 0.3)  # kind 4: axis speeds near v_max
    vel[:, 0] = torch.where(kind == 4, torch.sign(vel[:, 0]) * (0.99 + 0.02 * rand(n)), vel[:, 0])
    return torch.cat([direction * radius[:, None], vel], -1)


def full_qp(state: torch.Tensor):
    """The 12 rows G u <= b of docs/filter.md (6 CBF rows, then u <= 1, -u <= 1), rebuilt from cbf.constraint_rows."""
    G, b, _ = constraint_rows(state, A_CW, B_CW)
    N = state.shape[0]
    eye = torch.eye(3, dtype=F64).expand(N, 3, 3)
    return torch.cat([G, eye, -eye], 1), torch.cat([b, torch.ones(N, 6, dtype=F64)], 1)


def brute_force(G: torch.Tensor, b: torch.Tensor, u_des: torch.Tensor):
    """Reference solver: every subset of <= 3 of the rows, generic least-squares projection, best feasible."""
    N, M, _ = G.shape
    best = u_des.clone()
    best_obj = torch.full((N,), float("inf"), dtype=F64)
    ok0 = ((G @ u_des[:, :, None])[..., 0] <= b + 1e-9 * (1 + b.abs())).all(-1)
    best_obj = torch.where(ok0, torch.zeros_like(best_obj), best_obj)
    for k in (1, 2, 3):
        for S in itertools.combinations(range(M), k):
            A = G[:, list(S)]  # [N, k, 3]
            r = (A @ u_des[:, :, None])[..., 0] - b[:, list(S)]
            gram = A @ A.transpose(1, 2)
            det_ok = torch.linalg.det(gram).abs() > 1e-14 * gram.diagonal(dim1=1, dim2=2).prod(-1)
            lam = torch.linalg.lstsq(gram, r[..., None]).solution
            u = u_des - (A.transpose(1, 2) @ lam)[..., 0]
            feas = ((G @ u[:, :, None])[..., 0] <= b + 1e-9 * (1 + b.abs() + G.abs().sum(-1))).all(-1) & det_ok
            obj = ((u - u_des) ** 2).sum(-1)
            better = feas & (obj < best_obj)
            best = torch.where(better[:, None], u, best)
            best_obj = torch.where(better, obj, best_obj)
    return best, torch.isfinite(best_obj)


def kkt_residuals(G, b, u_des, u):
    """Max primal violation, stationarity residual, min multiplier, complementarity, per state.

    Multipliers by nonnegative least squares on the nearly active rows: min |2(u - u_des) + G_A^T l|, l >= 0,
    by enumeration of the subsets of those rows (few: rarely more than 3).
    """
    N, M, _ = G.shape
    scale = 1 + b.abs() + G.abs().sum(-1)
    slack = (G @ u[:, :, None])[..., 0] - b
    primal = (slack / scale).amax(-1)
    near = slack > -1e-7 * scale
    stat = torch.empty(N, dtype=F64)
    lam_min = torch.empty(N, dtype=F64)
    comp = torch.empty(N, dtype=F64)
    grad = 2 * (u - u_des)
    for n in range(N):
        rows = near[n].nonzero()[:, 0].tolist()
        best = (grad[n].norm().item(), 0.0, 0.0)
        for k in range(1, min(len(rows), 4) + 1):
            for S in itertools.combinations(rows, k):
                A = G[n, list(S)]
                lam = torch.linalg.lstsq(A.T, -grad[n][:, None]).solution[:, 0]
                res = (grad[n] + A.T @ lam).norm().item()
                if lam.min() >= -1e-9 and res < best[0]:
                    best = (res, lam.min().item(), (lam * slack[n, list(S)]).abs().max().item())
        stat[n], lam_min[n], comp[n] = best
    return primal, stat, lam_min, comp


# ---------------------------------------------------------------------------------------------------------
# CBF values and gradients


def test_a_max_from_constants():
    assert A_MAX == pytest.approx(0.0781151463, abs=1e-10)
    assert A_MAX == 1 / 12 - 3 * MEAN_MOTION**2 * 1000 - 2 * MEAN_MOTION * 1


def test_h_hand_computed():
    n = 0.001027
    a = 1 / 12 - 3 * n * n * 1000 - 2 * n
    # d = 50, v_r = (30*0.1 + 40*(-0.2)) / 50 = -0.1
    s = torch.tensor([[30.0, 40.0, 0.0, 0.1, -0.2, 0.05]], dtype=F64)
    expected = [
        math.sqrt(2 * a * 40) - 0.1,
        math.sqrt(2 * a * 950) + 0.1,
        0.2 + 2 * n * math.sqrt(2500 + 1e-5) - math.sqrt(0.01 + 0.04 + 0.0025 + 1e-5),
        1 - 0.01,
        1 - 0.04,
        1 - 0.0025,
    ]
    assert barrier_values(s)[0].tolist() == pytest.approx(expected, abs=1e-12)
    # negative branches: d = 8 (< r_c), v_r = 0.3; d = 1200 (> r_max), v_r = -0.3
    s = torch.tensor([[0.0, 8.0, 0.0, 0.0, 0.3, 0.0], [0.0, 0.0, 1200.0, 0.0, 0.0, -0.3]], dtype=F64)
    h = barrier_values(s)
    assert h[0, 0].item() == pytest.approx(-math.sqrt(2 * a * 2) + 0.3, abs=1e-12)
    assert h[1, 1].item() == pytest.approx(-math.sqrt(2 * a * 200) + 0.3, abs=1e-12)
    assert h[0, 3:].tolist() == pytest.approx([1.0, 1 - 0.09, 1.0], abs=1e-15)


def test_rows_hand_computed():
    """One row by hand: h4 at vx = 0.5: grad = (0,0,0,-1,0,0), row -(-1/12) u_x <= -(3n^2 x + 2n vy) + alpha."""
    n = 0.001027
    s = torch.tensor([[60.0, 0.0, 0.0, 0.5, 0.1, 0.0]], dtype=F64)
    G, b, h = constraint_rows(s, A_CW, B_CW)
    sv = 0.75 - 1e-3
    assert G[0, 3].tolist() == pytest.approx([1 / 12, 0, 0], abs=1e-15)
    assert b[0, 3].item() == pytest.approx(-(3 * n * n * 60 + 2 * n * 0.1) + 0.1 * sv + 0.01 * sv**3, abs=1e-15)
    # negative branch of the strengthening: vx = 1.2, s = 1 - 1.44 - 1e-3
    s = torch.tensor([[60.0, 0.0, 0.0, 1.2, 0.0, 0.0]], dtype=F64)
    _, b, _ = constraint_rows(s, A_CW, B_CW)
    sv = 1 - 1.44 - 1e-3
    drift = -2 * 1.2 * (3 * n * n * 60)
    assert b[0, 3].item() == pytest.approx(drift + 10 * (0.1 * sv + 0.01 * sv**3) - 0.01, abs=1e-14)


def test_analytic_gradients_match_autograd():
    s = random_states(64, seed=1)
    s = s[(s[:, :3].norm(dim=-1) - 10).abs() > 1e-3]
    _, grad = barrier_values_and_gradients(s)
    jac = torch.func.vmap(torch.func.jacrev(lambda x: barrier_values(x[None])[0]))(s)
    assert torch.allclose(grad, jac, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("radius", [10.0, 1000.0, 0.0])
def test_finite_at_singular_points(radius):
    g = torch.Generator().manual_seed(2)
    d = torch.randn(32, 3, dtype=F64, generator=g)
    p = d / d.norm(dim=-1, keepdim=True) * radius
    v = 0.5 * torch.randn(32, 3, dtype=F64, generator=g)
    v[:4] = 0.0
    s = torch.cat([p, v], -1)
    h, grad = barrier_values_and_gradients(s)
    G, b, _ = constraint_rows(s, A_CW, B_CW)
    out = InspectionRTA()(s, torch.rand(32, 3, dtype=F64, generator=g) * 2 - 1)
    for t in (h, grad, G, b, out["action"], out["h"]):
        assert torch.isfinite(t).all()
    assert (out["action"].abs() <= 1).all()


# ---------------------------------------------------------------------------------------------------------
# the QP


@pytest.fixture(scope="module")
def batch():
    s = random_states(10_000, seed=3)
    g = torch.Generator().manual_seed(4)
    u_des = 3 * (2 * torch.rand(10_000, 3, dtype=F64, generator=g) - 1)
    out = InspectionRTA()(s, u_des)
    return s, u_des, out


def test_kkt_on_random_states(batch):
    s, u_des, out = batch
    feas = ~out["infeasible"]
    assert feas.float().mean() > 0.5  # the mix holds enough feasible states to mean something
    G, b = full_qp(s[feas])
    u = out["action"][feas]
    # primal feasibility on all 10^4 feasible-state answers (vectorized); the multiplier check on a subset
    scale = 1 + b.abs() + G.abs().sum(-1)
    assert (((G @ u[:, :, None])[..., 0] - b) / scale).max() <= 1e-9
    idx = torch.arange(0, u.shape[0], 10)  # ~750 states, all kinds
    # the filter projects the command clipped to the box (an out-of-box u_des saturates first)
    u_box = u_des.clamp(-1, 1)
    primal, stat, lam_min, comp = kkt_residuals(G[idx], b[idx], u_box[feas][idx], u[idx])
    assert primal.max() <= 1e-9
    assert stat.max() <= 1e-7, f"stationarity residual {stat.max():.3g}"
    assert lam_min.min() >= -1e-9
    assert comp.max() <= 1e-7


def test_matches_brute_force(batch):
    s, u_des, out = batch
    idx = torch.arange(0, 10_000, 10)
    G, b = full_qp(s[idx])
    u_ref, feas_ref = brute_force(G, b, u_des[idx].clamp(-1, 1))  # the filter projects the clipped command
    feas = ~out["infeasible"][idx]
    assert (feas == feas_ref).float().mean() >= 0.999  # boundary cases may differ by the tolerance
    both = feas & feas_ref
    assert (out["action"][idx][both] - u_ref[both]).abs().max() <= 1e-8


def test_qpth_agrees_where_it_converges():
    pytest.importorskip("qpth", reason="optional backend: pip install --no-deps qpth==0.0.18 && pip install cvxpy")
    s = random_states(1000, seed=5)
    g = torch.Generator().manual_seed(6)
    # inside the box: the filter clips an out-of-box command onto the box faces first, where qpth's interior
    # point method stalls far more often (degenerate optimum on the bound); that is qpth's weakness, not ours
    u_des = 2 * torch.rand(1000, 3, dtype=F64, generator=g) - 1
    exact = InspectionRTA()(s, u_des)
    qp = InspectionRTA(solver="qpth")(s, u_des)
    ok = ~exact["infeasible"] & ~qp["infeasible"]
    assert ok.float().mean() > 0.5
    err = (exact["action"] - qp["action"]).norm(dim=-1)[ok]
    # qpth's interior point method stalls on some of these (mostly near-boundary) states, more or less often
    # with the machine's float kernels: 2-5 % on earlier machines, 14.5 % on this one (more iterations do not help)
    assert (err <= 1e-4).float().mean() >= 0.8
    # where they differ, qpth's answer is the worse one (the exact solver is never beaten)
    obj = lambda u: ((u - u_des.clamp(-1, 1)) ** 2).sum(-1)[ok]  # noqa: E731
    # (qpth's answers may cross a row by up to its 1e-6 acceptance, which buys objective at the multiplier's
    # rate: 1e-7 measured for a 2e-10 crossing, 1.3e-6 on this machine's kernels; so the margin is 1e-5, not rounding)
    assert (obj(exact["action"]) <= obj(qp["action"]) + 1e-5).all()


def test_gradcheck_wrt_u_des_and_state():
    s = random_states(200, seed=7)
    g = torch.Generator().manual_seed(8)
    u_des = 3 * (2 * torch.rand(200, 3, dtype=F64, generator=g) - 1)
    rta = InspectionRTA()
    out = rta(s, u_des)
    G, b = full_qp(s)
    slack = (G @ out["action"][:, :, None])[..., 0] - b
    # keep states away from active-set changes: every row clearly active or clearly inactive
    clear = ((slack.abs() > 1e-3) | (slack.abs() < 1e-12)).all(-1) & ~out["infeasible"]
    clear &= (s[:, :3].norm(dim=-1) - 10).abs() > 0.1
    s, u_des = s[clear][:12], u_des[clear][:12]
    assert s.shape[0] >= 8
    assert torch.autograd.gradcheck(lambda u: rta(s, u)["action"], (u_des.clone().requires_grad_(),))
    assert torch.autograd.gradcheck(lambda x: rta(x, u_des)["action"], (s.clone().requires_grad_(),), atol=1e-5)


def test_intervention_flag():
    rta = InspectionRTA()
    s = torch.tensor([[60.0, 0.0, 0.0, 0.0, 0.0, 0.0]] * 4, dtype=F64)
    u = torch.tensor([[0.1, 0.2, -0.3], [1.005, 0.0, 0.0], [1.02, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=F64)
    out = rta(s, u)
    assert out["intervened"].tolist() == [False, False, True, False]
    assert torch.equal(out["action"][0], u[0])
    # at the collision boundary, full thrust toward the chief is cut
    s = torch.tensor([[10.5, 0.0, 0.0, -0.2, 0.0, 0.0]], dtype=F64)
    out = rta(s, torch.tensor([[-1.0, 0.0, 0.0]], dtype=F64))
    assert out["intervened"].item() and not out["infeasible"].item()
    assert out["action"][0, 0] > -1.0 + 1e-2


def test_infeasible_flagged_and_least_violation():
    rta = InspectionRTA()
    # 0.5 m outside the collision radius closing at 1 m/s: no thrust can satisfy h1's row
    s = torch.tensor([[10.5, 0.0, 0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 10.2, 0.3, 0.0, -0.9]], dtype=F64)
    u_des = torch.tensor([[-1.0, 0.5, 0.0], [0.0, 0.0, -1.0]], dtype=F64)
    out = rta(s, u_des)
    assert out["infeasible"].all()
    assert out["intervened"].all()  # never u_des passed through
    assert (out["action"] - u_des).norm(dim=-1).min() > 0.5
    assert out["action"][0, 0].item() == pytest.approx(1.0)  # full thrust away from the chief
    # the least-violation answer beats 5000 random box points on the weighted violation objective
    G, b, _ = constraint_rows(s, A_CW, B_CW)
    w = rta.violation_weights

    def objective(u):  # [N, K, 3]
        excess = (u @ G.transpose(1, 2) - b[:, None]).clamp_min(0)
        return ((u - u_des[:, None]) ** 2).sum(-1) + 1e6 * (w * excess**2).sum(-1)

    g = torch.Generator().manual_seed(9)
    cand = 2 * torch.rand(2, 5000, 3, dtype=F64, generator=g) - 1
    assert (objective(out["action"][:, None]) <= objective(cand).amin(-1)[:, None] + 1e-9).all()


def test_infeasible_fraction_of_start_states_is_zero():
    s = random_states(4000, seed=10)
    start = s[(s[:, :3].norm(dim=-1) >= 50) & (s[:, :3].norm(dim=-1) <= 100) & (s[:, 3:].norm(dim=-1) <= 0.3)]
    start = start[(barrier_values(start) + torch.tensor([0, -1e-3, -1e-3, -1e-3, -1e-3, -1e-3], dtype=F64) >= 0).all(-1)]
    g = torch.Generator().manual_seed(11)
    out = InspectionRTA()(start, 2 * torch.rand(start.shape[0], 3, dtype=F64, generator=g) - 1)
    assert not out["infeasible"].any()


@pytest.mark.parametrize(
    "state, u_des, match",
    [
        (torch.zeros(4, 5, dtype=F64), torch.zeros(4, 3, dtype=F64), r"state must have shape \[N, 6\]"),
        (torch.zeros(6, dtype=F64), torch.zeros(1, 3, dtype=F64), r"state must have shape \[N, 6\]"),
        (torch.zeros(4, 6, dtype=torch.float32), torch.zeros(4, 3, dtype=F64), "state must be float64.*float32"),
        (torch.zeros(4, 6, dtype=torch.int64), torch.zeros(4, 3, dtype=F64), "state must be float64.*int64"),
        (torch.full((4, 6), float("nan"), dtype=F64), torch.zeros(4, 3, dtype=F64), "state must be finite"),
        ([[60.0, 0, 0, 0, 0, 0]], torch.zeros(1, 3, dtype=F64), "state must be a torch.Tensor"),
        (torch.ones(4, 6, dtype=F64) * 60, torch.zeros(3, 3, dtype=F64), r"u_des must have shape \[N, 3\] with N = 4"),
        (torch.ones(4, 6, dtype=F64) * 60, torch.zeros(4, 3, dtype=torch.float32), "u_des must be float64"),
        (torch.ones(4, 6, dtype=F64) * 60, torch.full((4, 3), float("inf"), dtype=F64), "u_des must be finite"),
    ],
)
def test_bad_input(state, u_des, match):
    with pytest.raises(ValueError, match=match):
        InspectionRTA()(state, u_des)


def test_bad_options():
    with pytest.raises(ValueError, match=r"solver must be one of \['exact', 'qpth'\], got 'cvx'"):
        InspectionRTA(solver="cvx")
    with pytest.raises(ValueError, match="discrete_dt"):
        InspectionRTA(discrete_dt=-1.0)
    for hold in (1e300, float("inf"), float("nan"), 7000.0):  # past one orbit the hold's matrices overflow
        with pytest.raises(ValueError, match=r"discrete_dt must be None or a hold of seconds in \(0, 6118\]"):
            InspectionRTA(discrete_dt=hold)
    for iters in (0, 101, 10**9, 2.0):  # 1e9 re-linearizations would never return
        with pytest.raises(ValueError, match=r"discrete_iters must be an integer in \[1, 100\]"):
            InspectionRTA(discrete_dt=1.0, discrete_iters=iters)


# ---------------------------------------------------------------------------------------------------------
# controllers


def test_lqr_solves_the_riccati_equation():
    A, B = cw_matrices()
    Q = torch.diag(torch.tensor([1.0, 1, 1, 100, 100, 100], dtype=F64))
    R = torch.diag(torch.tensor([1000.0] * 3, dtype=F64))
    X = solve_care(A, B, Q, R)
    residual = A.T @ X + X @ A - X @ B @ torch.linalg.solve(R, B.T) @ X + Q
    assert residual.abs().max() <= 1e-9 * X.abs().max()
    assert (torch.linalg.eigvalsh(X) > 0).all()
    K = lqr_gain()
    assert (torch.linalg.eigvals(A - B @ K).real < 0).all()
    # the gain is solved once; what a caller gets is its own copy: writing to it changes no controller
    state = torch.tensor([[10.0, -5.0, 2.0, 0.01, 0.0, -0.02]], dtype=F64)
    K.zero_()
    assert torch.equal(lqr_control(state), (-(state @ lqr_gain().T)).clamp(-1.0, 1.0))
    assert lqr_control(state).abs().sum() > 0


def test_float64_numpy_inputs_are_taken_as_tensors():
    import numpy as np

    rta = InspectionRTA()
    state = np.array([[60.0, 0.0, 0.0, 0.0, 0.0, 0.0], [20.0, 5.0, 0.0, -0.4, 0.0, 0.0]])
    u_des = np.array([[-1.0, 0.0, 0.0], [-1.0, 0.2, 0.0]])
    out = rta(state, u_des)
    ref = rta(torch.from_numpy(state), torch.from_numpy(u_des))
    assert torch.equal(out["action"], ref["action"])
    # Full thrust at rest 60 m out, toward the chief: h1's row binds, u_x = -12 (alpha(h1) + 3 n^2 x).
    n, a_max = 0.001027, 1 / 12 - 3 * 0.001027**2 * 1000 - 2 * 0.001027
    h1 = (2 * a_max * 50.0) ** 0.5
    expected = -12 * (0.01 * h1 + 0.001 * h1**3 + 3 * n**2 * 60.0)
    assert abs(out["action"][0, 0].item() - expected) < 1e-9


def test_the_fast_paths_agree_with_the_full_enumeration():
    # States 10.5-13.5 m out and closing: most answers come from the single-violated-row fast path.
    g = torch.Generator().manual_seed(11)
    n = 4000
    direction = torch.randn(n, 3, dtype=F64, generator=g)
    direction /= direction.norm(dim=-1, keepdim=True)
    p = direction * (10.5 + 3 * torch.rand(n, 1, dtype=F64, generator=g))
    v = -direction * 0.3 * torch.rand(n, 1, dtype=F64, generator=g) + 0.05 * torch.randn(n, 3, dtype=F64, generator=g)
    state = torch.cat([p, v], -1)
    u_des = 2 * (2 * torch.rand(n, 3, dtype=F64, generator=g) - 1)
    from inspection.rta import qp

    rta = InspectionRTA()
    G, b = full_qp(state)
    G, b = G[:, :6], b[:, :6]  # the six CBF rows; the box goes in as bounds
    lower = torch.full((n, 3), -1.0, dtype=F64)
    upper = torch.full((n, 3), 1.0, dtype=F64)
    fast, fast_ok, _ = qp.solve_qp_exact(G, b, u_des, lower, upper)
    full, full_ok, _ = qp.select_candidate(G, b, u_des, lower, upper)
    assert torch.equal(fast_ok, full_ok) and fast_ok.float().mean() > 0.5
    assert (fast[fast_ok] - full[fast_ok]).abs().max() <= 1e-12
    single, _, found, empty = qp._row_and_box_optimum(G, b, u_des, lower, upper, qp.feasibility_tolerance(G, b, lower, upper))
    assert found.float().mean() > 0.1  # the fast path is exercised
    assert not (empty & full_ok).any()  # the infeasibility test never rejects a feasible problem
    # the filter (axis-speed rows folded into bounds) gives the same answers where the QP is feasible
    # (the filter clips u_des to the box before its QP: compare with the solver on the clipped command)
    boxed, boxed_ok, _ = qp.solve_qp_exact(G, b, u_des.clamp(-1, 1), lower, upper)
    assert torch.allclose(rta(state, u_des)["action"][boxed_ok], boxed[boxed_ok].clamp(-1, 1), atol=1e-9)


# ---------------------------------------------------------------------------------------------------------
# rows and tolerance by hand (docs/filter.md "Constraint rows", "Feasibility tolerance")


def _rows_by_hand(state):
    """(G [6][3], b [6]) of the six continuous-time rows at one state, from the formulas of docs/filter.md written
    out in floats: G_i = -(1/m) dh_i/dv, b_i = dh_i/dp . v + dh_i/dv . f + alpha_term_i, with f the CW drift
    acceleration (3n^2 x + 2n vy, -2n vx, -n^2 z)."""
    n, m = 0.001027, 12.0
    a = 1 / 12 - 3 * n * n * 1000 - 2 * n
    x, y, z, vx, vy, vz = state
    p, v = (x, y, z), (vx, vy, vz)
    f = (3 * n * n * x + 2 * n * vy, -2 * n * vx, -n * n * z)
    dot = lambda u, w: sum(i * j for i, j in zip(u, w))  # noqa: E731
    d = math.sqrt(dot(p, p))
    p_hat = tuple(c / d for c in p)
    v_r = dot(p, v) / d
    dvr_dp = tuple((vi - v_r * ph) / d for vi, ph in zip(v, p_hat))

    def alpha(s, linear, cubic):
        value = linear * s + cubic * s**3
        return value if s >= 0 else 10 * value - 0.01

    rows = []
    # h1 = +-sqrt(2a |d - 10|) + v_r; d/dd of either branch is a / sqrt(2a |d - 10|)
    root = math.sqrt(2 * a * abs(d - 10))
    h1 = (root if d >= 10 else -root) + v_r
    rows.append(([a / root * ph + q for ph, q in zip(p_hat, dvr_dp)], list(p_hat), alpha(h1, 0.01, 0.001)))
    # h2 = +-sqrt(2a |1000 - d|) - v_r, bias -1e-3
    root = math.sqrt(2 * a * abs(1000 - d))
    h2 = (root if d <= 1000 else -root) - v_r
    rows.append(([-a / root * ph - q for ph, q in zip(p_hat, dvr_dp)], [-ph for ph in p_hat], alpha(h2 - 1e-3, 0.01, 0.001)))
    # h3 = 0.2 + 2n sqrt(|p|^2 + 1e-5) - sqrt(|v|^2 + 1e-5), bias -1e-3, alpha 0.05 s + 0.005 s^3
    p_soft, v_soft = math.sqrt(dot(p, p) + 1e-5), math.sqrt(dot(v, v) + 1e-5)
    h3 = 0.2 + 2 * n * p_soft - v_soft
    rows.append(([2 * n * c / p_soft for c in p], [-c / v_soft for c in v], alpha(h3 - 1e-3, 0.05, 0.005)))
    # h4..h6 = 1 - v_j^2, bias -1e-3, alpha 0.1 s + 0.01 s^3
    for j in range(3):
        grad_v = [0.0, 0.0, 0.0]
        grad_v[j] = -2 * v[j]
        rows.append(([0.0, 0.0, 0.0], grad_v, alpha(1 - v[j] ** 2 - 1e-3, 0.1, 0.01)))
    G = [[-g / m for g in grad_v] for _, grad_v, _ in rows]
    b = [dot(grad_p, v) + dot(grad_v, f) + term for grad_p, grad_v, term in rows]
    return G, b


def test_all_six_rows_hand_computed():
    """G and b of h1..h6 (both branches of the signed roots and of the strengthening term) against the formulas
    written out in floats; h3's alpha and h1/h2's slopes have no other hand check."""
    states = [
        (30.0, 40.0, 0.0, 0.1, -0.2, 0.05),  # everything safe, s >= 0
        (-70.0, 25.0, 40.0, -0.2, 0.1, 0.15),  # a generic point, every component non-zero
        (0.0, 8.0, 0.0, 0.0, 0.3, 0.0),  # inside r_c (h1's minus branch, s1 < 0) and h3 < 0 (its 10 alpha - 0.01)
        (3.0, -4.0, 1200.0, 0.2, 0.0, -0.3),  # outside r_max: h2's minus branch, s2 < 0
        (80.0, -20.0, 10.0, 0.95, -0.6, 0.4),  # fast: h3 < 0 far out
    ]
    G, b, _ = constraint_rows(torch.tensor(states, dtype=F64), A_CW, B_CW)
    for k, state in enumerate(states):
        G_hand, b_hand = _rows_by_hand(state)
        assert G[k].tolist() == [pytest.approx(row, rel=1e-12, abs=1e-15) for row in G_hand], k
        assert b[k].tolist() == pytest.approx(b_hand, rel=1e-10, abs=1e-14), k
    # the branches meant: s1 < 0 at state 2, s2 < 0 at state 3, s3 < 0 at states 2 and 4
    h = barrier_values(torch.tensor(states, dtype=F64))
    assert h[2, 0] < 0 and h[3, 1] < 0 and h[2, 2] < 0 and h[4, 2] < 0 and (h[:2] > 1e-3).all()


def test_a_row_crossed_by_more_than_its_tolerance_is_projected():
    """At rest 60 m out on x, h1's row is -u_x / 12 <= b1 with b1 = 3 n^2 60 + alpha(sqrt(2 a 50)) (by hand), so
    the optimum of a command below u_x = -12 b1 is on that line. A command crossing it by 30 times the row's
    tolerance 1e-9 (1 + |b1| + 1/12) (docs/filter.md) is projected onto it, not passed as if it held."""
    n = 0.001027
    a = 1 / 12 - 3 * n * n * 1000 - 2 * n
    h1 = math.sqrt(2 * a * 50.0)
    b1 = 3 * n * n * 60 + 0.01 * h1 + 0.001 * h1**3
    u_line = -12 * b1
    tol = 1e-9 * (1 + abs(b1) + 1 / 12)
    state = torch.tensor([[60.0, 0.0, 0.0, 0.0, 0.0, 0.0]] * 2, dtype=F64)
    u_des = torch.tensor([[u_line - 12 * 30 * tol, 0.2, -0.1], [u_line + 12 * 30 * tol, 0.2, -0.1]], dtype=F64)
    out = InspectionRTA()(state, u_des)
    assert not out["infeasible"].any()
    assert out["action"][0].tolist() == pytest.approx([u_line, 0.2, -0.1], abs=1e-12)  # onto the line
    assert torch.equal(out["action"][1], u_des[1])  # on the safe side: passed as it is
