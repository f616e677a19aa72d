"""The filter under inputs a buggy or hostile caller sends: huge desired thrusts (up to 1e300 N), absurd
states, and the least-violation fallback checked against the full enumeration.

The safety claim tested here: for every finite state and every finite u_des, the answer lies in the box and
either satisfies all six CBF rows (to a tolerance set by the rows alone, never by u_des) or is flagged
infeasible. Rows are rebuilt with ``cbf.constraint_rows``, which tests/test_rta.py checks by hand.
"""

from __future__ import annotations

import pytest
import torch

from inspection.dynamics import cw_matrices
from inspection.rta import InspectionRTA, least_violation, qp
from inspection.rta.cbf import constraint_rows

F64 = torch.float64
A_CW, B_CW = cw_matrices()
MAGNITUDES = (1.0, 1e3, 1e6, 1e9, 1e12, 1e300)


def row_excess(state: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """[N] worst violation of the six rows at u, divided by the rows' own size (1 + |b| + |G|_1 u_max)."""
    G, b, _ = constraint_rows(state, A_CW, B_CW)
    scale = 1.0 + b.abs() + G.abs().sum(-1)
    return (((G @ u[:, :, None])[..., 0] - b) / scale).amax(-1)


def near_states(n: int, seed: int) -> torch.Tensor:
    """[n, 6] states 10-30 m from the chief, speeds around 0.3 m/s, half of them closing."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, dtype=F64, generator=g)
    d = d / d.norm(dim=-1, keepdim=True)
    p = d * (10 + 20 * torch.rand(n, 1, dtype=F64, generator=g))
    v = 0.2 * torch.randn(n, 3, dtype=F64, generator=g)
    closing = torch.rand(n, 1, generator=g) < 0.5
    v = torch.where(closing, v - 0.6 * d * torch.rand(n, 1, dtype=F64, generator=g), v)
    return torch.cat([p, v], -1)


def test_the_reported_bypass_is_closed():
    """The state of the report: 10.5 m out, closing at 0.2 m/s; full thrust toward the chief is cut to +0.661
    whatever the magnitude asked for (it used to pass -1.0 unflagged at 10^9.5)."""
    rta = InspectionRTA()
    s = torch.tensor([[10.5, 0.0, 0.0, -0.2, 0.0, 0.0]], dtype=F64)
    for m in (1.0, 1e9, 10**9.5, 1e12, 1e300):
        out = rta(s, torch.tensor([[-m, 0.0, 0.0]], dtype=F64))
        assert not out["infeasible"].item()
        assert out["action"][0, 0].item() == pytest.approx(0.6608, abs=1e-3), m
        assert row_excess(s, out["action"]).item() <= 1e-9


@pytest.mark.parametrize("magnitude", MAGNITUDES)
def test_random_states_times_magnitudes(magnitude):
    """20,000 states x a huge command: in the box, and every unflagged answer satisfies all six rows."""
    s = near_states(20_000, seed=1)
    g = torch.Generator().manual_seed(2)
    direction = torch.randn(20_000, 3, dtype=F64, generator=g)
    toward = -s[:, :3] / s[:, :3].norm(dim=-1, keepdim=True)
    direction = torch.where(torch.rand(20_000, 1, generator=g) < 0.5, toward, direction)
    out = InspectionRTA()(s, magnitude * direction)
    a = out["action"]
    assert torch.isfinite(a).all() and (a.abs() <= 1.0).all()
    ok = ~out["infeasible"]
    assert ok.float().mean() > 0.3  # the set holds enough feasible problems to mean something
    assert row_excess(s[ok], a[ok]).max() <= 1e-9


def test_saturated_commands_give_one_answer():
    """Past saturation the magnitude cannot matter: 1e3 .. 1e300 along one direction give identical answers
    and flags (the command is clipped to the box first; no tolerance grows with it)."""
    s = near_states(4000, seed=3)
    g = torch.Generator().manual_seed(4)
    direction = torch.randn(4000, 3, dtype=F64, generator=g)
    direction = direction / direction.abs().amax(-1, keepdim=True)  # the largest axis at 1: saturates from m = 1
    direction = torch.where(direction.abs() < 1e-2, torch.sign(direction) * 1e-2, direction)  # every axis from 1e2
    rta = InspectionRTA()
    ref = rta(s, 1e3 * direction)
    for m in (1e6, 1e9, 1e12, 1e300):
        out = rta(s, m * direction)
        assert torch.equal(out["action"], ref["action"]), m
        assert torch.equal(out["infeasible"], ref["infeasible"]), m


def test_absurd_states_stay_finite_and_flagged():
    """Positions and velocities log-uniform up to 1e300 with commands up to 1e300: answers finite, in the box;
    unflagged only where every row is finite and holds."""
    g = torch.Generator().manual_seed(5)
    n = 4000
    exponent = lambda: 300 * torch.rand(n, 1, dtype=F64, generator=g)  # noqa: E731
    unit = lambda: torch.nn.functional.normalize(torch.randn(n, 3, dtype=F64, generator=g), dim=-1)  # noqa: E731
    s = torch.cat([unit() * 10 ** exponent(), unit() * 10 ** (exponent() - 150)], -1)
    u = unit() * 10 ** exponent()
    out = InspectionRTA()(s, u)
    assert torch.isfinite(out["action"]).all() and (out["action"].abs() <= 1.0).all()
    ok = ~out["infeasible"]
    G, b, _ = constraint_rows(s[ok], A_CW, B_CW)
    assert torch.isfinite(G).all() and not torch.isnan(b).any()
    assert (row_excess(s[ok], out["action"][ok]) <= 1e-9).all()
    # the discrete-time option takes the same inputs
    out = InspectionRTA(discrete_dt=10.0)(s[:500], u[:500])
    assert torch.isfinite(out["action"]).all() and (out["action"].abs() <= 1.0).all()


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_inputs_keep_their_errors(bad):
    rta = InspectionRTA()
    s = torch.tensor([[20.0, 0, 0, 0, 0, 0]], dtype=F64)
    with pytest.raises(ValueError, match="u_des must be finite"):
        rta(s, torch.tensor([[bad, 0, 0]], dtype=F64))
    with pytest.raises(ValueError, match="state must be finite"):
        rta(torch.tensor([[20.0, bad, 0, 0, 0, 0]], dtype=F64), torch.zeros(1, 3, dtype=F64))


def infeasible_problems(n: int, seed: int):
    s = near_states(n, seed)
    g = torch.Generator().manual_seed(seed + 100)
    u = 2 * torch.rand(n, 3, dtype=F64, generator=g) - 1
    rta = InspectionRTA()
    bad = rta(s, u)["infeasible"]
    G, b, _ = rta.continuous_rows(s[bad])
    return G, b, u[bad], rta.violation_weights


@pytest.mark.parametrize("newton_steps", [least_violation.MIN_VIOLATION_NEWTON_STEPS, 1])
def test_least_violation_matches_the_full_enumeration(newton_steps):
    """The fast fallback (active-set iteration, then the local enumeration, then the full one where neither is
    certified) gives the enumeration's answer to 1e-9. With one Newton step most states take the later
    stages, so each stage is checked."""
    G, b, u, w = infeasible_problems(6000, seed=6)
    assert G.shape[0] > 500
    fast = least_violation.solve_min_violation(G, b, u, w, max_newton=newton_steps)
    P, S = least_violation.min_violation_by_enumeration(G, b, u, w)
    ref = least_violation._min_violation_piece(G, b, u, w, P, S, 1.0, 1e6)
    assert (fast - ref).abs().max() <= 1e-9


def test_least_violation_stages_are_exercised():
    """The certificate is what makes the fast stages safe to trust; check that it does reject some."""
    G, b, u, w = infeasible_problems(6000, seed=7)
    _, _, certified, seen = least_violation._min_violation_newton(G, b, u, w, 1.0, 1e6, least_violation.MIN_VIOLATION_NEWTON_STEPS)
    assert 0.8 < certified.float().mean() < 1.0
    idx = (~certified).nonzero()[:, 0]
    _, _, local_ok = least_violation._min_violation_local(G[idx], b[idx], u[idx], w, seen[idx], 1.0, 1e6)
    assert local_ok.any()


def test_least_violation_is_differentiable():
    G, b, u, w = infeasible_problems(400, seed=8)
    G, b, u = G[:6], b[:6], u[:6].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: least_violation.solve_min_violation(G, b, x, w), (u,), atol=1e-5)


def test_empty_batch_and_chunks():
    """N = 0 gives empty answers; N past the filter's chunk gives bitwise the answers of small batches."""
    from inspection.rta import filter as rta_filter

    rta = InspectionRTA()
    out = rta(torch.zeros(0, 6, dtype=F64), torch.zeros(0, 3, dtype=F64))
    assert out["action"].shape == (0, 3) and out["infeasible"].shape == (0,)
    n = rta_filter.FILTER_CHUNK + 5000
    s = near_states(n, seed=9)
    g = torch.Generator().manual_seed(10)
    u = 1e6 * torch.randn(n, 3, dtype=F64, generator=g)
    whole = rta(s, u)
    parts = torch.cat([rta(s[i : i + 4096], u[i : i + 4096]) for i in range(0, n, 4096)])
    assert torch.equal(whole["action"], parts["action"]) and torch.equal(whole["infeasible"], parts["infeasible"])


def test_gradients_through_the_row_and_box_path():
    """Where the answer is one row plus held bounds (the second fast path), autograd through the filter
    matches finite differences, wrt u_des and the state."""
    s = near_states(2000, seed=11)
    g = torch.Generator().manual_seed(12)
    u = 2 * torch.rand(2000, 3, dtype=F64, generator=g) - 1
    rta = InspectionRTA()
    G, b, _ = rta.continuous_rows(s)
    lower, upper = rta.bounds_from_axis_rows(G, b)
    tol = qp.feasibility_tolerance(G[:, :3], b[:, :3], lower, upper)
    clip = torch.minimum(torch.maximum(u, lower), upper)
    clip_ok = ((G[:, :3] @ clip[:, :, None])[..., 0] - b[:, :3] <= tol).all(-1)
    _, active, found, _ = qp._row_and_box_optimum(G[:, :3], b[:, :3], u, lower, upper, tol)
    held = (active[:, 1:] >= 3).any(-1)  # a bound is active beside the row
    out = rta(s, u)
    slack = (G @ out["action"][:, :, None])[..., 0] - b
    inactive_clear = ((slack.abs() > 1e-3) | (slack.abs() < 1e-12)).all(-1)
    pick = (found & held & ~clip_ok & inactive_clear & ~out["infeasible"]).nonzero()[:, 0][:8]
    assert pick.numel() >= 4
    s, u = s[pick], u[pick]
    assert torch.autograd.gradcheck(lambda x: rta(s, x)["action"], (u.clone().requires_grad_(),))
    assert torch.autograd.gradcheck(lambda x: rta(x, u)["action"], (s.clone().requires_grad_(),), atol=1e-5)


@pytest.mark.parametrize("last", [0, 1, 2, 3, 5, 8, 9, 15])
def test_short_reductions_match_torch_s(last):
    """``qp.all_last`` is ``all(-1)`` for every last-dim size and batch shape (empty ones too); ``qp.row_sum`` is
    ``sum(-1)`` bit for bit over the 3 components the tolerances sum, to rounding elsewhere, and carries NaN and inf
    as the sum does."""
    from inspection.rta.qp import all_last, row_sum

    g = torch.Generator().manual_seed(last)
    for shape in ((0, last), (7, last), (5, 4, last), (3, 0, last)):
        x = torch.rand(shape, generator=g, dtype=F64)
        for threshold in (0.0, 0.2, 1.0):
            assert torch.equal(all_last(x >= threshold), (x >= threshold).all(-1)), (shape, threshold)
        scaled = (x - 0.5) * 10.0 ** torch.randint(-200, 200, shape, generator=g).to(F64)
        if last == 3:
            assert torch.equal(row_sum(scaled), scaled.sum(-1)), shape
        else:
            assert torch.allclose(row_sum(scaled), scaled.sum(-1), rtol=1e-15, atol=0.0) or scaled.numel() == 0
    if last:
        bad = torch.ones(2, last, dtype=F64)
        bad[0, 0], bad[1, -1] = float("nan"), float("inf")
        assert torch.isnan(row_sum(bad)[0]) and torch.isinf(row_sum(bad)[1])
