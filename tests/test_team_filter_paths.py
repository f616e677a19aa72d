"""The team filter's fast paths against slow references that share none of their code (docs/teams.md "The team
filter"): each deputy's QP (decentralized) by a brute-force KKT enumeration written here, over every subset of at
most three rows of the unfolded system (the six rows, the pair rows, the box); the joint QP (centralized) by the
multipliers scipy's non-negative least squares finds for the code's answer, and its infeasibility by scipy's
linear program; the least-violation answers by the enumeration of every piece of f. The rows are the code's
(``InspectionRTA.continuous_rows``, ``TeamRTA.pair_rows``): tests/test_team_filter.py checks them against their
formulas. Batches: the benchmark's mix (benchmarks/team_filter.py, many infeasible teams), a loose mix with no
infeasible team, and adversarial teams (on one line, at d = R exactly, at one point, huge commands).

Largest differences seen here (float64, M = 3 and 5): decentralized 1.0e-13 N against the brute force; least
violation 0 against the enumeration (the same piece of f, solved by the same least squares); centralized KKT
residuals within 1e-9 (primal) and 1e-8 (stationarity). Each is asserted within 1e-9 N.
"""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path

import pytest
import torch

from inspection.rta.least_violation import _min_violation_piece, min_violation_by_enumeration
from inspection.rta.qp import solve_qp_active_set, stack_rows
from inspection.rta.team import TeamRTA

optimize = pytest.importorskip("scipy.optimize")

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]
BOUND = 1e-9  # N: the largest difference allowed between a fast answer and its reference
PAPER_WEIGHTS = (100.0, 1.0, 1.0, 10.0, 10.0, 10.0)


def benchmark_states(mix: str, n: int, M: int, seed: int):
    spec = importlib.util.spec_from_file_location("team_filter_bench", ROOT / "benchmarks" / "team_filter.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.mix_states(mix, n, M, seed)


def adversarial_states(M: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Teams built to break the fast paths: deputies on one line (parallel pair rows), a pair at d = R exactly,
    two deputies at one point, a tight cluster closing fast, each with commands of 1 N and of 1e12 N."""
    g = torch.Generator().manual_seed(5)
    line = torch.zeros(M, 6, dtype=F64)
    line[:, 0] = 200.0 + 10.5 * torch.arange(M, dtype=F64)
    line[:, 3] = 0.05 * (-1.0) ** torch.arange(M, dtype=F64)
    at_r = line.clone()
    at_r[1, 0] = at_r[0, 0] + 10.0
    one_point = line.clone()
    one_point[1] = one_point[0]
    cluster = torch.cat([torch.tensor([0.0, 250.0, 0.0]) + 6.0 * torch.randn(M, 3, generator=g, dtype=F64),
                         0.6 * torch.randn(M, 3, generator=g, dtype=F64)], -1)
    states = torch.stack([line, at_r, one_point, cluster]).repeat(2, 1, 1)
    push = states[..., :3].mean(1, keepdim=True) - states[..., :3]
    u_des = push / push.norm(dim=-1, keepdim=True).clamp_min(1e-9) + 0.3 * torch.randn(8, M, 3, generator=g, dtype=F64)
    u_des[4:] *= 1e12
    return states, u_des


def small_inverse(H: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(det [N], adjugate [N, k, k]) of symmetric H [N, k, k], k <= 3, in closed form (H^-1 = adjugate / det)."""
    k = H.shape[-1]
    if k == 1:
        return H[:, 0, 0], torch.ones_like(H)
    if k == 2:
        adj = torch.stack([torch.stack([H[:, 1, 1], -H[:, 0, 1]], -1), torch.stack([-H[:, 1, 0], H[:, 0, 0]], -1)], -2)
        return H[:, 0, 0] * H[:, 1, 1] - H[:, 0, 1] * H[:, 1, 0], adj
    h0, h1, h2 = H.unbind(-2)
    cols = [torch.linalg.cross(h1, h2, dim=-1), torch.linalg.cross(h2, h0, dim=-1), torch.linalg.cross(h0, h1, dim=-1)]
    return (h0 * cols[0]).sum(-1), torch.stack(cols, -1)


def brute_force_qp(G: torch.Tensor, b: torch.Tensor, target: torch.Tensor):
    """min |u - target|^2 s.t. G u <= b (G [N, K, 3] with the box among its rows) by KKT: every subset of at most
    3 rows, its equality projection kept where it is feasible and its multipliers are >= 0 (then it is the
    optimum of the strictly convex QP). Returns (u [N, 3], feasible [N])."""
    N, K, _ = G.shape
    scale = 1 + b.abs() + G.abs().sum(-1)
    ok_at = lambda u: ((G @ u[:, :, None])[..., 0] - b <= 1e-9 * scale).all(-1)  # noqa: E731
    found = ok_at(target)
    u = target.clone()
    for size in (1, 2, 3):
        for rows in itertools.combinations(range(K), size):
            A, c = G[:, rows], b[:, rows]
            gram = A @ A.transpose(1, 2)
            det, adjugate = small_inverse(gram)
            usable = det.abs() > 1e-12 * torch.diagonal(gram, dim1=1, dim2=2).prod(-1)
            rhs = (A @ target[:, :, None])[..., 0] - c
            lam = (adjugate @ rhs[:, :, None])[..., 0] / torch.where(usable, det, torch.ones_like(det))[:, None]
            cand = target - (A.transpose(1, 2) @ lam[:, :, None])[..., 0]
            ok = usable & (lam >= -1e-12 * (1 + lam.abs().amax(-1, keepdim=True))).all(-1) & ok_at(cand) & ~found
            u = torch.where(ok[:, None], cand, u)
            found |= ok
    return u, found


def deputy_rows(rta: TeamRTA, states: torch.Tensor):
    """Each deputy's unfolded rows (its six, its M - 1 pair rows, the box): G [N M, 6 + (M - 1) + 6, 3], b."""
    N, M, _ = states.shape
    G6, b6, _ = rta.filters[0].continuous_rows(states.reshape(N * M, 6))
    Gp, bp, _ = rta.pair_rows(*rta.protected_states(states))
    G = torch.cat([G6, Gp.reshape(N * M, M - 1, 3)], 1)
    b = torch.cat([b6, bp.reshape(N * M, M - 1)], 1)
    box = torch.ones(N * M, 3, dtype=F64)
    return stack_rows(G, b, -box, box), G, b


def batches(M: int):
    return {
        "benchmark mix": benchmark_states("crowded", 24, M, seed=M),
        "no infeasible team": benchmark_states("loose", 24, M, seed=10 + M),
        "adversarial": adversarial_states(M),
    }


def solver_path(monkeypatch, path: str) -> list:
    """Send each deputy's QP (past the clip and one row) down one ``path``: "enumeration" (what a small batch takes)
    or "active set" (a large one), by ``qp.ENUMERATION_BUDGET``; the returned list collects the active-set calls."""
    from inspection.rta import qp

    monkeypatch.setattr(qp, "ENUMERATION_BUDGET", 10**12 if path == "enumeration" else 0)
    calls, solve = [], qp.solve_qp_active_set
    monkeypatch.setattr(qp, "solve_qp_active_set", lambda *a, **k: calls.append(1) or solve(*a, **k))
    return calls


@pytest.mark.parametrize("path", ["enumeration", "active set"])
@pytest.mark.parametrize("M", [3, 5])
def test_decentralized_fast_path_is_the_brute_force_kkt_answer(M, path, monkeypatch):
    """Feasible deputies: the answer is the brute-force KKT optimum (to 1e-9 N); a team is flagged exactly where a
    deputy has no KKT point; infeasible deputies get the least-violation control of the full enumeration of f's
    pieces (the slow reference path), to 1e-9 N. The loose mix has no infeasible team, the benchmark mix many.
    Both solver paths of a deputy's QP (a small batch's enumeration, a large one's active-set method)."""
    calls = solver_path(monkeypatch, path)
    rta = TeamRTA("decentralized")
    worst = 0.0
    for name, (states, u_des) in batches(M).items():
        N = states.shape[0]
        out = rta(states, u_des)
        (G_all, b_all), G, b = deputy_rows(rta, states)
        target = u_des.reshape(N * M, 3).clamp(-1, 1)
        ref, feasible = brute_force_qp(G_all, b_all, target)
        action = out["action"].reshape(N * M, 3)
        assert torch.equal(out["infeasible"], ~feasible.reshape(N, M).all(-1)), name
        if name == "no infeasible team":
            assert feasible.all() and out["intervened"].any()
        else:
            assert (~feasible).sum() >= 3, name
        diff = (action[feasible] - ref[feasible]).abs().max().item()
        assert diff <= BOUND, (name, diff)
        worst = max(worst, diff)
        if (~feasible).any():
            lost = (~feasible).nonzero()[:12, 0]  # the enumeration takes 2^(M + 5) 27 pieces per deputy
            w = torch.tensor(PAPER_WEIGHTS + (100.0,) * (M - 1), dtype=F64)
            P, S = min_violation_by_enumeration(G[lost], b[lost], target[lost], w)
            slow = _min_violation_piece(G[lost], b[lost], target[lost], w, P, S, 1.0, 1e6)
            diff = (action[lost] - slow).abs().max().item()
            assert diff <= BOUND, (name, diff)
    assert worst > 0.0 or M == 3  # the comparison is not vacuous: answers come from different algebra
    assert bool(calls) == (path == "active set")  # the path meant (the least violation's own QPs come after)


def joint_rows(rta: TeamRTA, states: torch.Tensor):
    """The joint QP's rows with the box: C [N, 6M + P + 6M, 3M], d, from each deputy's six on its own controls and
    each pair's row (``pair_rows`` of the lower index) on both deputies' controls, assembled here."""
    N, M, _ = states.shape
    G6, b6, _ = rta.filters[0].continuous_rows(states.reshape(N * M, 6))
    Gp, bp, _ = rta.pair_rows(*rta.protected_states(states))
    rows, rhs = [], []
    for i in range(M):
        block = torch.zeros(N, 6, 3 * M, dtype=F64)
        block[:, :, 3 * i:3 * i + 3] = G6.reshape(N, M, 6, 3)[:, i]
        rows.append(block)
        rhs.append(b6.reshape(N, M, 6)[:, i])
    for i in range(M):
        for j in range(i + 1, M):
            row = torch.zeros(N, 1, 3 * M, dtype=F64)
            row[:, 0, 3 * i:3 * i + 3] = Gp[:, i, j - 1]
            row[:, 0, 3 * j:3 * j + 3] = -Gp[:, i, j - 1]
            rows.append(row)
            rhs.append(bp[:, i, j - 1:j])
    box = torch.ones(N, 3 * M, dtype=F64)
    return stack_rows(torch.cat(rows, 1), torch.cat(rhs, 1), -box, box)


@pytest.mark.parametrize("M", [3, 5])
def test_centralized_fast_path_is_certified_by_scipy(M):
    """Feasible teams: the answer satisfies the joint QP's KKT conditions with multipliers scipy's NNLS finds on
    the rows within 1e-7 of binding (primal 1e-9, stationarity 1e-8); infeasible teams: scipy's linear program finds
    no point of the rows and the box. Every team a fast path can take is in the batches."""
    rta = TeamRTA("centralized")
    for name, (states, u_des) in batches(M).items():
        out = rta(states, u_des)
        C, d = joint_rows(rta, states)
        target = u_des.reshape(-1, 3 * M).clamp(-1, 1)
        for k in range(states.shape[0]):
            lp = optimize.linprog(torch.zeros(3 * M).numpy(), A_ub=C[k].numpy(), b_ub=d[k].numpy(),
                                  bounds=(None, None), method="highs")
            assert out["infeasible"][k].item() == (lp.status == 2), (name, k, lp.status)
            if out["infeasible"][k]:
                continue
            u = out["action"][k].reshape(-1)
            scale = 1 + d[k].abs() + C[k].abs().sum(-1)
            excess = (C[k] @ u - d[k]) / scale
            near = excess > -1e-7
            grad = 2 * (u - target[k])
            residual = grad.norm().item() if not near.any() else optimize.nnls(C[k][near].T.numpy(), -grad.numpy())[1]
            assert excess.max().item() <= 1e-9 and residual <= 1e-8, (name, k, excess.max().item(), residual)
        if name == "no infeasible team":
            assert not out["infeasible"].any()


@pytest.mark.parametrize("M", [3, 5])
def test_deputy_fast_paths_against_the_slow_path(M):
    """Each deputy's QP by ``InspectionRTA.solve`` (the fast paths: the clip, one row, a row that no point of the
    box satisfies, then the active-set method; the least violation with slacks on the rows seen violated first)
    against the slow path: the active-set method alone on every deputy, with its own Farkas certificates, and the
    least violation by the enumeration of every piece of f. Same flags, answers within 1e-9 N. The box test is
    not vacuous: some deputy has a row above b at all 8 corners of its bounds (computed here, corner by corner),
    and every such deputy is flagged."""
    rta = TeamRTA("decentralized")
    single = rta.filters[0]
    for name, (states, u_des) in batches(M).items():
        N = states.shape[0]
        _, G, b = deputy_rows(rta, states)
        target = u_des.reshape(N * M, 3).clamp(-1, 1)
        w = torch.tensor(PAPER_WEIGHTS + (100.0,) * (M - 1), dtype=F64)
        fast, infeasible, _ = single.solve(G, b, target, continuous=True, weights=w)
        lower, upper = single.bounds_from_axis_rows(G, b)
        general = single.general_rows + list(range(6, G.shape[1]))
        slow, certified, empty, _ = solve_qp_active_set(G[:, general], b[:, general], target, lower, upper)
        assert torch.equal(infeasible, ~certified), name
        assert torch.equal(empty, ~certified), name  # every deputy is certified one way or the other
        assert (fast[certified] - slow[certified]).abs().max().item() <= BOUND, name
        corners = torch.tensor(list(itertools.product((0, 1), repeat=3)), dtype=F64)  # [8, 3]
        at = lower[:, None] + corners * (upper - lower)[:, None]  # [N M, 8, 3]
        above = ((at @ G[:, general].transpose(1, 2)) - b[:, general, None].transpose(1, 2) > 1e-6).all(1).any(-1)
        assert infeasible[above].all(), name
        if name == "benchmark mix":
            assert above.sum() >= 3, name
        lost = infeasible.nonzero()[:12, 0]
        if lost.numel():
            P, S = min_violation_by_enumeration(G[lost], b[lost], target[lost], w)
            ref = _min_violation_piece(G[lost], b[lost], target[lost], w, P, S, 1.0, 1e6)
            assert (fast[lost] - ref).abs().max().item() <= BOUND, name


def test_active_set_batch_is_each_state_alone():
    """The dual active-set method compacts its batch lazily: states that finish early ride along, unchanged, until
    enough are done. The joint QPs of the benchmark mix (teams finishing at different steps, some infeasible) solved
    as one batch and one team at a time (each then compacted at once) give the same flags and working sets, and
    answers within 1e-12 N."""
    rta = TeamRTA("centralized")
    states, u_des = benchmark_states("crowded", 24, 5, seed=5)
    C_all, d_all = joint_rows(rta, states)
    K = C_all.shape[1] - 2 * 15
    C, d = C_all[:, :K], d_all[:, :K]
    target = u_des.reshape(-1, 15).clamp(-1, 1)
    box = torch.ones_like(target)
    u, certified, empty, slots = solve_qp_active_set(C, d, target, -box, box)
    assert certified.sum() >= 3 and empty.sum() >= 3
    for k in range(C.shape[0]):
        u_k, c_k, e_k, s_k = solve_qp_active_set(C[k:k + 1], d[k:k + 1], target[k:k + 1], -box[k:k + 1], box[k:k + 1])
        assert (c_k.item(), e_k.item()) == (certified[k].item(), empty[k].item()), k
        assert torch.equal(s_k[0].sort().values, slots[k].sort().values), k
        if c_k.item():
            assert (u_k[0] - u[k]).abs().max().item() <= 1e-12, k


@pytest.mark.parametrize("M, teams", [(3, 512), (5, 384)])
def test_least_violation_stages_past_six_rows_against_the_enumeration(M, teams):
    """A deputy's least violation with its pair rows (8 rows at M = 3, 10 at M = 5): where the Newton iteration runs
    out of steps (it flips between two pieces), the pieces between its last two (``_cycle_pieces``) and then the
    pieces of the rows it saw violated (up to 4 rows) certify most states before the QP in (u, s). Each stage's
    certified answers are the enumeration's of every piece of f (to 1e-9 N), the pieces between the last two certify
    states the iteration left, and the whole chain (``solve_min_violation``) gives the enumeration's answer on every state."""
    from inspection.rta import least_violation as lv

    rta = TeamRTA("decentralized")
    states, u_des = benchmark_states("crowded", teams, M, seed=4)
    _, G, b = deputy_rows(rta, states)
    target = u_des.reshape(-1, 3).clamp(-1, 1)
    w = torch.tensor(PAPER_WEIGHTS + (100.0,) * (M - 1), dtype=F64)
    _, infeasible, _ = rta.filters[0].solve(G, b, target, continuous=True, weights=w)
    G, b, target = G[infeasible], b[infeasible], target[infeasible]
    P_e, S_e = min_violation_by_enumeration(G, b, target, w)
    ref = _min_violation_piece(G, b, target, w, P_e, S_e, 1.0, 1e6)
    steps = lv.MIN_VIOLATION_NEWTON_STEPS
    _, _, plain, seen = lv._min_violation_newton(G, b, target, w, 1.0, 1e6, steps)
    P, S, cycled, _ = lv._min_violation_newton(G, b, target, w, 1.0, 1e6, steps, cycle=True)
    assert (cycled & ~plain).sum() >= 5 and (plain <= cycled).all()
    answer = _min_violation_piece(G, b, target, w, P, S, 1.0, 1e6)
    assert (answer[cycled] - ref[cycled]).abs().max().item() <= BOUND
    left = (~cycled).nonzero()[:, 0]
    P_l, S_l, local = lv._min_violation_local(G[left], b[left], target[left], w, seen[left], 1.0, 1e6,
                                              lv._MANY_LOCAL_ROWS)
    # at M = 3 the rows seen violated are few enough for all that are left, at M = 5 the QP in (u, s) has work
    assert bool(local.all()) if M == 3 else not local.all()
    answer = _min_violation_piece(G[left], b[left], target[left], w, P_l, S_l, 1.0, 1e6)
    assert ((answer[local] - ref[left][local]).abs() <= BOUND).all()
    assert (lv.solve_min_violation(G, b, target, w) - ref).abs().max().item() <= BOUND


def test_least_violation_stages_in_chunks_are_the_whole_batch(monkeypatch):
    """The stages past the Newton iteration run in chunks of ``_STAGE_CHUNK`` states (bounded temporaries): with
    chunks of 7 the decentralized team filter gives bitwise the answers and flags of one chunk."""
    from inspection.rta import least_violation as lv

    states, u_des = benchmark_states("crowded", 256, 5, seed=6)
    whole = TeamRTA("decentralized")(states, u_des)
    monkeypatch.setattr(lv, "_STAGE_CHUNK", 7)
    parts = TeamRTA("decentralized")(states, u_des)
    assert whole["infeasible"].sum() >= 20
    assert torch.equal(whole["action"], parts["action"]) and torch.equal(whole["infeasible"], parts["infeasible"])
