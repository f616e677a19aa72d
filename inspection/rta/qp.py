"""Batched QP  min_u ||u - u_des||^2  s.t.  G u <= b  for u in R^3, solved exactly.

Three variables: the optimum is the projection of u_des onto the affine set of at most 3 linearly
independent active rows (KKT + Caratheodory). So we enumerate every subset of <= 3 rows, solve each in
closed form, drop the singular and the infeasible candidates, and keep the one with the smallest objective.
Per-axis bounds lo <= u <= hi are handled apart from the general rows: a subset of bound rows only is never
needed (if no general row is active, the optimum is clip(u_des, lo, hi)), nor one holding both bounds of an
axis. For the filter (3 general rows after folding the axis-speed CBFs into the bounds, two of them
antiparallel) that leaves 72 candidates instead of the 299 subsets of 12 rows.
Every feasible candidate is a feasible point, so the smallest one is the optimum: no dual check is needed,
and the answer is exact up to float64 rounding (KKT residuals ~1e-14).

Closed forms, with r_i = a_i . u_des - b_i:
- 0 rows: u = u_des.
- 1 row: u = u_des - r_i a_i / |a_i|^2.
- 2 rows: u = u_des - l_i a_i - l_j a_j with the 2x2 Gram system; det = |a_i x a_j|^2 (Lagrange identity).
- 3 rows: the vertex, u = (b_i (a_j x a_k) + b_j (a_k x a_i) + b_k (a_i x a_j)) / det, det = a_i . (a_j x a_k).
The pairwise cross products are shared by the 2- and 3-row subsets. The enumeration runs without autograd; the
chosen active set is re-solved by one differentiable [N, 3, 3] solve, so gradients flow to u_des, G and b through
the active set (exact away from degenerate points). Infeasible problems are flagged (their least-violation
control: ``inspection.rta.least_violation``).

Any number of variables (``solve_qp_active_set``, the team filter's joint QP in 3M variables, docs/teams.md):
min ||u - t||^2 s.t. C u <= d, lower <= u <= upper, by the dual active-set method of Goldfarb and Idnani, batched.
With the identity Hessian and working set W (independent rows, at most n), the primal step is
z = (I - A_W^T (A_W A_W^T)^-1 A_W) a_p for the most violated row a_p and the dual step r = (A_W A_W^T)^-1 A_W a_p;
a step t = min(full, partial) sets u <- u - t z, lambda_W <- lambda_W - t r, lambda_p <- lambda_p + t, keeping u
the minimizer over {A_W u = d_W} with multipliers >= 0. The full step adds p to W, the partial one drops the row
whose multiplier reaches 0 first; the dual objective never decreases, so it ends at a primal feasible point (the
optimum) or where a_p is a combination of W's rows with r <= 0 and none can be dropped (a Farkas certificate:
infeasible). One batched [T, n, n] solve per step for the T states not done; the answer is re-solved on its final
working set (differentiable wrt t, C, d and the bounds) and certified by its KKT conditions; a state not certified
within the iteration cap is reported so.
"""

from __future__ import annotations

import functools
import itertools
import math

import torch

FEASIBILITY_TOL = 1e-9  # relative to 1 + |b_i| + |a_i|_1 max(1, bound): float64 rounding plus margin
SINGULAR_TOL = 1e-12  # relative determinant below which a subset is treated as dependent
ENUMERATION_CHUNK = 16384  # states per call of the enumeration (about 30 MB of candidates each)
ENUMERATED_GENERAL_ROWS = 3  # past the single filter's three general rows the active-set method comes first, unless
ENUMERATION_BUDGET = 16384  # states x candidates stay within this (a small batch enumerates faster than its loop)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Dot product over the last dim (3): a batched matmul, several times faster on CPU than ``(a * b).sum(-1)``."""
    return torch.einsum("...d,...d->...", a, b)


def all_last(x: torch.Tensor) -> torch.Tensor:
    """``x.all(-1)`` of a bool tensor; over a last dim of 2 to 8 by ``&`` of its slices (~3x faster on CPU)."""
    if not 2 <= x.shape[-1] <= 8:
        return x.all(-1)
    parts = x.unbind(-1)
    out = parts[0] & parts[1]
    for part in parts[2:]:
        out &= part
    return out


def row_sum(x: torch.Tensor) -> torch.Tensor:
    """``x.sum(-1)`` as a product with ones (torch's CPU sum over a last dim of 3 to 30 is ~10x slower)."""
    return x @ x.new_ones(x.shape[-1])


@functools.lru_cache(maxsize=16)
def _subset_tables(num_general: int, exclusive_pairs: tuple[tuple[int, int], ...]):
    """Index tables of the enumeration, built once per row layout (on CPU).

    Rows: ``num_general`` general rows, then the upper bounds u_j <= hi_j, then the lower -u_j <= -lo_j. Dropped:
    subsets of bound rows only (the clip is its own candidate) and those holding an exclusive pair (singular).

    Returns ``pairs [P, 2]`` (every pair i < j: their cross products are shared), ``cand_pairs [P']`` (index
    into ``pairs``), ``triples [T, 3]``, ``triple_cross [T, 3]`` (pair index of (j, k), (k, i), (i, j)) and
    ``triple_sign [T, 3]`` (the sign that turns the stored (min, max) order into the needed one)."""
    num_rows = num_general + 6
    excluded = {frozenset(p) for p in exclusive_pairs} | {frozenset((num_general + j, num_general + 3 + j)) for j in range(3)}
    all_pairs = list(itertools.combinations(range(num_rows), 2))
    pair_index = {p: n for n, p in enumerate(all_pairs)}

    def ok(subset):
        has_general = any(i < num_general for i in subset)
        return has_general and not any(frozenset(p) in excluded for p in itertools.combinations(subset, 2))

    singles = [i for i in range(num_general)]
    cand_pairs = [p for p in all_pairs if ok(p)]
    triples = [t for t in itertools.combinations(range(num_rows), 3) if ok(t)]
    cross_idx, cross_sign = [], []
    for i, j, k in triples:
        idx, sign = [], []
        for a, b in ((j, k), (k, i), (i, j)):
            idx.append(pair_index[(min(a, b), max(a, b))])
            sign.append(1.0 if a < b else -1.0)
        cross_idx.append(idx)
        cross_sign.append(sign)
    return (
        torch.tensor(singles, dtype=torch.long),
        torch.tensor(all_pairs, dtype=torch.long).reshape(-1, 2),
        torch.tensor([pair_index[p] for p in cand_pairs], dtype=torch.long),
        torch.tensor(triples, dtype=torch.long).reshape(-1, 3),
        torch.tensor(cross_idx, dtype=torch.long).reshape(-1, 3),
        torch.tensor(cross_sign, dtype=torch.float64).reshape(-1, 3),
    )


@functools.lru_cache(maxsize=16)
def candidate_count(num_general: int, exclusive_pairs: tuple[tuple[int, int], ...] = ()) -> int:
    """K of ``enumerate_candidates`` for this row layout: the clip, the singles, the pairs and the triples."""
    singles, _, cand_pairs, triples, _, _ = _subset_tables(num_general, exclusive_pairs)
    return 1 + len(singles) + len(cand_pairs) + len(triples)


@functools.lru_cache(maxsize=16)
def _tables_on(num_general, exclusive_pairs, device):
    return tuple(t.to(device) for t in _subset_tables(num_general, exclusive_pairs))


def stack_rows(G, b, lower, upper):
    """All rows as one system: G [N, M + 2n, n], b [N, M + 2n] (general, then u <= upper, then -u <= -lower)."""
    N, _, n = G.shape
    eye = torch.eye(n, dtype=G.dtype, device=G.device).expand(N, n, n)
    return torch.cat([G, eye, -eye], 1), torch.cat([b, upper, -lower], 1)


def enumerate_candidates(G: torch.Tensor, b: torch.Tensor, u_des: torch.Tensor, lower: torch.Tensor,
                         upper: torch.Tensor, exclusive_pairs: tuple[tuple[int, int], ...] = (),
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All closed-form candidates: U [N, K, 3], valid [N, K] (non-singular), active [K, 3] row ids (-1 pad).

    ``G`` [N, M, 3], ``b`` [N, M] general rows, ``lower``/``upper`` [N, 3] bounds, ``u_des`` [N, 3].
    Row ids index the stacked system of ``stack_rows``. Order of K: clip, singles, pairs, triples.
    """
    N, M, _ = G.shape
    singles, pairs, cand_pairs, triples, tri_cross, tri_sign = _tables_on(M, exclusive_pairs, G.device)
    Gs, bs = stack_rows(G, b, lower, upper)
    gram_diag = _dot(Gs, Gs)  # [N, M + 6]
    r = (Gs @ u_des[:, :, None])[..., 0] - bs  # [N, M + 6]

    # one general row
    g1 = gram_diag[:, :M]
    valid1 = g1 > SINGULAR_TOL**2
    U1 = u_des[:, None, :] - (r[:, :M] / torch.where(valid1, g1, torch.ones_like(g1)))[..., None] * G

    # pairs: shared cross products
    ai, aj = Gs[:, pairs[:, 0]], Gs[:, pairs[:, 1]]  # [N, P, 3]
    cross = torch.linalg.cross(ai, aj, dim=-1)  # [N, P, 3]
    pi, pj = pairs[cand_pairs, 0], pairs[cand_pairs, 1]
    ci, cj = ai[:, cand_pairs], aj[:, cand_pairs]
    gii, gjj = gram_diag[:, pi], gram_diag[:, pj]
    gij = _dot(ci, cj)
    cross2 = cross[:, cand_pairs]
    det2 = _dot(cross2, cross2)
    valid2 = det2 > SINGULAR_TOL * gii * gjj
    det2_safe = torch.where(valid2, det2, torch.ones_like(det2))
    ri, rj = r[:, pi], r[:, pj]
    li = (gjj * ri - gij * rj) / det2_safe
    lj = (gii * rj - gij * ri) / det2_safe
    U2 = u_des[:, None, :] - li[..., None] * ci - lj[..., None] * cj

    # triples: the vertex by Cramer's rule with the shared cross products
    c = cross[:, tri_cross] * tri_sign[None, :, :, None]  # [N, T, 3 (which), 3 (xyz)]
    det3 = _dot(Gs[:, triples[:, 0]], c[:, :, 0])
    norms = gram_diag.sqrt()[:, triples].prod(-1)
    valid3 = det3.abs() > SINGULAR_TOL * norms
    det3_safe = torch.where(valid3, det3, torch.ones_like(det3))
    U3 = torch.einsum("ntw,ntwd->ntd", bs[:, triples], c) / det3_safe[..., None]

    U0 = torch.minimum(torch.maximum(u_des, lower), upper)[:, None, :]
    U = torch.cat([U0, U1, U2, U3], dim=1)
    valid = torch.cat([torch.ones_like(valid1[:, :1]), valid1, valid2, valid3], dim=1)
    pad = torch.full((1, 3), -1, dtype=torch.long, device=G.device)
    active = torch.cat(
        [
            pad,
            torch.cat([singles[:, None], pad[:, :2].expand(len(singles), 2)], 1),
            torch.cat([pairs[cand_pairs], pad[:, :1].expand(len(cand_pairs), 1)], 1),
            triples,
        ]
    )
    return U, valid, active


def feasibility_tolerance(G: torch.Tensor, b: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """Per-row slack [N, M] allowed in ``G u <= b``, scaled to the size of the row's terms at a point of the box.

    The scale is that of G u for u in [lower, upper], never that of u_des: a huge command must not buy a row slack."""
    u_scale = torch.maximum(lower.abs(), upper.abs()).amax(-1, keepdim=True).clamp_min(1.0)
    return FEASIBILITY_TOL * (1.0 + b.abs() + row_sum(G.abs()) * u_scale)


def candidates_feasible(U, G, b, lower, upper, tol) -> torch.Tensor:
    """[N, K] bool: candidates U [N, K, 3] within the bounds and every row (slack ``tol`` [N, M])."""
    ok = all_last(U >= lower[:, None] - FEASIBILITY_TOL * (1 + lower.abs()[:, None]))
    ok &= all_last(U <= upper[:, None] + FEASIBILITY_TOL * (1 + upper.abs()[:, None]))
    return ok & all_last(U @ G.transpose(1, 2) - b[:, None, :] <= tol[:, None, :])


def solve_active_set(G: torch.Tensor, b: torch.Tensor, u_des: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """Differentiable projection of u_des onto {G_S u = b_S}: u [N, 3] for active rows [N, 3] (-1 = none).

    u = u_des - A^T (A A^T)^-1 (A u_des - b) with the padded rows of A zeroed and their Gram diagonal set to 1.
    """
    mask = active >= 0  # [N, 3]
    idx = active.clamp_min(0)
    A = torch.gather(G, 1, idx[..., None].expand(-1, -1, 3)) * mask[..., None]
    bs = torch.gather(b, 1, idx) * mask
    gram = A @ A.transpose(1, 2) + torch.diag_embed((~mask).to(G.dtype))
    resid = (A @ u_des[:, :, None])[..., 0] - bs
    lam = torch.linalg.solve(gram, resid[..., None])
    return u_des - (A.transpose(1, 2) @ lam)[..., 0]


def select_candidate(G: torch.Tensor, b: torch.Tensor, u_des: torch.Tensor, lower: torch.Tensor,
                     upper: torch.Tensor, exclusive_pairs: tuple[tuple[int, int], ...] = (),
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The enumeration itself, no autograd: (u [N, 3], feasible [N], active [N, 3]); see ``solve_qp_exact``.

    Pure tensor code with static shapes, so it can be wrapped by ``torch.compile``.
    """
    U, valid, active_table = enumerate_candidates(G, b, u_des, lower, upper, exclusive_pairs)
    ok = valid & candidates_feasible(U, G, b, lower, upper, feasibility_tolerance(G, b, lower, upper))
    step = U - u_des[:, None, :]
    obj = _dot(step, step)
    obj = torch.where(ok, obj, torch.full_like(obj, float("inf")))
    best = obj.argmin(-1)
    feasible = ok.any(-1)
    active = active_table[best]
    active = torch.where(feasible[:, None], active, torch.full_like(active, -1))
    u = torch.gather(U, 1, best[:, None, None].expand(-1, 1, 3))[:, 0]
    return u, feasible, active


def _single_row_optimum(G, b, u_des, lower, upper, tol):
    """For each state, a feasible projection of u_des onto one general row it violates, if there is one
    (KKT with that row alone active, multiplier r_i / |a_i|^2 > 0: then it is the optimum).

    Returns u [n, 3], active [n, 3] (the row id, then -1 pad) and found [n] bool.
    """
    gram = _dot(G, G)  # [n, M]
    r = (G @ u_des[:, :, None])[..., 0] - b  # [n, M], > 0: violated at u_des
    usable = (r > 0) & (gram > SINGULAR_TOL**2)
    lam = r / torch.where(usable, gram, torch.ones_like(gram))
    U = u_des[:, None, :] - lam[..., None] * G  # [n, M, 3]
    ok = usable & candidates_feasible(U, G, b, lower, upper, tol)
    found = ok.any(-1)
    row = ok.to(torch.int8).argmax(-1)  # the first usable row
    u = torch.gather(U, 1, row[:, None, None].expand(-1, 1, 3))[:, 0]
    active = torch.stack([row, torch.full_like(row, -1), torch.full_like(row, -1)], -1)
    return u, active, found


def _row_and_box_optimum(G, b, u_des, lower, upper, tol):
    """The QP with one general row and the box, for each general row: a fast path and an infeasibility test.

    For row i alone, min ||u - u_des||^2 s.t. a_i . u <= b_i, lower <= u <= upper has the solution
    u(l) = clip(u_des - l a_i, lower, upper) with the multiplier l >= 0 the root of the non-increasing,
    piecewise linear phi(l) = a_i . u(l) - b_i (l = 0 if phi(0) <= 0). Its breakpoints are where a coordinate
    reaches a bound, l = (u_des_j - bound_j) / a_ij: six at most, so the root is exact (linear between
    them). That is the optimum of a relaxation of the full QP: where it satisfies every other row, it is the
    full QP's optimum (the QP is strictly convex). And where phi stays above the tolerance even past the last
    breakpoint, no box point satisfies row i: the QP is infeasible, no enumeration needed.

    Returns u [n, 3], active [n, 3] (ids of the ``stack_rows`` system: the row, then the bounds the clip
    holds, -1 pad), found [n] bool, infeasible [n] bool (some row no box point satisfies, or an empty axis).
    """
    n, M, _ = G.shape
    dead = (lower > upper).any(-1)
    ud = u_des[:, None, :]  # [n, 1, 3]
    lo, hi = lower[:, None, :], upper[:, None, :]
    safe = torch.where(G != 0, G, torch.ones_like(G))
    # breakpoints [n, M, 7]: 0 and the six bound crossings (the ones at l <= 0 do not matter)
    crossings = torch.cat([(ud - lo) / safe, (ud - hi) / safe], -1)
    crossings = torch.where(torch.cat([G, G], -1) != 0, crossings, torch.zeros_like(crossings)).clamp_min(0.0)
    knots = torch.cat([torch.zeros_like(crossings[..., :1]), crossings], -1).sort(-1).values  # [n, M, 7]
    u_at = torch.minimum(torch.maximum(ud[:, :, None, :] - knots[..., None] * G[:, :, None, :], lo[:, :, None, :]), hi[:, :, None, :])
    phi = row_sum(u_at * G[:, :, None, :]) - b[..., None]  # [n, M, 7], non-increasing along the knots
    infeasible = dead | (phi[..., -1] > tol).any(-1)
    below = phi <= 0
    first = below.to(torch.int8).argmax(-1)  # [n, M]: first knot with phi <= 0 (0 if the row holds at u_des)
    reachable = below.any(-1)
    k_hi = first[..., None]
    k_lo = (first - 1).clamp_min(0)[..., None]
    l_lo, l_hi = knots.gather(-1, k_lo)[..., 0], knots.gather(-1, k_hi)[..., 0]
    p_lo, p_hi = phi.gather(-1, k_lo)[..., 0], phi.gather(-1, k_hi)[..., 0]
    span = p_lo - p_hi
    lam = torch.where(span > 0, l_lo + p_lo * (l_hi - l_lo) / torch.where(span > 0, span, torch.ones_like(span)), l_hi)
    lam = torch.where(first == 0, torch.zeros_like(lam), lam)
    free = ud - lam[..., None] * G  # [n, M, 3]
    U = torch.minimum(torch.maximum(free, lo), hi)
    usable = reachable & (phi[..., 0] > 0) & (lam > 0)  # the row is violated at the clip and binds
    ok = usable & candidates_feasible(U, G, b, lower, upper, tol) & ~dead[:, None]
    found = ok.any(-1)
    row = ok.to(torch.int8).argmax(-1)  # [n]
    pick = lambda t: t.gather(1, row[:, None, None].expand(-1, 1, t.shape[-1]))[:, 0]  # noqa: E731
    u, free_row = pick(U), pick(free)
    # active set for the derivative: the row and the bounds the clip holds (upper: M + j, lower: M + 3 + j)
    j = torch.arange(3, device=G.device)
    bound_id = torch.where(free_row > upper, M + j, torch.where(free_row < lower, M + 3 + j, -1))  # [n, 3]
    held = bound_id >= 0
    order = torch.argsort((~held).to(torch.int8), dim=-1, stable=True)  # held bounds first
    bound_id = bound_id.gather(1, order)
    active = torch.cat([row[:, None], bound_id[:, :2]], -1)
    # three held bounds: the row is degenerate there, the vertex is fixed by the bounds alone
    active = torch.where(held.all(-1, keepdim=True), bound_id, active)
    return u, active, found & ~infeasible, infeasible


def solve_qp_exact(G: torch.Tensor, b: torch.Tensor, u_des: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                   exclusive_pairs: tuple[tuple[int, int], ...] = (),
                   select=select_candidate) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact batched solve of  min ||u - u_des||^2  s.t.  G u <= b,  lower <= u <= upper.

    The clip, then one violated row alone (with the box), answer most states exactly; a row with no point in the
    box is infeasible at once; the rest go through the enumeration ``select`` (maybe a compiled ``select_candidate``).

    Takes G [N, M, 3] float64 general rows, b [N, M], u_des [N, 3], bounds lower, upper [N, 3] and
    ``exclusive_pairs`` (general-row pairs never active together: antiparallel rows). Returns u [N, 3]
    (differentiable wrt G, b, bounds and u_des; meaningless where infeasible), feasible [N] bool and active [N, 3]
    long: the active set as ids of the ``stack_rows`` system (-1 pad; all -1 for the clip and where infeasible).
    """
    with torch.no_grad():
        Gd, bd, ud, lo, hi = (t.detach() for t in (G, b, u_des, lower, upper))
        clip = torch.minimum(torch.maximum(ud, lo), hi)
        clip_ok = (clip >= lo - FEASIBILITY_TOL * (1 + lo.abs())).all(-1)
        tol = feasibility_tolerance(Gd, bd, lo, hi)
        clip_ok &= ((Gd @ clip[:, :, None])[..., 0] - bd <= tol).all(-1)
        u_fast = clip
        feasible = clip_ok.clone()
        active = torch.full_like(clip, -1, dtype=torch.long)
        idx, enumerated = None, True
        if not bool(clip_ok.all()):
            idx = (~clip_ok).nonzero()[:, 0]
            # Second fast path: the projection onto one violated row, where it lies in the box and satisfies
            # the other rows (the cheapest exact answer near one boundary).
            u_1, a_1, one = _single_row_optimum(Gd[idx], bd[idx], ud[idx], lo[idx], hi[idx], tol[idx])
            if bool(one.any()):
                hit = idx[one]
                u_fast = u_fast.index_put((hit,), u_1[one])
                feasible = feasible.index_put((hit,), torch.ones_like(hit, dtype=torch.bool))
                active = active.index_put((hit,), a_1[one])
                idx = idx[~one]
            # The single filter's three rows, or few states: the third fast path and a cheap infeasibility test,
            # one violated row with the box solved exactly (``_row_and_box_optimum``: the optimum where it satisfies
            # the other rows too), then the enumeration. More rows (a deputy's pair rows: the enumeration grows with
            # their subsets) for many states: the infeasibility test alone, then the dual active-set method, whose
            # answers are certified (KKT, or a Farkas certificate), only the states it leaves uncertified enumerated.
            enumerated = G.shape[1] <= ENUMERATED_GENERAL_ROWS or (
                idx.numel() * candidate_count(G.shape[1], exclusive_pairs) <= ENUMERATION_BUDGET)
            if idx.numel() and enumerated:
                u_1, a_1, one, empty = _row_and_box_optimum(Gd[idx], bd[idx], ud[idx], lo[idx], hi[idx], tol[idx])
                if bool(one.any()):
                    hit = idx[one]
                    u_fast = u_fast.index_put((hit,), u_1[one])
                    feasible = feasible.index_put((hit,), torch.ones_like(hit, dtype=torch.bool))
                    active = active.index_put((hit,), a_1[one])
                idx = idx[~one & ~empty]  # the certainly infeasible stay flagged (feasible False), not enumerated
            elif idx.numel():  # the same infeasibility test alone: a row above b at the box's best point for it
                G_i, lo_i, hi_i = Gd[idx], lo[idx], hi[idx]
                lowest = row_sum(torch.minimum(G_i * lo_i[:, None, :], G_i * hi_i[:, None, :]))
                idx = idx[~((lowest - bd[idx] > tol[idx]).any(-1) | (lo_i > hi_i).any(-1))]
        if not enumerated and idx.numel():
            u_a, certified, empty, slots = solve_qp_active_set(Gd[idx], bd[idx], ud[idx], lo[idx], hi[idx])
            hit = idx[certified]
            u_fast = u_fast.index_put((hit,), u_a[certified])
            feasible = feasible.index_put((hit,), torch.ones_like(hit, dtype=torch.bool))
            active = active.index_put((hit,), slots[certified])
            idx = idx[~certified & ~empty]
        # the enumeration in chunks: its [n, 72, 3] candidates would take GBs for a million states at once
        # (split of an empty index is one empty part: skipped, the enumeration costs ~50 ops even on no state)
        for part in () if idx is None or idx.numel() == 0 else idx.split(ENUMERATION_CHUNK):
            u_s, f_s, a_s = select(Gd[part], bd[part], ud[part], lo[part], hi[part], exclusive_pairs)
            u_fast = u_fast.index_put((part,), u_s)
            feasible = feasible.index_put((part,), f_s)
            active = active.index_put((part,), a_s)
    tracked = (G, b, u_des, lower, upper)
    if torch.is_grad_enabled() and any(t.requires_grad for t in tracked):
        Gs, bs = stack_rows(G, b, lower, upper)
        u = solve_active_set(Gs, bs, u_des, active)
        # the clip candidate has no general row active: differentiate the clip itself
        clip = torch.minimum(torch.maximum(u_des, lower), upper)
        u = torch.where((active < 0).all(-1, keepdim=True), clip, u)
    else:
        u = u_fast
    return u, feasible, active


def solve_qp_qpth(G: torch.Tensor, b: torch.Tensor, u_des: torch.Tensor, max_iter: int = 20):
    """The same QP by qpth's batched primal-dual interior point method (optional dependency, imported here).

    Returns u [N, 3] and feasible [N] (a posteriori: all rows hold to 1e-6 at qpth's answer); uncertified
    (docs/filter.md#the-exact-solver-solverexact-default)."""
    try:
        from qpth.qp import QPFunction, QPSolvers
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError(
            "solver='qpth' needs qpth: pip install --no-deps qpth==0.0.18 && pip install cvxpy"
        ) from err
    N = G.shape[0]
    Q = 2.0 * torch.eye(3, dtype=G.dtype, device=G.device).expand(N, 3, 3)
    e = torch.empty(0, dtype=G.dtype, device=G.device)
    u = QPFunction(verbose=-1, maxIter=max_iter, solver=QPSolvers.PDIPM_BATCHED)(Q, -2.0 * u_des, G, b, e, e)
    resid = (G @ u.detach()[:, :, None])[..., 0] - b.detach()
    return u, (resid <= 1e-6 * (1 + b.detach().abs())).all(-1)


# ------------------------------------------------------------------------------------------------------------------
# Any number of variables: a batched dual active-set method (module doc)
ACTIVE_SET_DEPENDENT_TOL = 1e-12  # |z|^2 of a unit row below which it counts as a combination of the working set
ACTIVE_SET_RATIO_TOL = 1e-12  # dual-step coefficients r_k at or below this count as <= 0 (no drop through row k)
KKT_TOL = 1e-9  # relative, for the multipliers' sign and the stationarity of the certified answer
COMPACT_FRACTION = 4  # the iterating states are compacted once 1 / COMPACT_FRACTION of them are done


def _active_set_tolerance(C: torch.Tensor, d: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """``feasibility_tolerance`` of the stacked rows C [N, R, n], d [N, R] with bounds that may be infinite: the
    scale of u is that of the finite bounds (at least 1)."""
    finite = lambda t: torch.where(torch.isfinite(t), t.abs(), torch.zeros_like(t))  # noqa: E731
    u_scale = torch.maximum(finite(lower), finite(upper)).amax(-1, keepdim=True).clamp_min(1.0)
    return FEASIBILITY_TOL * (1.0 + d.abs() + row_sum(C.abs()) * u_scale)


def _working_rows(C: torch.Tensor, d: torch.Tensor, slots: torch.Tensor):
    """The rows in the working set (``slots`` [T, n], -1 = empty): A [T, n, n] (zero rows where empty), d_W [T, n]
    and the Gram matrix A A^T with ones on the diagonal of the empty slots (so it stays invertible)."""
    valid = slots >= 0
    T, R, n = C.shape
    # rows picked from the flattened system by index_select, and a float mask: several times faster on CPU than
    # advanced indexing, gather or a bool mask
    flat = (slots.clamp_min(0) + R * torch.arange(T, device=C.device)[:, None]).flatten()
    mask = valid.to(C.dtype)
    A = C.reshape(T * R, n).index_select(0, flat).reshape(slots.shape + (n,)) * mask[..., None]
    d_w = d.reshape(T * R).index_select(0, flat).reshape(slots.shape) * mask
    gram = A @ A.transpose(1, 2) + torch.diag_embed((~valid).to(C.dtype))
    return A, d_w, gram, valid


def _dual_active_set(C, d, tol, target, lower, upper, max_iterations, working=None):
    """The iteration of ``solve_qp_active_set`` on unit rows C [N, R, n], d [N, R] (stacked, bounds included), no
    autograd: (slots [N, n] long, status [N] int8: 1 optimal, 2 infeasible, 0 iteration cap reached).

    Starts from the clip of ``target`` to the bounds with the clipped bounds as working set (their multipliers
    |t - clip| >= 0): the minimizer over that set, dual feasible, as the method needs. Or from ``working`` [N, n]
    (independent rows, -1 empty): u the projection of the target onto them, with their multipliers, which must
    be >= 0 (the working set of an optimum of a relaxation, e.g. the team split's).
    """
    N, R, n = C.shape
    K = R - 2 * n
    dev = C.device
    if working is None:
        u = torch.minimum(torch.maximum(target, lower), upper)
        j = torch.arange(n, device=dev)
        slots = torch.where(target > upper, K + j, torch.where(target < lower, K + n + j, -1)).expand(N, n).clone()
        lam = (target - u).abs()
    else:
        slots = working.clone()
        A, d_w, gram, valid = _working_rows(C, torch.where(torch.isfinite(d), d, torch.zeros_like(d)), slots)
        lam = torch.linalg.solve(gram, ((A @ target[:, :, None])[..., 0] - d_w)[..., None])[..., 0] * valid
        u = target - (A.transpose(1, 2) @ lam[:, :, None])[..., 0]
        lam = lam.clamp_min(0.0)
    p = torch.full((N,), -1, dtype=torch.long, device=dev)
    lam_p = torch.zeros(N, dtype=C.dtype, device=dev)
    status = torch.zeros(N, dtype=torch.int8, device=dev)
    # a zero row with d < 0 holds for no u
    zero_rows = ~(C != 0).any(-1)
    status[((d < -tol) & zero_rows).any(-1)] = 2
    work = (status == 0).nonzero()[:, 0]
    out_slots = slots.clone()
    # the states still iterating, compacted: iterate, working set, multipliers, row being added and its multiplier
    u, sl, lam, p, lam_p, Cw, dw, tolw = (t[work] for t in (u, slots, lam, p, lam_p, C, d, tol))
    done = torch.zeros_like(p, dtype=torch.int8)  # 1 optimal, 2 infeasible, 0 still iterating
    for _ in range(max_iterations):
        if work.numel() == 0:
            break
        T = work.numel()
        valid = sl >= 0
        # a new row to add where none is being added: the most violated one (rows of unit norm)
        # [T, R]: the general rows by a row times C^T (a faster bmm than C u), the bound rows (+-I) elementwise
        excess = torch.cat([(u[:, None, :] @ Cw[:, :K].transpose(1, 2))[:, 0], u, -u], -1) - dw - tolw
        # (empty slots scatter into a spare last column, so they never overwrite a row's mark)
        in_set = torch.zeros(T, R + 1, dtype=torch.bool, device=dev).scatter(1, torch.where(valid, sl, R), True)[:, :R]
        worst, which = torch.where(in_set, torch.full_like(excess, -math.inf), excess).max(-1)
        fresh = p < 0
        optimal = fresh & ~(worst > 0)
        p = torch.where(fresh, which, p)
        lam_p = torch.where(fresh, torch.zeros_like(lam_p), lam_p)
        # a finished state is a fixed point of the step (optimal: nothing moves; infeasible: the same step again), so
        # it may ride along until enough are done to pay for the copies of the compaction, done before the step
        done = torch.where(optimal, 1, done).to(torch.int8)
        finished = done > 0
        count = int(finished.sum())
        if count == T or count * COMPACT_FRACTION >= T:
            status[work[finished]] = done[finished]
            out_slots[work[finished]] = sl[finished]
            keep = (~finished).nonzero()[:, 0]
            work = work[keep]
            u, sl, lam, p, lam_p, Cw, dw, tolw, done, optimal, valid = (
                t.index_select(0, keep) for t in (u, sl, lam, p, lam_p, Cw, dw, tolw, done, optimal, valid))
            T = work.numel()
            if T == 0:
                break
        rows = torch.arange(T, device=dev)
        A, _, gram, _ = _working_rows(Cw, dw, sl)
        at = p + R * rows  # row p of each state in the flattened system
        a = Cw.reshape(T * R, n).index_select(0, at)  # [T, n]
        r = torch.linalg.solve(gram, (A @ a[:, :, None]))[..., 0] * valid  # dual step
        z = a - (A.transpose(1, 2) @ r[:, :, None])[..., 0]  # primal step: a_p projected off the working rows
        zz = row_sum(z * z)
        dependent = (zz <= ACTIVE_SET_DEPENDENT_TOL) | valid.all(-1)
        s_p = row_sum(a * u) - dw.reshape(T * R).index_select(0, at)
        t_full = (s_p / torch.where(dependent, torch.ones_like(zz), zz)).clamp_min(0.0)
        t_full = torch.where(dependent, torch.full_like(zz, math.inf), t_full)  # to where a_p u = d_p
        droppable = valid & (r > ACTIVE_SET_RATIO_TOL)
        ratio = torch.where(droppable, lam / torch.where(droppable, r, torch.ones_like(r)), torch.full_like(r, math.inf))
        t_part, k = ratio.min(-1)
        infeasible = ~optimal & dependent & torch.isinf(t_part)
        moving = ~optimal & ~infeasible
        t = torch.where(moving, torch.minimum(t_full, t_part), torch.zeros_like(zz))
        u = u - t[:, None] * z
        lam = torch.where(valid, lam - t[:, None] * r, torch.zeros_like(lam)).clamp_min(0.0)
        lam_p = lam_p + t
        full = moving & (t_full <= t_part)
        drop = moving & ~full
        # full step: p joins the working set in its first empty slot (there is one: z != 0)
        first_empty = (~valid).to(torch.int8).argmax(-1)
        add = torch.zeros_like(valid).scatter(1, first_empty[:, None], full[:, None])
        sl = torch.where(add, p[:, None], sl)
        lam = torch.where(add, lam_p[:, None], lam)
        p = torch.where(full | optimal, torch.full_like(p, -1), p)
        # partial step: the row whose multiplier reached zero leaves
        gone = torch.zeros_like(valid).scatter(1, k[:, None], drop[:, None])
        sl = torch.where(gone, torch.full_like(sl, -1), sl)
        lam = torch.where(gone, torch.zeros_like(lam), lam)
        done = torch.where(infeasible, 2, done).to(torch.int8)
    status[work] = done
    out_slots[work] = sl
    return out_slots, status


def solve_qp_active_set(C: torch.Tensor, d: torch.Tensor, target: torch.Tensor, lower: torch.Tensor,
                        upper: torch.Tensor, max_iterations: int | None = None, working: torch.Tensor | None = None,
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact batched solve of  min ||u - target||^2  s.t.  C u <= d,  lower <= u <= upper,  u in R^n (module doc).

    Args:
        C: [N, K, n] float64, d: [N, K] finite general rows. target: [N, n]. lower, upper: [N, n] bounds (may be
        -inf / +inf). max_iterations: cap of the active-set loop, default 4 (n + K + 2n). working: [N, n] long,
        optional: a start of the method, ids of independent rows of the ``stack_rows`` system (-1 empty) whose
        multipliers at the projection of the target onto them are >= 0 (a relaxation's optimum).
    Returns:
        u [N, n]: differentiable wrt target, C, d and the bounds through the final working set; meaningful where
        ``certified``. certified [N] bool: the KKT conditions hold at u (it is then the optimum). infeasible [N]
        bool: a certificate that no point satisfies the rows and bounds. active [N, n] long: the working set as
        ids of the ``stack_rows`` system (-1 pad). A state neither certified nor infeasible did not converge.
    """
    K, n = C.shape[1:]
    if max_iterations is None:
        max_iterations = 4 * (3 * n + K)
    Cs, ds = stack_rows(C, d, lower, upper)
    # infinite bounds are rows that never bind: a finite stand-in keeps inf out of the (differentiable) algebra
    bounded = torch.isfinite(ds)
    ds = torch.where(bounded, ds, torch.zeros_like(ds))
    with torch.no_grad():
        Cd, dd = Cs.detach(), ds.detach()
        tol = _active_set_tolerance(Cd, dd, lower.detach(), upper.detach())
        norm = torch.linalg.vector_norm(Cd, dim=-1)
        scale = torch.where(norm > 0, norm, torch.ones_like(norm))
        # unit rows: the same half-spaces, a well-scaled working-set Gram matrix
        Cu, du, tolu = Cd / scale[..., None], torch.where(bounded, dd / scale, math.inf), tol / scale
        dead = (lower.detach() > upper.detach() + FEASIBILITY_TOL * (1 + upper.detach().abs())).any(-1)
        slots, status = _dual_active_set(Cu, du, tolu, target.detach(), lower.detach(), upper.detach(), max_iterations,
                                         working)
        status = torch.where(dead, torch.full_like(status, 2), status)
    # the answer on its working set, differentiable: u = t - A^T (A A^T)^-1 (A t - d_W) with unit rows A
    if torch.is_grad_enabled() and any(t.requires_grad for t in (C, d, target, lower, upper)):
        norm = torch.linalg.vector_norm(Cs, dim=-1, keepdim=True)
        unit = Cs / torch.where(norm > 0, norm, torch.ones_like(norm))
        d_unit = ds / torch.where(norm[..., 0] > 0, norm[..., 0], torch.ones_like(norm[..., 0]))
    else:  # no gradient: the iteration's unit rows, the same floats
        unit, d_unit = Cu, torch.where(bounded, du, 0.0)
    A, d_w, gram, valid = _working_rows(unit, d_unit, slots)
    lam = torch.linalg.solve(gram, ((A @ target[:, :, None])[..., 0] - d_w)[..., None])[..., 0] * valid
    u = target - (A.transpose(1, 2) @ lam[:, :, None])[..., 0]
    with torch.no_grad():
        ud, lamd, Ad = u.detach(), lam.detach(), A.detach()
        resid = (Cu @ ud[:, :, None])[..., 0] - du  # [N, R]
        primal = (resid <= tolu).all(-1)
        step = row_sum((target.detach() - ud).abs())[:, None]
        dual = (lamd >= -KKT_TOL * (1 + step)).all(-1)
        station = ud - target.detach() + (Ad.transpose(1, 2) @ lamd[:, :, None])[..., 0]
        stationary = (station.abs() <= KKT_TOL * (1 + target.detach().abs() + row_sum(lamd.abs())[:, None])).all(-1)
        tight = torch.where(valid, ((Ad @ ud[:, :, None])[..., 0] - torch.gather(du, 1, slots.clamp_min(0))).abs()
                            <= torch.gather(tolu, 1, slots.clamp_min(0)), True).all(-1)
        certified = (status == 1) & primal & dual & stationary & tight & torch.isfinite(ud).all(-1)
    return u, certified, status == 2, slots
