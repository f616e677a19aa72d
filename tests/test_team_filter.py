"""The team filter (``inspection.rta.team.TeamRTA``, docs/teams.md) against independent computations.

The pair barrier is rebuilt here from its formula (``reference_pair_h``), its gradient by autograd of that
formula, its rate by finite differences along the exact CW flow of both deputies (``dynamics.step``). The QPs
are rebuilt here from those rows (and ``cbf.constraint_rows`` for the six, which tests/test_rta.py checks by
hand) and solved by cvxpy (Clarabel, tight tolerances); optimality is also certified by multipliers found
here by non-negative least squares. No expected value comes from the code under test.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
import torch

from inspection.dynamics import cw_matrices, step
from inspection.rta import A_MAX, InspectionRTA
from inspection.rta.cbf import constraint_rows
from inspection.rta.least_violation import solve_min_violation, solve_min_violation_active_set
from inspection.rta.qp import solve_qp_active_set
from inspection.rta.team import TeamRTA, pair_barrier

cp = pytest.importorskip("cvxpy")
nnls = pytest.importorskip("scipy.optimize").nnls

F64 = torch.float64
A_CW, B_CW = cw_matrices()
R = 10.0
ROOT = Path(__file__).resolve().parents[1]
MODES = ("decentralized", "centralized")


# ---------------------------------------------------------------------------------------------------------
# independent pieces


def reference_pair_h(xi: torch.Tensor, xj: torch.Tensor) -> torch.Tensor:
    """h_ij [...] from the formula: +-sqrt(4 a_max |d - R|) + dp.dv / d (- inside R)."""
    dp, dv = xi[..., :3] - xj[..., :3], xi[..., 3:] - xj[..., 3:]
    d = dp.norm(dim=-1)
    root = torch.sqrt(4 * A_MAX * (d - R).abs())
    return torch.where(d >= R, root, -root) + (dp * dv).sum(-1) / d


def reference_pair_grad(xi: torch.Tensor, xj: torch.Tensor) -> torch.Tensor:
    """dh_ij/dx_i [N, 6] by autograd of ``reference_pair_h``."""
    xi = xi.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(reference_pair_h(xi, xj).sum(), xi)
    return g


def reference_alpha(h: torch.Tensor) -> torch.Tensor:
    """The pair row's strengthening term: alpha(s) = 0.01 s + 0.001 s^3, s = h; 10 alpha(s) - 0.01 where s < 0."""
    alpha = 0.01 * h + 0.001 * h**3
    return torch.where(h >= 0, alpha, 10 * alpha - 0.01)


def reference_rows(states: torch.Tensor, mode: str, team: int):
    """The QP(s) of one team, rebuilt: centralized -> one (G [K, 3M], b [K]); decentralized -> a list of M
    (G [K_i, 3], b [K_i]). The six rows from ``cbf.constraint_rows``; the pair rows from the formula above."""
    s = states[team]
    M = s.shape[0]
    G6, b6, _ = constraint_rows(s, A_CW, B_CW)  # [M, 6, 3]
    if mode == "decentralized":
        out = []
        for i in range(M):
            G, b = [G6[i]], [b6[i]]
            for j in range(M):
                if j != i:
                    g = reference_pair_grad(s[i:i + 1], s[j:j + 1])[0]
                    h = reference_pair_h(s[i], s[j])
                    # g.(A (x_i - x_j) + B u_i) + alpha >= 0   (u_j = 0)
                    G.append(-(g @ B_CW)[None])
                    b.append((g @ (A_CW @ (s[i] - s[j])) + reference_alpha(h))[None])
            out.append((torch.cat(G), torch.cat(b)))
        return out
    G = torch.zeros(6 * M, 3 * M, dtype=F64)
    for i in range(M):
        G[6 * i:6 * i + 6, 3 * i:3 * i + 3] = G6[i]
    rows, rhs = [G], [b6.reshape(-1)]
    for i in range(M):
        for j in range(i + 1, M):
            g = reference_pair_grad(s[i:i + 1], s[j:j + 1])[0]
            h = reference_pair_h(s[i], s[j])
            row = torch.zeros(1, 3 * M, dtype=F64)
            row[0, 3 * i:3 * i + 3] = -(g @ B_CW)
            row[0, 3 * j:3 * j + 3] = g @ B_CW
            rows.append(row)
            rhs.append((g @ (A_CW @ (s[i] - s[j])) + reference_alpha(h))[None])
    return torch.cat(rows), torch.cat(rhs)


def cvxpy_qp(G: torch.Tensor, b: torch.Tensor, target: torch.Tensor):
    """min |u - target|^2 s.t. G u <= b, |u|_inf <= 1 by Clarabel: (u or None if infeasible)."""
    u = cp.Variable(G.shape[1])
    problem = cp.Problem(cp.Minimize(cp.sum_squares(u - target.numpy())), [G.numpy() @ u <= b.numpy(), cp.abs(u) <= 1])
    problem.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    if problem.status in ("infeasible", "infeasible_inaccurate"):
        return None
    assert problem.status == "optimal", problem.status
    return torch.tensor(u.value, dtype=F64)


def kkt_residual(G: torch.Tensor, b: torch.Tensor, target: torch.Tensor, u: torch.Tensor):
    """(primal, stationarity) of min |u - t|^2 s.t. G u <= b, |u| <= 1 at u: the worst scaled row excess and the
    residual |2 (u - t) + A^T l| with l >= 0 by non-negative least squares on the rows within 1e-7 of binding."""
    n = G.shape[1]
    A = torch.cat([G, torch.eye(n, dtype=F64), -torch.eye(n, dtype=F64)])
    c = torch.cat([b, torch.ones(2 * n, dtype=F64)])
    scale = 1 + c.abs() + A.abs().sum(-1)
    excess = (A @ u - c) / scale
    near = excess > -1e-7
    grad = 2 * (u - target)
    if not bool(near.any()):
        return excess.max().item(), grad.norm().item()
    _, residual = nnls(A[near].T.numpy(), -grad.numpy())
    return excess.max().item(), residual


def team_states(n: int, M: int, seed: int, spread: float = 14.0, closing: float = 0.8, centre: float = 200.0):
    """[n, M, 6]: M deputies within ~``spread`` m of a point ``centre`` m from the chief, drifting toward their
    centroid at up to ``closing`` m/s (pair rows active, some infeasible), and u_des [n, M, 3] toward the
    centroid plus noise."""
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(n, 1, 3, dtype=F64, generator=g)
    c = centre * c / c.norm(dim=-1, keepdim=True)
    offset = torch.randn(n, M, 3, dtype=F64, generator=g)
    offset = offset - offset.mean(1, keepdim=True)
    offset = spread * offset / offset.norm(dim=-1, keepdim=True).clamp_min(1e-9) * (0.6 + 0.4 * torch.rand(n, M, 1, dtype=F64, generator=g))
    inward = -offset / offset.norm(dim=-1, keepdim=True)
    v = closing * torch.rand(n, M, 1, dtype=F64, generator=g) * inward + 0.05 * torch.randn(n, M, 3, dtype=F64, generator=g)
    u = inward + 0.5 * torch.randn(n, M, 3, dtype=F64, generator=g)
    return torch.cat([c + offset, v], -1), u


# ---------------------------------------------------------------------------------------------------------
# the pair barrier and its row


def pair_samples(n: int, seed: int, inside: bool):
    g = torch.Generator().manual_seed(seed)
    xi = torch.cat([100 * torch.randn(n, 3, dtype=F64, generator=g), 0.3 * torch.randn(n, 3, dtype=F64, generator=g)], -1)
    direction = torch.randn(n, 3, dtype=F64, generator=g)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    d = (3 + 6 * torch.rand(n, 1, dtype=F64, generator=g)) if inside else (10.5 + 40 * torch.rand(n, 1, dtype=F64, generator=g))
    xj = xi + torch.cat([d * direction, 0.4 * torch.randn(n, 3, dtype=F64, generator=g)], -1)
    return xi, xj


@pytest.mark.parametrize("inside", [False, True], ids=["d>R", "d<R"])
def test_pair_barrier_and_gradient_against_the_formula(inside):
    xi, xj = pair_samples(64, seed=1, inside=inside)
    h, g = pair_barrier(torch.stack([xi, xj], 1))
    assert torch.allclose(h[:, 0, 1], reference_pair_h(xi, xj), rtol=1e-12, atol=1e-12)
    assert torch.equal(h[:, 0, 1], h[:, 1, 0]) and torch.isinf(h[:, 0, 0]).all()
    assert torch.allclose(g[:, 0, 1], reference_pair_grad(xi, xj), rtol=1e-10, atol=1e-12)
    assert torch.allclose(g[:, 1, 0], -g[:, 0, 1], rtol=0, atol=1e-15)
    assert torch.equal(pair_barrier(torch.stack([xi, xj], 1), gradient=False)[0], h)  # the filter's output path
    assert bool(((xi - xj)[:, :3].norm(dim=-1) < R).all()) == inside  # the branch meant


@pytest.mark.parametrize("inside", [False, True], ids=["d>R", "d<R"])
def test_pair_row_is_the_rate_of_h_along_the_cw_flow(inside):
    """(h(t+dt) - h(t))/dt with both deputies flown by dynamics.step under their controls (Richardson-extrapolated)
    equals grad h . x' of the code, and the joint row's slack b - G u equals that rate plus alpha(h); the
    decentralized row of deputy i the same with u_j = 0."""
    xi, xj = pair_samples(64, seed=2, inside=inside)
    g = torch.Generator().manual_seed(3)
    ui, uj = (2 * torch.rand(64, 3, dtype=F64, generator=g) - 1 for _ in range(2))

    def rate(ui, uj, dt):
        h0 = reference_pair_h(xi, xj)
        return (reference_pair_h(step(xi, ui, dt), step(xj, uj, dt)) - h0) / dt

    fd = lambda ui, uj: 2 * rate(ui, uj, 5e-4) - rate(ui, uj, 1e-3)  # noqa: E731
    h, grad = pair_barrier(torch.stack([xi, xj], 1))
    xdot_i, xdot_j = xi @ A_CW.T + ui @ B_CW.T, xj @ A_CW.T + uj @ B_CW.T
    code_rate = (grad[:, 0, 1] * (xdot_i - xdot_j)).sum(-1)
    expected = fd(ui, uj)
    assert torch.allclose(code_rate, expected, rtol=1e-6, atol=1e-8), (code_rate - expected).abs().max()

    rta = TeamRTA("centralized")
    C, d, _ = rta._pair_rows(*rta.protected_states(torch.stack([xi, xj], 1)))
    u = torch.cat([ui, uj], -1)
    slack = d[:, 0] - (C[:, 0] * u).sum(-1)
    assert torch.allclose(slack, expected + reference_alpha(h[:, 0, 1]), rtol=1e-6, atol=1e-8)

    G_i, b_i, _ = rta.pair_rows(*rta.protected_states(torch.stack([xi, xj], 1)))  # deputy 0's row with deputy 1
    slack_i = b_i[:, 0, 0] - (G_i[:, 0, 0] * ui).sum(-1)
    assert torch.allclose(slack_i, fd(ui, torch.zeros_like(uj)) + reference_alpha(h[:, 0, 1]), rtol=1e-6, atol=1e-8)


# ---------------------------------------------------------------------------------------------------------
# the two QPs against brute force


@pytest.mark.parametrize("M", [2, 3, 5])
def test_centralized_against_cvxpy_and_kkt(M):
    n = {2: 40, 3: 30, 5: 10}[M]
    states, u_des = team_states(n, M, seed=10 + M, spread=14.0 * math.sqrt(M / 2))
    out = TeamRTA("centralized")(states, u_des)
    feasible_seen = pair_active = 0
    for k in range(n):
        G, b = reference_rows(states, "centralized", k)
        target = u_des[k].reshape(-1).clamp(-1, 1)
        ref = cvxpy_qp(G, b, target)
        assert out["infeasible"][k].item() == (ref is None), k
        if ref is None:
            continue
        feasible_seen += 1
        u = out["action"][k].reshape(-1)
        assert (u - ref).abs().max().item() <= 1e-6, (k, u, ref)
        primal, stationarity = kkt_residual(G, b, target, u)
        assert primal <= 1e-9 and stationarity <= 1e-8, (k, primal, stationarity)
        pair_active += int(((G[6 * M:] @ u - b[6 * M:]).abs() <= 1e-7 * (1 + b[6 * M:].abs())).any())
    assert feasible_seen >= n // 2 and pair_active >= n // 5, (feasible_seen, pair_active)


@pytest.mark.parametrize("M", [2, 3])
def test_decentralized_against_cvxpy_per_deputy(M):
    n = 30
    states, u_des = team_states(n, M, seed=20 + M)
    out = TeamRTA("decentralized")(states, u_des)
    checked = pair_active = 0
    for k in range(n):
        infeasible = False
        for i, (G, b) in enumerate(reference_rows(states, "decentralized", k)):
            target = u_des[k, i].clamp(-1, 1)
            ref = cvxpy_qp(G, b, target)
            if ref is None:
                infeasible = True
                continue
            u = out["action"][k, i]
            assert (u - ref).abs().max().item() <= 1e-6, (k, i, u, ref)
            primal, stationarity = kkt_residual(G, b, target, u)
            assert primal <= 1e-9 and stationarity <= 1e-8, (k, i, primal, stationarity)
            checked += 1
            pair_active += int(((G[6:] @ u - b[6:]).abs() <= 1e-7 * (1 + b[6:].abs())).any())
        assert out["infeasible"][k].item() == infeasible, k
    assert checked >= n and pair_active >= n // 4, (checked, pair_active)


def test_modes_agree_where_no_pair_row_binds():
    """Two deputies on opposite sides of the chief, 10.5-30 m out and closing on it (their chief-collision rows
    bind), a third 300 m out: no pair row binds in either mode (checked on rows rebuilt here), one answer."""
    g = torch.Generator().manual_seed(30)
    n, M = 64, 3
    base = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0]], dtype=F64)
    direction = base + 0.2 * torch.randn(n, M, 3, dtype=F64, generator=g)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    radius = torch.cat([10.5 + 20 * torch.rand(n, 2, 1, dtype=F64, generator=g), torch.full((n, 1, 1), 300.0, dtype=F64)], 1)
    v = -0.2 * torch.rand(n, M, 1, dtype=F64, generator=g) * direction + 0.05 * torch.randn(n, M, 3, dtype=F64, generator=g)
    states = torch.cat([radius * direction, v], -1)
    u_des = -direction + 0.3 * torch.randn(n, M, 3, dtype=F64, generator=g)
    dec, cen = TeamRTA("decentralized")(states, u_des), TeamRTA("centralized")(states, u_des)
    assert dec["intervened"].any()  # the six rows do bind
    for k in range(n):  # and no pair row does, in either mode (rows rebuilt here)
        G, b = reference_rows(states, "centralized", k)
        assert (G[6 * M:] @ dec["action"][k].reshape(-1) - b[6 * M:] < -1e-6).all()
        for i, (G, b) in enumerate(reference_rows(states, "decentralized", k)):
            assert (G[6:] @ dec["action"][k, i] - b[6:] < -1e-6).all()
    assert torch.allclose(dec["action"], cen["action"], rtol=0, atol=1e-12)
    assert torch.equal(dec["infeasible"], cen["infeasible"])


@pytest.mark.parametrize("discrete_dt", [None, 10.0], ids=["continuous", "discrete"])
@pytest.mark.parametrize("mode", MODES)
def test_one_deputy_is_the_single_filter_bit_for_bit(mode, discrete_dt):
    g = torch.Generator().manual_seed(40)
    n = 2000
    d = torch.randn(n, 3, dtype=F64, generator=g)
    d = d / d.norm(dim=-1, keepdim=True)
    p = d * (9 + 40 * torch.rand(n, 1, dtype=F64, generator=g))
    v = -0.6 * torch.rand(n, 1, dtype=F64, generator=g) * d + 0.3 * torch.randn(n, 3, dtype=F64, generator=g)
    s = torch.cat([p, v], -1)
    u = 10 ** (3 * torch.rand(n, 1, dtype=F64, generator=g)) * torch.randn(n, 3, dtype=F64, generator=g)
    team = TeamRTA(mode, discrete_dt=discrete_dt)(s[:, None], u[:, None])
    single = InspectionRTA(discrete_dt=discrete_dt)(s, u)
    assert single["infeasible"].any() and single["intervened"].any()  # the set holds hard states too
    assert torch.equal(team["action"][:, 0], single["action"])
    assert torch.equal(team["intervened"][:, 0], single["intervened"])
    assert torch.equal(team["infeasible"], single["infeasible"])
    assert torch.equal(team["h"][:, 0], single["h"])


@pytest.mark.parametrize("mode", MODES)
def test_gradcheck_with_an_active_pair_row(mode):
    """Two deputies 13 m apart closing at 0.4 m/s, commanded toward each other: the pair row binds (checked),
    and d action / d u_des is the derivative on that active set (torch.autograd.gradcheck, float64)."""
    states = torch.tensor([[[200.0, 0.0, 0.0, 0.2, 0.0, 0.0], [213.0, 1.0, 0.5, -0.2, 0.0, 0.0]]], dtype=F64)
    u_des = torch.tensor([[[0.5, 0.3, -0.2], [-0.6, 0.1, 0.25]]], dtype=F64, requires_grad=True)
    rta = TeamRTA(mode)
    out = rta(states, u_des.detach())
    assert out["intervened"].all() and not out["infeasible"].any()
    G, b = reference_rows(states, mode, 0) if mode == "centralized" else reference_rows(states, mode, 0)[0]
    u = out["action"][0].reshape(-1) if mode == "centralized" else out["action"][0, 0]
    pair = slice(12, None) if mode == "centralized" else slice(6, None)
    assert ((G[pair] @ u - b[pair]).abs() <= 1e-9).all()  # the pair row is the one that binds
    assert torch.autograd.gradcheck(lambda x: rta(states, x)["action"], (u_des,), eps=1e-6, atol=1e-7)


def test_active_set_solver_in_24_variables_against_cvxpy():
    """qp.solve_qp_active_set on generic random QPs (n = 24, 60 rows, box): cvxpy's answer and status."""
    g = torch.Generator().manual_seed(50)
    N, K, n = 24, 60, 24
    C = torch.randn(N, K, n, dtype=F64, generator=g)
    d = torch.rand(N, K, dtype=F64, generator=g) * 2 - 0.3
    t = 2 * torch.randn(N, n, dtype=F64, generator=g)
    box = torch.ones(N, n, dtype=F64)
    u, certified, infeasible, _ = solve_qp_active_set(C, d, t, -box, box)
    assert (certified ^ infeasible).all()
    for k in range(N):
        ref = cvxpy_qp(C[k], d[k], t[k])
        assert infeasible[k].item() == (ref is None), k
        if ref is not None:
            assert (u[k] - ref).abs().max().item() <= 1e-6
            primal, stationarity = kkt_residual(C[k], d[k], t[k], u[k])
            assert primal <= 1e-9 and stationarity <= 1e-8
    assert certified.sum() >= N // 3


def test_least_violation_in_n_variables():
    """solve_min_violation_active_set: in 3 variables the same answer as solve_min_violation (certified by its
    enumeration in tests/test_rta_adversarial.py); in 9, no box point has a smaller objective than cvxpy's."""
    g = torch.Generator().manual_seed(60)
    G = torch.randn(200, 6, 3, dtype=F64, generator=g)
    b = torch.randn(200, 6, dtype=F64, generator=g) - 1.5
    t = (2 * torch.rand(200, 3, dtype=F64, generator=g) - 1)
    w = torch.tensor([100.0, 1, 1, 10, 10, 10], dtype=F64)
    u, certified = solve_min_violation_active_set(G, b, t, w)
    assert certified.all() and torch.allclose(u, solve_min_violation(G, b, t, w), rtol=0, atol=1e-9)
    u0, certified0 = solve_min_violation_active_set(G, b, t, w, max_newton=0)  # the (u, s) QP path alone
    assert certified0.all() and torch.allclose(u0, u, rtol=0, atol=1e-9)

    G = torch.randn(64, 10, 9, dtype=F64, generator=g)
    b = torch.randn(64, 10, dtype=F64, generator=g) - 2.0
    t = 2 * torch.rand(64, 9, dtype=F64, generator=g) - 1
    w = torch.rand(10, dtype=F64, generator=g) * 10 + 1
    u, certified = solve_min_violation_active_set(G, b, t, w)
    assert certified.all() and (u.abs() <= 1).all()
    # f is convex and C^1: u is its minimizer over the box iff the gradient vanishes on the free coordinates
    # and points out of the box on the held ones (computed here from f's formula)
    excess = ((G @ u[:, :, None])[..., 0] - b).clamp_min(0.0)
    terms = 2e6 * (w * excess)[..., None] * G
    grad = 2 * (u - t) + terms.sum(1)
    # rounding: u is known to ~1e-16, and f's Hessian is ~penalty |G|^2, so its gradient to ~1e-16 penalty |G|^2
    hessian = 2e6 * ((w * (excess > 0))[..., None] * G.abs() * G.abs().sum(-1, keepdim=True)).sum(1)
    scale = 1e-9 * (1 + 2 * (u - t).abs() + terms.abs().sum(1)) + 1e-15 * hessian
    held_up, held_down = u >= 1 - 1e-12, u <= -1 + 1e-12
    assert (excess.amax(-1) > 1e-3).float().mean() > 0.9  # nearly all instances are infeasible indeed
    assert torch.where(held_up, grad <= scale, torch.where(held_down, grad >= -scale, grad.abs() <= scale)).all()
    # and no random box point does better
    trial = (u[:, None] + 0.01 * torch.randn(64, 256, 9, dtype=F64, generator=g)).clamp(-1, 1)
    f = lambda x: ((x - t[:, None]) ** 2).sum(-1) + 1e6 * (w * ((x @ G.transpose(1, 2)) - b[:, None]).clamp_min(0) ** 2).sum(-1)  # noqa: E731
    assert (f(trial) >= f(u[:, None]) * (1 - 1e-12)).all()


# ---------------------------------------------------------------------------------------------------------
# adversarial inputs


@pytest.mark.parametrize("discrete_dt", [None, 10.0], ids=["continuous", "discrete"])
@pytest.mark.parametrize("mode", MODES)
def test_singular_pair_geometry_stays_finite(mode, discrete_dt):
    """d = R exactly and d = 0 (two deputies at one point): finite h, rows and answers, in the box."""
    states = torch.tensor(
        [
            [[200.0, 0, 0, 0.1, 0, 0], [210.0, 0, 0, -0.1, 0, 0]],  # d = R exactly
            [[200.0, 0, 0, 0.0, 0, 0], [200.0, 0, 0, 0.0, 0, 0]],  # one point, at rest
            [[0.0, 200, 0, 0.3, 0, 0], [0.0, 200, 0, -0.2, 0.1, 0]],  # one point, moving
        ],
        dtype=F64,
    )
    u_des = torch.tensor([[[1.0, 0, 0], [-1.0, 0, 0]]] * 3, dtype=F64)
    rta = TeamRTA(mode, discrete_dt=discrete_dt)
    h, g = pair_barrier(states)
    assert h[0, 0, 1].item() == pytest.approx(-0.2, abs=1e-11)  # sqrt(0) (floored: 1e-12) + dp.dv/d = -2 / 10
    for t in (h[:, 0, 1], g, *rta._pair_rows(*rta.protected_states(states))[:2]):
        assert torch.isfinite(t).all()
    out = rta(states, u_des)
    assert torch.isfinite(out["action"]).all() and (out["action"].abs() <= 1).all()
    # at d = R, closing: the row pushes the pair apart (the x thrusts turn away from each other)
    assert out["action"][0, 0, 0] < 1.0 and out["action"][0, 1, 0] > -1.0


@pytest.mark.parametrize("discrete_dt", [None, 10.0], ids=["continuous", "discrete"])
@pytest.mark.parametrize("mode", MODES)
def test_huge_commands_are_clipped_first(mode, discrete_dt):
    states, u_des = team_states(16, 3, seed=70)
    rta = TeamRTA(mode, discrete_dt=discrete_dt)
    for m in (1e12, 1e300):
        huge = m * u_des
        out = rta(states, huge)
        assert torch.isfinite(out["action"]).all() and (out["action"].abs() <= 1).all()
        assert torch.equal(out["action"], rta(states, huge.clamp(-1, 1))["action"])
        assert out["intervened"].all()


@pytest.mark.parametrize("mode", MODES)
def test_bad_input_is_refused_with_a_clear_error(mode):
    rta = TeamRTA(mode)
    states, u_des = team_states(4, 2, seed=80)
    bad = states.clone()
    bad[1, 0, 2] = float("nan")
    with pytest.raises(ValueError, match=r"states must be finite; teams \[1\] hold NaN"):
        rta(bad, u_des)
    bad_u = u_des.clone()
    bad_u[2, 1, 0] = float("inf")
    with pytest.raises(ValueError, match=r"u_des must be finite; teams \[2\]"):
        rta(states, bad_u)
    with pytest.raises(ValueError, match=r"states must be a tensor of shape \[N, M, 6\]"):
        rta(states[:, 0], u_des)
    with pytest.raises(ValueError, match=r"u_des must be a tensor of shape \[N, M, 3\] = \[4, 2, 3\]"):
        rta(states, u_des[..., :2])
    with pytest.raises(ValueError, match="1 to 8 deputies.*M = 9"):
        rta(torch.zeros(1, 9, 6, dtype=F64), torch.zeros(1, 9, 3, dtype=F64))
    with pytest.raises(ValueError, match="float64"):
        rta(states.float(), u_des)
    with pytest.raises(ValueError, match="float64"):
        rta(states, u_des.float())
    with pytest.raises(ValueError, match=r"mode must be one of \['decentralized', 'centralized'\], got 'central'"):
        TeamRTA("central")


@pytest.mark.parametrize("discrete_dt", [None, 10.0], ids=["continuous", "discrete"])
@pytest.mark.parametrize("mode", MODES)
def test_empty_batch(mode, discrete_dt):
    out = TeamRTA(mode, discrete_dt=discrete_dt)(torch.zeros(0, 3, 6, dtype=F64), torch.zeros(0, 3, 3, dtype=F64))
    assert out.batch_size == torch.Size([0])
    assert out["action"].shape == (0, 3, 3) and out["intervened"].shape == (0, 3)
    assert out["infeasible"].shape == (0,) and out["h"].shape == (0, 3, 6) and out["h_pair"].shape == (0, 3, 3)


@pytest.mark.parametrize("mode", MODES)
def test_infeasible_states_are_flagged_with_a_finite_answer_that_pushes_apart(mode):
    """Two deputies 9 m apart (inside R) closing at 2 m/s: no thrust in the box satisfies the pair row."""
    g = torch.Generator().manual_seed(90)
    n = 16
    axis = torch.randn(n, 3, dtype=F64, generator=g)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    centre = torch.tensor([0.0, 300.0, 0.0], dtype=F64)
    pi, pj = centre - 4.5 * axis, centre + 4.5 * axis
    states = torch.stack([torch.cat([pi, 1.0 * axis], -1), torch.cat([pj, -1.0 * axis], -1)], 1)
    u_des = torch.stack([axis, -axis], 1)  # toward each other
    out = TeamRTA(mode)(states, u_des)
    assert out["infeasible"].all()
    a = out["action"]
    assert torch.isfinite(a).all() and (a.abs() <= 1).all()
    apart = ((a[:, 0] - a[:, 1]) * (pi - pj)).sum(-1)  # relative thrust along p_i - p_j
    assert (apart > 0).all()


PAPER_WEIGHTS = [100.0, 1.0, 1.0, 10.0, 10.0, 10.0]  # h1..h6, docs/filter.md "Least-violation fallback"


def cvxpy_least_violation(G: torch.Tensor, b: torch.Tensor, target: torch.Tensor, pair_weight: float) -> torch.Tensor:
    """argmin over |u|_inf <= 1 of |u - target|^2 + 1e6 sum_r w_r max(0, G_r u - b_r)^2 by Clarabel, for the rows of
    ``reference_rows`` (each deputy's six, weighted 100, 1, 1, 10, 10, 10, then the pair rows, ``pair_weight``).
    The objective is divided by 1e6: the same minimizer, a better scaled problem."""
    six = 6 * (G.shape[1] // 3)
    weights = torch.tensor(PAPER_WEIGHTS * (six // 6) + [pair_weight] * (G.shape[0] - six), dtype=F64)
    u = cp.Variable(G.shape[1])
    excess = cp.pos(G.numpy() @ u - b.numpy())
    objective = 1e-6 * cp.sum_squares(u - target.numpy()) + cp.sum(cp.multiply(weights.numpy(), cp.square(excess)))
    problem = cp.Problem(cp.Minimize(objective), [cp.abs(u) <= 1])
    problem.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-10)
    assert problem.status == "optimal", problem.status
    return torch.tensor(u.value, dtype=F64)


@pytest.mark.parametrize("mode", MODES)
def test_least_violation_weighs_a_pair_row_like_the_chief_collision(mode):
    """Infeasible teams: the answer is cvxpy's least-violation control over the rows rebuilt here, weight 100 on a
    pair row (docs/teams.md) and the paper's on each deputy's six. In the two built teams deputy 0 flees its
    teammate 9 m behind (inside R) at over 1 m/s: the pair row asks for thrust away from the teammate, the speed
    rows for braking. With the pair row at weight 1 braking wins: that answer is another one (checked)."""
    built = torch.tensor([[[300.0, 0, 0, 1.1, 0, 0], [291.0, 0.5, 0, 1.8, 0, 0]],
                          [[0, -250.0, 40, 0, -1.05, 0.1], [0.3, -241.5, 40, 0, -1.9, 0.1]]], dtype=F64)
    built_u = torch.tensor([[[0.2, 0.1, 0], [0.3, 0, 0.1]], [[0, 0.3, 0], [0.1, -0.5, 0]]], dtype=F64)
    crowded, crowded_u = team_states(16, 2, seed=91, spread=8.0, closing=1.5)
    states, u_des = torch.cat([built, crowded]), torch.cat([built_u, crowded_u])
    out = TeamRTA(mode)(states, u_des)
    assert out["infeasible"][:2].all() and out["infeasible"].sum() >= 8
    for k in out["infeasible"].nonzero()[:, 0].tolist():
        if mode == "centralized":
            G, b = reference_rows(states, mode, k)
            problems = [(G, b, u_des[k].reshape(-1).clamp(-1, 1), out["action"][k].reshape(-1))]
        else:
            problems = [(G, b, u_des[k, i].clamp(-1, 1), out["action"][k, i])
                        for i, (G, b) in enumerate(reference_rows(states, mode, k))]
        for G, b, target, u in problems:
            expected = cvxpy_least_violation(G, b, target, 100.0)
            assert (u - expected).abs().max().item() <= 1e-6, (k, u, expected)
        if k < 2:  # a built team: deputy 0's controls (the first three in either mode) under a weak pair row
            G, b, target, u = problems[0]
            weak = cvxpy_least_violation(G, b, target, 1.0)
            assert (u[:3] - weak[:3]).abs().max().item() > 0.5, (k, u, weak)


# ---------------------------------------------------------------------------------------------------------
# closed loop


def closed_loop_module():
    spec = importlib.util.spec_from_file_location("team_filter_closed_loop", ROOT / "benchmarks" / "team_filter_closed_loop.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("M", [2, 3])
def test_closed_loop_adversary_short(M):
    """12 teams (m = 1, 1e3, 1e12 N), 400 steps of 0.2 s, both modes: no pair sample and no chief sample below
    10 m; unfiltered, the same runs collide."""
    torch.set_num_threads(1)
    sim = closed_loop_module().simulate
    crash = sim(M, "none", teams=12, steps=400)
    assert crash["min_pair_distance"] < R, crash
    for mode in MODES:
        res = sim(M, mode, teams=12, steps=400)
        assert res["min_pair_distance"] >= R and res["min_chief_distance"] >= R, (mode, res)


def test_closed_loop_samples_see_the_path_between_control_instants():
    """``samples`` splits each hold into equal parts of the same held thrust: the path is the same (a ZOH of dt/K
    K times is one of dt), so the minima over more samples are at most those over the control instants, and at a
    1 s hold with unfiltered pushes strictly below (the closest approach falls between instants)."""
    torch.set_num_threads(1)
    sim = closed_loop_module().simulate
    for mode in ("none", "centralized"):
        once = sim(3, mode, teams=6, steps=60, dt=1.0)
        fine = sim(3, mode, teams=6, steps=60, dt=1.0, samples=20)
        assert fine["min_pair_distance"] <= once["min_pair_distance"] + 1e-9, (mode, once, fine)
        assert fine["min_chief_distance"] <= once["min_chief_distance"] + 1e-9, (mode, once, fine)
    crash_once, crash_fine = (sim(3, "none", teams=6, steps=60, dt=1.0, samples=k)["min_pair_distance"] for k in (1, 20))
    assert crash_fine < crash_once - 1e-3


@pytest.mark.slow
def test_closed_loop_adversary_long(tmp_path):
    """The long version: M = 2, 3, 5, 200 teams of 2000 s each, both modes (benchmarks/team_filter_closed_loop.py).

    The centralized mode keeps every sample out of both spheres. The decentralized mode (the reference's
    semantics: each deputy assumes its teammates drift) has no joint guarantee and leaks into both spheres under
    this adversary (results/team_filter_closed_loop.json, per M and dt); at dt = 0.2 s and M = 2, 3, 5 its check is
    that the leak stays below 1 cm."""
    result = closed_loop_module().main(["--teams", "2", "3", "5", "--dt", "0.2", "--out", str(tmp_path / "closed_loop.json")])
    for row in result["results"]:
        floor = R if row["mode"] == "centralized" else R - 1e-2
        assert row["min_pair_distance"] >= floor and row["min_chief_distance"] >= floor, row
    assert all(math.isfinite(row["min_pair_distance"]) for row in result["results"])


# ---------------------------------------------------------------------------------------------------------
# discrete time (the 10 s training step): TeamRTA(discrete_dt=...)

DT = 10.0


def reference_zoh(dt: float):
    """Phi [6, 6], Gamma [6, 3] of the exact zero-order hold, from the matrix exponential of [[A, B], [0, 0]] dt."""
    aug = torch.zeros(9, 9, dtype=F64)
    aug[:6, :6], aug[:6, 6:] = A_CW, B_CW
    E = torch.matrix_exp(aug * dt)
    return E[:6, :6], E[:6, 6:]


def reference_smooth_pair(rel: torch.Tensor) -> torch.Tensor:
    """g = 4 a_max (d - R) + v_r |v_r| of a relative state [..., 6], from the formula (zero set of h_ij)."""
    d = rel[..., :3].norm(dim=-1)
    v_r = (rel[..., :3] * rel[..., 3:]).sum(-1) / d
    return 4 * A_MAX * (d - R) + v_r * v_r.abs()


def reference_discrete_pair_rows(xi: torch.Tensor, xj: torch.Tensor):
    """The two pair rows at the free drift on w = u_i - u_j (rows @ w <= rhs), rebuilt: the smooth barrier
    g(Phi dx + Gamma w) >= exp(-0.01 dt) g(dx) to first order in w at w = 0, and p_hat . dp+(w) >= R + 1e-4 with
    p_hat the direction of the drifted dp."""
    Phi, Gamma = reference_zoh(DT)
    rel = xi - xj
    free = (Phi @ rel).requires_grad_(True)
    g_free = reference_smooth_pair(free)
    (grad,) = torch.autograd.grad(g_free, free)
    slope = grad @ Gamma
    smooth = (-slope, g_free.detach() - math.exp(-0.01 * DT) * reference_smooth_pair(rel))
    p_hat = free.detach()[:3] / free.detach()[:3].norm()
    plane = (-(p_hat @ Gamma[:3]), p_hat @ free.detach()[:3] - R - 1e-4)
    return torch.stack([smooth[0], plane[0]]), torch.stack([smooth[1], plane[1]])


def reference_discrete_qp(states: torch.Tensor, u_des: torch.Tensor, mode: str, team: int):
    """One team's discrete QP(s) of a single sequential step (discrete_iters = 1): each deputy's discrete rows
    from ``InspectionRTA(discrete_dt).discrete_rows`` at its clipped command (tests/test_rta*.py check them),
    the pair rows rebuilt above; decentralized: half of each pair's slack to each deputy."""
    s, target = states[team], u_des[team].clamp(-1, 1)
    M = s.shape[0]
    G6, b6 = InspectionRTA(discrete_dt=DT).discrete_rows(s, target)
    pair = {(i, j): reference_discrete_pair_rows(s[i], s[j]) for i in range(M) for j in range(M) if i != j}
    if mode == "decentralized":
        return [(torch.cat([G6[i]] + [pair[i, j][0] for j in range(M) if j != i]),
                 torch.cat([b6[i]] + [0.5 * pair[i, j][1] for j in range(M) if j != i])) for i in range(M)]
    G = torch.zeros(G6.shape[1] * M, 3 * M, dtype=F64)
    for i in range(M):
        G[G6.shape[1] * i:G6.shape[1] * (i + 1), 3 * i:3 * i + 3] = G6[i]
    rows, rhs = [G], [b6.reshape(-1)]
    for i in range(M):
        for j in range(i + 1, M):
            coef, b = pair[i, j]
            row = torch.zeros(2, 3 * M, dtype=F64)
            row[:, 3 * i:3 * i + 3], row[:, 3 * j:3 * j + 3] = coef, -coef
            rows.append(row)
            rhs.append(b)
    return torch.cat(rows), torch.cat(rhs)


def pair_gaps(states: torch.Tensor) -> torch.Tensor:
    """[N]: the smallest pair distance of each team."""
    p = states[..., :3]
    M = p.shape[1]
    return (p[:, :, None] - p[:, None]).norm(dim=-1).masked_fill(torch.eye(M, dtype=torch.bool), math.inf).flatten(1).min(-1).values


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("M", [2, 3])
def test_discrete_rows_against_cvxpy(mode, M):
    """One sequential step (discrete_iters = 1): the answer is the optimum of the QP rebuilt here (the ZOH from
    the matrix exponential, the smooth pair barrier and its gradient by autograd of its formula) by cvxpy."""
    states, u_des = team_states(48, M, seed=50 + M, spread=16.0, closing=0.5)
    out = TeamRTA(mode, discrete_dt=DT, discrete_iters=1)(states, u_des)
    checked = binding = 0
    for k in range(states.shape[0]):
        if out["infeasible"][k] or pair_gaps(states[k:k + 1])[0] < R:
            continue
        qps = reference_discrete_qp(states, u_des, mode, k)
        targets = u_des[k].clamp(-1, 1)
        if mode == "centralized":
            qps, targets, answers = [qps], [targets.reshape(-1)], [out["action"][k].reshape(-1)]
        else:
            answers = list(out["action"][k])
        for (G, b), t, u in zip(qps, targets, answers):
            expected = cvxpy_qp(G, b, t)
            assert expected is not None, k  # the filter found the QP feasible; so must the reference
            assert torch.allclose(u, expected, atol=1e-5), (k, u, expected)
            binding += bool((G @ expected - b > -1e-6)[-2 * (M - 1) if mode == "decentralized" else -M * (M - 1):].any())
        checked += 1
    assert checked >= 20 and binding >= 5, (checked, binding)


@pytest.mark.parametrize("mode", MODES)
def test_discrete_answer_keeps_the_next_pair_sample_outside_R(mode):
    """Teams closing on each other: clipped, the commands take pairs inside 10 m after one 10 s hold; filtered
    with the discrete rows, no team that the filter finds feasible has a pair inside 10 m at the next sample
    (exact ZOH of ``dynamics.step``)."""
    states, u_des = team_states(256, 3, seed=60, spread=18.0, closing=0.4)
    start_ok = pair_gaps(states) >= R
    states, u_des = states[start_ok], u_des[start_ok]
    assert (pair_gaps(step(states, u_des.clamp(-1, 1), DT)) < R).sum() >= 20
    out = TeamRTA(mode, discrete_dt=DT)(states, u_des)
    feasible = ~out["infeasible"]
    assert feasible.float().mean() > 0.8
    assert (pair_gaps(step(states, out["action"], DT))[feasible] >= R).all()


@pytest.mark.parametrize("M", [2, 3])
def test_closed_loop_at_the_training_step(M):
    """12 teams, 200 steps of 10 s (2000 s), the adversary of benchmarks/team_filter_closed_loop.py: the
    continuous-time rows let pair or chief samples inside 10 m (in one of two draws of the starts: the adversary's
    loop is chaotic, a change of 1e-13 N in one answer moves which sample leaks); the discrete rows, in both modes,
    do not."""
    torch.set_num_threads(1)
    sim = closed_loop_module().simulate
    leaks = [sim(M, mode, teams=12, steps=200, dt=DT, seed=seed) for mode in MODES for seed in (0, 1)]
    assert any(min(r["min_pair_distance"], r["min_chief_distance"]) < R for r in leaks), leaks
    for mode in MODES:
        res = sim(M, mode, teams=12, steps=200, dt=DT, discrete=True)
        assert res["min_pair_distance"] >= R and res["min_chief_distance"] >= R, (mode, res)


@pytest.mark.parametrize("mode, iters", [("decentralized", 2), ("centralized", 1)])
def test_discrete_gradcheck_with_an_active_pair_row(mode, iters):
    """Two deputies 16 m apart closing at 0.3 m/s each, commanded toward each other: d action / d u_des through
    the discrete solve (torch.autograd.gradcheck). The gradient holds the linearization point fixed (as
    InspectionRTA's discrete rows): exact where the binding rows do not move with u_des, the decentralized pair
    rows (linearized at the free drift) and the centralized first solve's (also at the free drift)."""
    states = torch.tensor([[[200.0, 0.0, 0.0, 0.3, 0.0, 0.0], [216.0, 1.0, 0.5, -0.3, 0.0, 0.0]]], dtype=F64)
    u_des = torch.tensor([[[0.5, 0.3, -0.2], [-0.6, 0.1, 0.25]]], dtype=F64, requires_grad=True)
    rta = TeamRTA(mode, discrete_dt=DT, discrete_iters=iters)
    out = rta(states, u_des.detach())
    assert out["intervened"].all() and not out["infeasible"].any()
    assert pair_gaps(step(states, out["action"], DT))[0] >= R
    assert torch.autograd.gradcheck(lambda x: rta(states, x)["action"], (u_des,), eps=1e-6, atol=1e-6)


def test_discrete_dt_is_checked():
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="discrete_dt"):
            TeamRTA("centralized", discrete_dt=bad)


@pytest.mark.slow
def test_closed_loop_adversary_long_at_the_training_step(tmp_path):
    """The long version at dt = 10 s with the discrete rows: M = 2, 3, 5, 200 teams of 2000 s, both modes, no
    pair or chief sample inside 10 m."""
    result = closed_loop_module().main(["--dt", "10", "--discrete", "--out", str(tmp_path / "closed_loop.json")])
    for row in result["results"]:
        assert row["min_pair_distance"] >= R and row["min_chief_distance"] >= R, row
