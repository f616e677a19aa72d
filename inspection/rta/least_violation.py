"""The weighted least-violation control of an infeasible QP (docs/filter.md#least-violation-fallback).

    min_u  f(u) = ||u - u_des||^2 + penalty * sum_i w_i max(0, G_i u - b_i)^2   s.t.  |u_j| <= u_max.

Its minimizer is that of one piece (penalized rows P, coordinates S held at a bound), kept only where f's KKT
conditions hold (``_piece_is_optimal``): a failed stage costs a later one, never a wrong answer. With slacks s, the
always-feasible QP in (u, s)

    min ||u - t||^2 + ||s||^2  s.t.  G_i u - s_i / sqrt(penalty w_i) <= b_i,  u in the box

has f's minimizer at its optimum, s_i = sqrt(penalty w_i) max(0, G_i u - b_i).
"""

from __future__ import annotations

import itertools
import math

import torch

from inspection.rta.qp import all_last, row_sum, solve_qp_active_set

_MIN_VIOLATION_CHUNK = 256  # states per chunk in the enumeration of the infeasible fallback (M = 6)
MIN_VIOLATION_NEWTON_STEPS = 8  # active-set steps before a state falls back to the enumeration
# rows up to which the full enumeration (2^M * 27 pieces) is the last stage: the single filter's six (1728
# pieces); past them (a deputy's six and its pair rows) the QP in (u, s) comes first
ENUMERATED_ROWS = 6
_CYCLE_ROWS = 3  # rows in which the two pieces of a cycle may differ (``_cycle_pieces``)
_LOCAL_ROWS = 3  # the local enumeration handles states with at most this many rows seen violated...
_MANY_LOCAL_ROWS = 4  # ...or this many past ENUMERATED_ROWS rows, where the next stage, the QP in (u, s), costs more
_STAGE_CHUNK = 1024  # states per call of a stage past the iteration: its pieces' temporaries stay near 200 MB


def solve_min_violation(G: torch.Tensor, b: torch.Tensor, u_des: torch.Tensor, weights: torch.Tensor,
                        u_max: float = 1.0, penalty: float = 1e6,
                        max_newton: int = MIN_VIOLATION_NEWTON_STEPS) -> torch.Tensor:
    """The minimizer u [N, 3] of f over |u_j| <= u_max, differentiable through the chosen piece.

    G [N, M, 3], b [N, M] finite, u_des [N, 3], weights [M] > 0 (larger = violated last). Stages: the iteration, the
    local enumerations, past ``ENUMERATED_ROWS`` rows the QP in (u, s), then :func:`min_violation_by_enumeration`.
    """
    w = weights.to(G.dtype)
    with torch.no_grad():
        Gd, bd, ud = G.detach(), b.detach(), u_des.detach()
        P, S, certified, seen = _min_violation_newton(Gd, bd, ud, w, u_max, penalty, max_newton,
                                                      cycle=G.shape[1] > ENUMERATED_ROWS)
        # the pieces of the rows seen violated where they are few; with many rows, then the QP in (u, s) with slacks
        # on the rows seen violated (fewer variables), then on every row
        rows = _LOCAL_ROWS if G.shape[1] <= ENUMERATED_ROWS else _MANY_LOCAL_ROWS
        few = lambda i: i[seen[i].sum(-1) <= rows]  # noqa: E731
        stages = [(few, lambda i: _min_violation_local(Gd[i], bd[i], ud[i], w, seen[i], u_max, penalty, rows))]
        if G.shape[1] > ENUMERATED_ROWS:
            stages += [(None, lambda i: _slack_qp_piece(Gd[i], bd[i], ud[i], w, u_max, penalty, soft=seen[i])),
                       (None, lambda i: _slack_qp_piece(Gd[i], bd[i], ud[i], w, u_max, penalty))]
        for states, stage in stages:
            idx = (~certified).nonzero()[:, 0]
            idx = idx if states is None else states(idx)
            for part in idx.split(_STAGE_CHUNK) if idx.numel() else ():
                P_l, S_l, ok = stage(part)
                P, S = P.index_put((part,), P_l), S.index_put((part,), S_l)
                certified = certified.index_put((part,), ok)
        idx = (~certified).nonzero()[:, 0]
        if idx.numel():
            P_e, S_e = min_violation_by_enumeration(Gd[idx], bd[idx], ud[idx], w, u_max, penalty)
            P, S = P.index_put((idx,), P_e), S.index_put((idx,), S_e)
    return _min_violation_piece(G, b, u_des, w, P, S, u_max, penalty)


def _min_violation_local(G, b, u_des, weights, seen, u_max, penalty, rows=_LOCAL_ROWS):
    """(P, S, certified): the best box-feasible of the 2^rows * 27 pieces whose rows lie in
    ``seen`` [n, M], certified where at most ``rows`` rows were seen."""
    n, M, _ = G.shape
    dev, dt = G.device, G.dtype
    ok_rows = seen.sum(-1) <= rows
    rank = (seen.long().cumsum(-1) - 1).clamp_min(0)  # [n, M]: position of a seen row among the seen ones
    codes = torch.arange(2**rows, device=dev)
    bits = (codes[None, :, None] >> rank[:, None, :]) & 1  # [n, 8, M]
    patterns = (seen[:, None, :] & (bits > 0)).to(dt)
    faces = torch.tensor(list(itertools.product((0, 1, -1), repeat=3)), dtype=dt, device=dev)  # [27, 3]
    P = patterns.repeat_interleave(faces.shape[0], 1)  # [n, C, M]
    S = faces.repeat(patterns.shape[1], 1).expand(n, -1, -1)  # [n, C, 3]
    H, rhs = _piece_system(G, b, u_des, weights, P, S, u_max, penalty)
    u = _solve3(H, rhs)
    best = _least_violation_candidate(G, b, u_des, weights, u, u_max, penalty)
    take = lambda t: t.gather(1, best[:, None, None].expand(-1, 1, t.shape[-1]))[:, 0]  # noqa: E731
    P_best, S_best, u_best = take(P), take(S), take(u)
    certified = ok_rows & _piece_is_optimal(G, b, u_des, weights, P_best, S_best, u_best, u_max, penalty)
    return P_best, S_best, certified


def _min_violation_pattern(G, b, u, u_des, weights, u_max, penalty):
    """(P [n, M], S [n, 3], r [n, M], g [n, 3]) at u [n, 3] in the box: the rows violated,
    the coordinates held at +-u_max by a gradient pushing out (+-1, else 0), residuals G u - b, half f's gradient."""
    r = (G @ u[:, :, None])[..., 0] - b  # [n, M]
    P = (r > 0).to(G.dtype)
    g = (u - u_des) + penalty * ((weights * P * r)[..., None] * G).sum(-2)
    # within 1e-9 of a bound counts as on it (a clipped iterate sits there up to rounding)
    edge = u_max * (1 - 1e-9)
    S = torch.where((u >= edge) & (g < 0), 1.0, torch.where((u <= -edge) & (g > 0), -1.0, 0.0)).to(G.dtype)
    return P, S, r, g


def _min_violation_newton(G, b, u_des, weights, u_max, penalty, steps, cycle=False):
    """The active-set iteration: (P [n, M], S [n, 3], certified [n] bool, seen [n, M]: the rows
    violated at some iterate). ``cycle``: where the steps run out, also try ``_cycle_pieces`` of the last two."""
    n = G.shape[0]
    u = u_des.clamp(-u_max, u_max)
    P = torch.zeros_like(b)
    S = torch.zeros_like(u)
    seen = torch.zeros_like(b, dtype=torch.bool)
    certified = torch.zeros(n, dtype=torch.bool, device=G.device)
    todo = torch.arange(n, device=G.device)
    last = b.new_zeros(2, *b.shape), u.new_zeros(2, *u.shape)  # the pieces (P, S) of the last two steps
    for _ in range(steps):
        Gt, bt, ut = G[todo], b[todo], u_des[todo]
        Pt, St, _, _ = _min_violation_pattern(Gt, bt, u[todo], ut, weights, u_max, penalty)
        seen[todo] |= Pt > 0
        u_piece = _min_violation_piece(Gt, bt, ut, weights, Pt, St, u_max, penalty, search=True)
        done = _piece_is_optimal(Gt, bt, ut, weights, Pt, St, u_piece, u_max, penalty)
        hit = todo[done]
        certified[hit] = True
        P[hit], S[hit] = Pt[done], St[done]
        keep = ~done
        u[todo[keep]] = u_piece[keep].clamp(-u_max, u_max)
        todo = todo[keep]
        for piece, now in zip(last, (Pt, St)):
            piece[0, todo], piece[1, todo] = piece[1, todo], now[keep]
        if todo.numel() == 0:
            break
    for part in todo.split(_STAGE_CHUNK) if cycle and todo.numel() else ():
        P_c, S_c, ok = _cycle_pieces(G[part], b[part], u_des[part], weights, u_max, penalty,
                                     last[0][:, part], last[1][:, part])
        hit = part[ok]
        certified[hit] = True
        P[hit], S[hit] = P_c[ok], S_c[ok]
    return P, S, certified, seen


def _cycle_pieces(G, b, u_des, weights, u_max, penalty, P2, S2):
    """(P [m, M], S [m, 3], certified [m]): the first certified piece between the last two, P2 [2, m, M],
    S2 [2, m, 3]: rows P0 & P1 plus any of the (<= ``_CYCLE_ROWS``) rows where they differ, on faces S0, S1, their merge
    or their agreement."""
    m, M, n = G.shape
    P0, P1 = P2
    S0, S1 = S2
    differ = P0 != P1
    rank = (differ.long().cumsum(-1) - 1).clamp_min(0)
    codes = torch.arange(2**_CYCLE_ROWS, device=G.device)
    bits = ((codes[None, :, None] >> rank[:, None, :]) & 1) > 0  # [m, 2^r, M]
    Ps = torch.where(differ[:, None] & bits, 1.0, torch.minimum(P0, P1)[:, None]).to(G.dtype)
    Ss = torch.stack([S0, S1, torch.where(S0 != 0, S0, S1), torch.where(S0 == S1, S0, 0.0)], 1)  # [m, 4, n]
    C = Ps.shape[1] * Ss.shape[1]
    P = Ps.repeat_interleave(Ss.shape[1], 1).reshape(m * C, M)
    S = Ss.repeat(1, Ps.shape[1], 1).reshape(m * C, n)
    # closed form, as the local enumeration's; the caller re-solves the chosen piece by QR
    u = _solve3(*_piece_system(G, b, u_des, weights, P.reshape(m, C, M), S.reshape(m, C, n), u_max, penalty))
    rep = lambda t: t.repeat_interleave(C, 0)  # noqa: E731
    ok = _piece_is_optimal(rep(G), rep(b), rep(u_des), weights, P, S, u.reshape(m * C, n), u_max, penalty)
    ok = ok.reshape(m, C)
    ok &= (differ.sum(-1) <= _CYCLE_ROWS)[:, None]
    pick = torch.arange(m, device=G.device) * C + ok.to(torch.int8).argmax(-1)
    return P[pick], S[pick], ok.any(-1)


def _piece_is_optimal(G, b, u_des, weights, P, S, u, u_max, penalty):
    """[n] bool: u [n, 3], piece (P, S)'s solution, meets f's KKT conditions over the box (inside,
    violated rows P up to rounding, held coordinates S pushing out), so it is the unique minimizer."""
    r = (G @ u[:, :, None])[..., 0] - b
    g = (u - u_des) + penalty * ((weights * P * r)[..., None] * G).sum(-2)
    row_tol = 1e-12 * (1.0 + b.abs() + row_sum(G.abs()) * u_max)
    inside = all_last(u.abs() <= u_max * (1 + 1e-12))
    consistent = all_last(torch.where(P > 0, r >= -row_tol, r <= row_tol))
    grad_tol = 1e-9 * (1.0 + (u - u_des).abs() + penalty * ((weights * P * r.abs())[..., None] * G.abs()).sum(-2))
    pushes_out = all_last(torch.where(S > 0, g <= grad_tol, torch.where(S < 0, g >= -grad_tol, True)))
    return inside & consistent & pushes_out


def min_violation_by_enumeration(G, b, u_des, weights, u_max: float = 1.0, penalty: float = 1e6):
    """The piece (P [N, M], S [N, 3]) of least f among all 2^M * 27, each solved in
    closed form, box-feasible; exact, chunked (temporaries near 40 MB)."""
    N, M, _ = G.shape
    dev, dt = G.device, G.dtype
    patterns = torch.tensor(list(itertools.product((0.0, 1.0), repeat=M)), dtype=dt, device=dev)  # [2^M, M]
    faces = torch.tensor(list(itertools.product((0, 1, -1), repeat=3)), dtype=dt, device=dev)  # [27, 3]
    P = patterns.repeat_interleave(faces.shape[0], 0)  # [C, M]
    S = faces.repeat(patterns.shape[0], 1)  # [C, 3]
    w = weights.to(dt)
    best = torch.empty(N, dtype=torch.long, device=dev)
    chunk = max(1, _MIN_VIOLATION_CHUNK * 64 // 2**M)
    for start in range(0, N, chunk):
        sl = slice(start, start + chunk)
        u = _solve3(*_piece_system(G[sl], b[sl], u_des[sl], w, P, S, u_max, penalty))  # [n, C, 3]
        best[sl] = _least_violation_candidate(G[sl], b[sl], u_des[sl], w, u, u_max, penalty)
    return patterns[best // faces.shape[0]], faces[best % faces.shape[0]]


def _least_violation_candidate(G, b, u_des, weights, u, u_max, penalty):
    """[n] int64: the candidate of least f among the box-feasible ones of u [n, C, 3] (G [n, M, 3], b [n, M],
    u_des [n, 3])."""
    inside = all_last(u.abs() <= u_max * (1 + 1e-12))
    excess = (u @ G.transpose(1, 2) - b[:, None, :]).clamp_min(0.0)
    obj = ((u - u_des[:, None, :]) ** 2).sum(-1) + penalty * (weights * excess**2).sum(-1)
    return torch.where(inside, obj, torch.full_like(obj, math.inf)).argmin(-1)


def _piece_system(G, b, u_des, weights, P, S, u_max, penalty):
    """H [N, C, 3, 3] u = rhs [N, C, 3] of pieces P [(N,) C, M], S [(N,) C, 3]: H = I + penalty
    sum_{i in P} w_i a_i a_i^T, rhs = u_des + penalty sum_{i in P} w_i b_i a_i; a held coordinate's (S != 0) row the
    identity and the bound."""
    N, M, _ = G.shape
    wP = penalty * weights * P  # [C, M] or [N, C, M]
    outer = (G[:, :, :, None] * G[:, :, None, :]).reshape(N, M, 9)
    spec = "cm,nmk->nck" if P.dim() == 2 else "ncm,nmk->nck"
    H = torch.eye(3, dtype=G.dtype, device=G.device).reshape(9) + torch.einsum(spec, wP, outer)
    H = H.reshape(N, -1, 3, 3)
    rhs = u_des[:, None, :] + torch.einsum(spec, wP, G * b[..., None])
    fixed = S != 0  # [C, 3] or [N, C, 3]
    if fixed.dim() == 2:
        fixed, S = fixed[None], S[None]
    H = torch.where(fixed[..., None], torch.eye(3, dtype=G.dtype, device=G.device), H)
    rhs = torch.where(fixed, S * u_max, rhs)
    return H, rhs


def _solve3(H: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """x with H x = rhs for [..., 3, 3] systems, by Cramer's rule (no per-matrix LAPACK call)."""
    h0, h1, h2 = H.unbind(-2)
    c0 = torch.linalg.cross(h1, h2, dim=-1)
    c1 = torch.linalg.cross(h2, h0, dim=-1)
    c2 = torch.linalg.cross(h0, h1, dim=-1)
    det = (h0 * c0).sum(-1, keepdim=True)
    return (rhs[..., 0:1] * c0 + rhs[..., 1:2] * c1 + rhs[..., 2:3] * c2) / det


def _min_violation_piece(G, b, u_des, weights, P, S, u_max, penalty, search=False):
    """u [N, n] of the piece (P [N, M], S [N, n]), differentiable: min ‖u − t‖² + ‖√W (G u − b)‖²
    (W = penalty · weights · P; held components fixed at S_j u_max) by least squares on the stacked [I; √W G] (its
    normal matrix is singular in float64 at ‖G_i‖ ≳ 1e9). ``search``: by QR, the same to rounding, to pick a piece."""
    fixed = S != 0
    target = torch.where(fixed, S * u_max, u_des)  # [N, 3]
    root = (penalty * weights * P).sqrt()[..., None]  # [N, M, 1]
    A = root * G
    residual = root[..., 0] * b - (A * torch.where(fixed, target, torch.zeros_like(target))[:, None, :]).sum(-1)
    A = torch.where(fixed[:, None, :], torch.zeros_like(A), A)
    n = G.shape[-1]
    eye = torch.eye(n, dtype=G.dtype, device=G.device).expand(G.shape[0], n, n)
    stacked = torch.cat([eye, A], -2)  # [N, n + M, n], full column rank
    rhs = torch.cat([target, residual], -1)[..., None]
    if search:
        Q, R = torch.linalg.qr(stacked)
        return torch.linalg.solve_triangular(R, Q.transpose(1, 2) @ rhs, upper=True)[..., 0]
    return torch.linalg.lstsq(stacked, rhs, driver="gels").solution[..., 0]


def solve_min_violation_active_set(G: torch.Tensor, b: torch.Tensor, target: torch.Tensor, weights: torch.Tensor,
                                   u_max: float = 1.0, penalty: float = 1e6,
                                   max_newton: int = 2 * MIN_VIOLATION_NEWTON_STEPS,
                                   max_iterations: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(u [N, n], certified [N] bool): f's minimizer in n variables over |u_j| <= u_max
    (u_des = ``target`` [N, n], in the box) by the iteration, then the QP in (u, s), its piece re-solved (the QP's
    multipliers, ~penalty, are inaccurate); differentiable through the piece; certified: the unique minimizer.
    G [N, K, n], b [N, K] finite, weights [K] > 0."""
    w = weights.to(G.dtype)
    with torch.no_grad():
        Gd, bd, td = G.detach(), b.detach(), target.detach()
        P, S, certified, seen = _min_violation_newton(Gd, bd, td, w, u_max, penalty, max_newton)
        # the QP in (u, s), first with slacks on the rows the iteration saw violated only, then on every row
        for soft in (seen, None):
            idx = (~certified).nonzero()[:, 0]
            if idx.numel() == 0:
                break
            P_q, S_q, ok = _slack_qp_piece(Gd[idx], bd[idx], td[idx], w, u_max, penalty, max_iterations,
                                           None if soft is None else soft[idx])
            P, S = P.index_put((idx,), P_q), S.index_put((idx,), S_q)
            certified = certified.index_put((idx,), ok)
    return _min_violation_piece(G, b, target, w, P, S, u_max, penalty), certified


def _slack_qp_piece(G, b, target, weights, u_max, penalty, max_iterations=None, soft=None):
    """(P [m, K], S [m, n], certified [m]): f's piece at the optimum of the QP in (u, s) (module doc);
    ``soft`` [m, K] (optional): only these rows get a slack (fewer variables)."""
    m, K, n = G.shape
    if soft is None:
        soft = torch.ones(m, K, dtype=torch.bool, device=G.device)
    order = torch.argsort((~soft).to(torch.int8), dim=-1, stable=True)  # the soft rows first
    L = int(soft.sum(-1).max())
    G_o, b_o = G.gather(1, order[..., None].expand(-1, -1, n)), b.gather(1, order)
    # s_k enters soft row k as -s_k / sqrt(penalty w_k): sum_k s_k^2 is then penalty sum_k w_k excess_k^2
    coef = -soft.gather(1, order)[:, :L].to(G.dtype) / (penalty * weights[order[:, :L]]).sqrt()  # [m, L]
    slack = torch.cat([torch.diag_embed(coef), coef.new_zeros(m, K - L, L)], 1)  # [m, K, L]
    inf = torch.full((m, L), math.inf, dtype=G.dtype, device=G.device)
    box = torch.full((m, n), u_max, dtype=G.dtype, device=G.device)
    _, _, _, slots = solve_qp_active_set(
        torch.cat([G_o, slack], -1), b_o, torch.cat([target, torch.zeros_like(inf)], -1),
        torch.cat([-box, -inf], -1), torch.cat([box, inf], -1), max_iterations,
    )
    # rows of the stacked system: K general, then n + L upper bounds, then n + L lower bounds
    member = torch.zeros(m, K + 2 * (n + L) + 1, dtype=torch.bool, device=G.device)
    member = member.scatter(1, torch.where(slots >= 0, slots, member.shape[1] - 1), True)
    P = torch.zeros_like(b).scatter(1, order, member[:, :K].to(G.dtype))
    S = member[:, K:K + n].to(G.dtype) - member[:, K + n + L:K + 2 * n + L].to(G.dtype)
    u = _min_violation_piece(G, b, target, weights, P, S, u_max, penalty, search=True)
    return P, S, _piece_is_optimal(G, b, target, weights, P, S, u, u_max, penalty)
