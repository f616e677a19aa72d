"""InspectionRTA: the paper's active set invariance filter (ASIF), batched in float64 (docs/filter.md)."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from inspection.constants import check_choice
from inspection.dynamics import MASS, MEAN_MOTION, ORBIT_PERIOD, U_MAX, cw_matrices, zoh_matrices
from inspection.rta.cbf import (CBF, AxisSpeed, CBFParams, ChiefCollision, KeepIn, check_tensor,
                                constraint_rows, paper_cbfs)
from inspection.rta.least_violation import solve_min_violation
from inspection.rta.qp import all_last, select_candidate, solve_qp_exact, solve_qp_qpth

SOLVERS = ("exact", "qpth")
MAX_DISCRETE_ITERS = 100  # sequential-QP re-linearizations of the discrete rows; 2 converge (docs/filter.md)


def _compiled_select():
    """``select_candidate`` under torch.compile, eager (with a warning) if compiling fails."""
    compiled = torch.compile(select_candidate, dynamic=True)
    state = {"fn": compiled}

    def select(*args):
        try:
            return state["fn"](*args)
        except Exception as err:  # inductor needs a C++ toolchain; the eager function gives the same answer
            if state["fn"] is select_candidate:
                raise
            warnings.warn(f"torch.compile of the RTA solver failed ({type(err).__name__}: {err}); using eager")
            state["fn"] = select_candidate
            return select_candidate(*args)

    return select


FILTER_CHUNK = 32768  # states per pass through the solver stages
# rows are scaled down where an entry passes this: the least-violation fallback squares residuals times 1e8
_ROW_SCALE_LIMIT = 1e50


def sane_rows(G: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rows ``G u <= b`` (G [N, M, n], b [N, M], float64) the solvers take at any finite state, and
    ``impossible`` [N, M] (no u satisfies them); sane rows unchanged
    (docs/filter.md#rows-at-absurd-states-sane_rows)."""
    if b.numel() == 0 or bool(
        (G.abs().amax() <= _ROW_SCALE_LIMIT) & (b.abs().amax() <= _ROW_SCALE_LIMIT)  # False for NaN and inf
    ):
        return G, b, torch.zeros_like(b, dtype=torch.bool)  # sane already (every state short of absurd)
    finite_G = all_last(torch.isfinite(G))
    always = finite_G & (b == math.inf)
    impossible = ~finite_G | torch.isnan(b) | (b == -math.inf)
    blank = always | impossible
    G = torch.where(blank[..., None], torch.zeros_like(G), G)
    b = torch.where(always, torch.zeros_like(b), torch.where(impossible, -torch.ones_like(b), b))
    size = torch.maximum(G.abs().amax(-1), b.abs())
    scale = torch.where(size > _ROW_SCALE_LIMIT, size / _ROW_SCALE_LIMIT, torch.ones_like(size))
    return G / scale[..., None], b / scale, impossible


def axis_bounds(G: torch.Tensor, b: torch.Tensor, rows: torch.Tensor, axes: torch.Tensor,
                u_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows ``rows`` [R] of G u <= b (G [N, K, 3], b [N, K]), each on axis ``axes`` [R] alone, folded with
    the box |u_j| <= u_max into ``(lower, upper)`` [N, 3] within [-2 u_max, 2 u_max]: the same feasible set."""
    N = G.shape[0]
    full = G.new_full((N, 3), u_max)
    if rows.numel() == 0:
        return -full, full
    coef = G[:, rows, axes]  # [N, R]: each row's coefficient on its axis
    rhs = b[:, rows]
    ratio = (rhs / torch.where(coef != 0, coef, torch.ones_like(coef))).clamp(-2 * u_max, 2 * u_max)
    index = axes.expand(N, -1)
    upper = full.scatter_reduce(1, index, torch.where(coef > 0, ratio, full[:, :1]), "amin", include_self=True)
    lower = (-full).scatter_reduce(1, index, torch.where(coef < 0, ratio, -full[:, :1]), "amax", include_self=True)
    # a zero row with a negative right-hand side can never hold: empty the axis
    dead = torch.zeros_like(full, dtype=torch.bool).scatter_reduce(1, index, (coef == 0) & (rhs < 0), "amax",
                                                                   include_self=True)
    return torch.where(dead, full, lower), torch.where(dead, -full, upper)


def fall_back(u: torch.Tensor, infeasible: torch.Tensor, G: torch.Tensor, b: torch.Tensor, impossible: torch.Tensor,
              u_des: torch.Tensor, weights: torch.Tensor, u_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(u [N, 3], infeasible [N]): the QP's u where feasible, else the least-violation control of the rows
    G [N, M, 3] <= b [N, M] (less the ``impossible`` ones; ``weights`` [M]); a non-finite u becomes 0, flagged."""
    if infeasible.any():
        idx = infeasible.nonzero()[:, 0]
        # a row no control can change (non-finite at this state) takes no part in the least violation
        b_fb = torch.where(impossible, torch.zeros_like(b), b)
        u = u.index_put((idx,), solve_min_violation(G[idx], b_fb[idx], u_des[idx], weights, u_max))
    return zero_if_not_finite(u, infeasible)


def zero_if_not_finite(u: torch.Tensor, infeasible: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The filters' last line of defence: (u [N, n], infeasible [N]) with each row of u that is not finite made
    zero and flagged in ``infeasible`` (both as given where every row is finite)."""
    lost = ~torch.isfinite(u).all(-1)
    if bool(lost.any()):
        u = torch.where(lost[:, None], torch.zeros_like(u), u)
        infeasible = infeasible | lost
    return u, infeasible


class InspectionRTA(nn.Module):
    """``rta(state [N, 6], u_des [N, 3] N, others=None)`` -> TensorDict [N]: ``action`` [N, 3] N,
    ``intervened``, ``infeasible`` [N] bool, ``h`` [N, K] (docs/filter.md#output).

    ``mean_motion`` rad/s, ``mass`` kg, ``u_max`` N per axis; ``violation_weights``: one per constraint (default each
    one's ``weight``); ``discrete_dt``: None or the hold in s; ``constraints`` replace the paper's six,
    ``extra_constraints`` are appended (docs/filter.md#constraints-are-data). ``TeamRTA`` uses the rows and ``solve``.
    """

    def __init__(self, params: CBFParams | None = None, mean_motion: float = MEAN_MOTION, mass: float = MASS,
                 u_max: float = U_MAX, solver: str = "exact", intervention_tol: float = 1e-2,
                 violation_weights: tuple[float, ...] | None = None, discrete_dt: float | None = None,
                 discrete_iters: int = 2, compile_solver: bool = False, constraints: tuple[CBF, ...] | None = None,
                 extra_constraints: tuple[CBF, ...] = ()):
        super().__init__()
        check_choice("solver", solver, SOLVERS)
        if discrete_dt is not None and not 0 < discrete_dt <= ORBIT_PERIOD:
            raise ValueError(f"discrete_dt must be None or a hold of seconds in (0, {ORBIT_PERIOD:.0f}] (one orbit), "
                             f"got {discrete_dt!r}")
        if not (isinstance(discrete_iters, int) and 1 <= discrete_iters <= MAX_DISCRETE_ITERS):
            raise ValueError(f"discrete_iters must be an integer in [1, {MAX_DISCRETE_ITERS}], got {discrete_iters!r}")
        if not u_max > 0:
            raise ValueError(f"u_max must be positive (N), got {u_max!r}")
        self.params = params if params is not None else CBFParams()
        cbfs = (tuple(constraints) if constraints is not None else paper_cbfs(self.params)) + tuple(extra_constraints)
        bad = [c for c in cbfs if not isinstance(c, CBF)]
        if bad or not cbfs:
            raise ValueError(f"constraints must be a non-empty set of inspection.rta.cbf.CBF instances, got {bad or cbfs!r}")
        if violation_weights is not None:
            weights = tuple(violation_weights)
            if len(weights) != len(cbfs) or not all(w > 0 for w in weights):
                raise ValueError(f"violation_weights must be {len(cbfs)} positive numbers (one per constraint), "
                                 f"got {violation_weights!r}")
            cbfs = tuple(dataclasses.replace(c, weight=float(w)) for c, w in zip(cbfs, weights))
        if discrete_dt is not None and any(c.other is not None for c in cbfs):
            raise ValueError("discrete_dt takes constraints on the deputy's own state only; relative constraints "
                             f"{[c.name for c in cbfs if c.other is not None]} have continuous-time rows")
        self.cbfs = cbfs
        self.cbf_names = tuple(c.name for c in cbfs)
        self.mean_motion, self.mass, self.u_max = float(mean_motion), float(mass), float(u_max)
        self.solver = solver
        self.intervention_tol = float(intervention_tol)
        self.discrete_dt = None if discrete_dt is None else float(discrete_dt)
        self.discrete_iters = discrete_iters
        self._select = select_candidate
        if compile_solver:
            self._select = _compiled_select()
        # a chief-collision and a keep-in row (along p_hat, opposite signs) are never active together
        self._axis_rows = [(i, c.axis) for i, c in enumerate(cbfs) if c.axis is not None]
        self.general_rows: list[int] = [i for i, c in enumerate(cbfs) if c.axis is None]
        self._axis_index = (torch.tensor([i for i, _ in self._axis_rows], dtype=torch.long),
                            torch.tensor([j for _, j in self._axis_rows], dtype=torch.long))
        kinds = [type(cbfs[i]) for i in self.general_rows]
        self._exclusive = tuple((a, b) for a in range(len(kinds)) for b in range(a + 1, len(kinds))
                                if {kinds[a], kinds[b]} == {ChiefCollision, KeepIn})
        A, B = cw_matrices(mean_motion, mass)
        self.register_buffer("A", A, persistent=False)
        self.register_buffer("B", B, persistent=False)
        self.register_buffer("violation_weights", torch.tensor([c.weight for c in cbfs], dtype=torch.float64),
                             persistent=False)
        eye = torch.eye(3, dtype=torch.float64)
        self.register_buffer("box_G", torch.cat([eye, -eye]), persistent=False)  # [6, 3]
        if self.discrete_dt is not None:
            Phi, Gamma = zoh_matrices(self.discrete_dt, mean_motion, mass)
            self.register_buffer("Phi", Phi, persistent=False)
            self.register_buffer("Gamma", Gamma, persistent=False)
            self._discrete_layout()

    def extra_repr(self) -> str:
        return f"solver={self.solver!r}, discrete_dt={self.discrete_dt}, constraints={list(self.cbf_names)}"

    def continuous_rows(
        self, state: torch.Tensor, others: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``cbf.constraint_rows`` of this filter's set: G [N, K, 3], b [N, K], h [N, K]."""
        return constraint_rows(state, self.A, self.B, self.cbfs, others)

    def _discrete_layout(self) -> None:
        """The discrete rows' layout, weights and pairs never active together."""
        linear, distance, speed = [], [], []
        for i, c in enumerate(self.cbfs):
            if isinstance(c, AxisSpeed):
                speed.append(i)
            else:
                linear.append(i)
                if isinstance(c, ChiefCollision):
                    distance.append(i)
        self._discrete = (linear, distance, speed)
        w = [self.cbfs[i].weight for i in linear + distance + speed + speed]
        self.register_buffer("discrete_weights", torch.tensor(w, dtype=torch.float64), persistent=False)
        first = len(linear) + len(distance)
        self._discrete_exclusive = tuple((first + k, first + len(speed) + k) for k in range(len(speed)))
        lin = torch.tensor([c.alpha_linear for c in self.cbfs], dtype=torch.float64)
        self.register_buffer("decay", torch.exp(-lin * self.discrete_dt), persistent=False)

    def discrete_rows(self, state: torch.Tensor, u_lin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The rows over one hold of ``discrete_dt`` s, linearized at u_lin [N, 3]:
        G [N, R, 3], b [N, R]: the non-axis constraints' g(x+) >= decay g(x), the chief collisions' hyperplanes,
        v+_j <= w_j, then -v+_j <= w_j (docs/filter.md#discrete-time-rows-discrete_dt-option)."""
        N = state.shape[0]
        x_next = state @ self.Phi.T + u_lin @ self.Gamma.T
        linear, distance, speed = self._discrete
        G_rows, b_rows = [], []
        for i in linear:
            c = self.cbfs[i]
            (g_now, _), (g_next, dg_next) = c.smooth_value_and_gradient(state), c.smooth_value_and_gradient(x_next)
            slope = dg_next @ self.Gamma  # [N, 3]: d g(x+) / d u
            G_rows.append(-slope)
            b_rows.append(g_next - (slope * u_lin).sum(-1) - self.decay[i] * g_now)
        Phi_p, Gamma_p = self.Phi[:3], self.Gamma[:3]
        p_next = x_next[:, :3]
        p_hat_next = p_next / torch.linalg.vector_norm(p_next, dim=-1, keepdim=True).clamp_min(1e-9)
        for i in distance:
            G_rows.append(-(p_hat_next @ Gamma_p))
            # 0.1 mm of margin: the env may round the action to float32 (~1e-7 m after a 10 s hold)
            b_rows.append((p_hat_next * (state @ Phi_p.T)).sum(-1) - self.cbfs[i].collision_radius - 1e-4)
        Phi_v, Gamma_v = self.Phi[3:], self.Gamma[3:]
        v_free = state @ Phi_v.T  # [N, 3]
        w = {}
        for i in speed:
            c = self.cbfs[i]
            h_now, _ = c.value_and_gradient(state)
            w[i] = torch.sqrt((c.v_max**2 + c.bias - self.decay[i] * (h_now + c.bias)).clamp_min(0.0))
        for sign in (1.0, -1.0):
            for i in speed:
                j = self.cbfs[i].velocity_axis
                G_rows.append(sign * Gamma_v[j].expand(N, 3))
                b_rows.append(w[i] - sign * v_free[:, j])
        return torch.stack(G_rows, 1), torch.stack(b_rows, 1)

    def bounds_from_axis_rows(self, G: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The one-axis rows of ``continuous_rows`` (G [N, K, 3], b [N, K]) folded with
        the box into ``(lower, upper)`` [N, 3] N (``axis_bounds``)."""
        return axis_bounds(G, b, *(t.to(G.device) for t in self._axis_index), self.u_max)

    def solve(self, G: torch.Tensor, b: torch.Tensor, u_des: torch.Tensor, continuous: bool,
              weights: torch.Tensor | None = None,
              bounds: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """min ||u - u_des||^2 over the box s.t. G u <= b: ``(u [N, 3] N, infeasible [N], active [N, 3])``.

        G [N, M, 3], b [N, M], u_des [N, 3] in the box: the rows of ``continuous_rows`` (``continuous``) or
        ``discrete_rows``, then the caller's, with ``weights`` [M]; ``bounds``: ``bounds_from_axis_rows`` if known. A
        non-finite u is 0, flagged. ``active``: the active rows' ids (general, then upper, then lower bounds; -1 pad;
        all -1 at the clip, where infeasible and for qpth)."""
        G, b, impossible = sane_rows(G, b)
        if self.solver == "exact":
            if continuous:
                lower, upper = self.bounds_from_axis_rows(G, b) if bounds is None else bounds
                general = self.general_rows + list(range(len(self.cbfs), G.shape[1]))
                u, feasible, active = solve_qp_exact(G[:, general], b[:, general], u_des, lower, upper, self._exclusive,
                                                     self._select)
            else:
                box = u_des.new_full(u_des.shape, self.u_max)
                u, feasible, active = solve_qp_exact(G, b, u_des, -box, box, self._discrete_exclusive, self._select)
        else:
            N = G.shape[0]
            Gf = torch.cat([G, self.box_G.expand(N, 6, 3)], 1)
            bf = torch.cat([b, b.new_full((N, 6), self.u_max)], 1)
            u, feasible = solve_qp_qpth(Gf, bf, u_des)
            active = torch.full_like(u, -1, dtype=torch.long)
        u, infeasible = fall_back(u, ~feasible, G, b, impossible, u_des, weights if weights is not None else (
            self.violation_weights if continuous else self.discrete_weights), self.u_max)
        return u, infeasible, torch.where(infeasible[:, None], torch.full_like(active, -1), active)

    def forward(self, state: torch.Tensor, u_des: torch.Tensor, others: torch.Tensor | None = None) -> TensorDict:
        """Filter ``u_des`` [N, 3] N at ``state`` [N, 6] (m, m/s): float64 tensors or numpy arrays."""
        state = torch.from_numpy(state) if isinstance(state, np.ndarray) else state
        u_des = torch.from_numpy(u_des) if isinstance(u_des, np.ndarray) else u_des
        N = check_tensor(state, "state", "[N, 6]", lambda s: s.dim() == 2 and s.shape[-1] == 6,
                         "[N, 6] (x, y, z, vx, vy, vz)").shape[0]
        check_tensor(u_des, "u_des", "[N, 3]", lambda u: u.dim() == 2 and u.shape[-1] == 3 and u.shape[0] == N,
                     f"[N, 3] with N = {N} (the state's)")
        if state.device != self.A.device:
            raise ValueError(f"state is on {state.device}, the filter on {self.A.device}: move one of them")
        others = self._check_others(others, state)

        if state.shape[0] <= FILTER_CHUNK:
            return self._filter(state, u_des, others)
        # in chunks: every stage's temporaries stay bounded whatever N
        chunks = [None] * len(state.split(FILTER_CHUNK)) if others is None else others.split(FILTER_CHUNK)
        parts = [self._filter(s, u, o) for s, u, o in zip(state.split(FILTER_CHUNK), u_des.split(FILTER_CHUNK), chunks)]
        return torch.cat(parts)

    def _check_others(self, others, state: torch.Tensor) -> torch.Tensor | None:
        """``others``: None, or a finite float64 [N, J, 6] covering every relative constraint."""
        needed = max((c.other + 1 for c in self.cbfs if c.other is not None), default=0)
        if others is None:
            if needed:
                raise ValueError(f"the constraint set reads {needed} other spacecraft: pass others [N, {needed}, 6]")
            return None
        others = torch.from_numpy(others) if isinstance(others, np.ndarray) else others
        N = state.shape[0]
        check_tensor(others, "others", "[N, J, 6]", lambda o: o.dim() == 3 and o.shape[0] == N and o.shape[-1] == 6
                     and o.shape[1] >= needed, f"[N, J, 6] with N = {N} (the state's) and J >= {needed}")
        if others.device != state.device:
            raise ValueError(f"others is on {others.device}, the state on {state.device}: move one of them")
        return others

    def _filter(self, state: torch.Tensor, u_des: torch.Tensor, others: torch.Tensor | None = None) -> TensorDict:
        # the filter protects the command that can be applied (docs/filter.md, "Out-of-box commands are clipped first")
        u_box = u_des.clamp(-self.u_max, self.u_max)
        G, b, h = self.continuous_rows(state, others)
        if self.discrete_dt is None:
            u, infeasible, _ = self.solve(G, b, u_box, continuous=True)
        else:
            u = u_box
            for _ in range(self.discrete_iters):
                # the detach keeps autograd to the last solve's active set
                Gd, bd = self.discrete_rows(state, u.detach().clamp(-self.u_max, self.u_max))
                u, infeasible, _ = self.solve(Gd, bd, u_box, continuous=False)
        action = u.clamp(-self.u_max, self.u_max)
        intervened = torch.linalg.vector_norm(u_des - action, dim=-1) > self.intervention_tol
        return TensorDict({"action": action, "intervened": intervened, "infeasible": infeasible, "h": h},
                          batch_size=[state.shape[0]])
