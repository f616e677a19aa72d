"""InspectionRTA: the active set invariance filter (ASIF) of the paper with the six CBFs of SPEC §6.

    u_act = argmin_u ||u - u_des||^2
            s.t.  grad h_i(x) . (A x + B u) + alpha_term_i(h_i(x)) >= 0,  i = 1..6   (continuous time)
                  -u_max <= u_j <= u_max,                                 j = x, y, z
    then u_act is clipped to the box (a no-op up to rounding: the box rows are in the QP).

Batched over states, float64, no Python loop over the batch. Exact QP (``solver="exact"``, default) by
active-set enumeration (``inspection.rta.qp``); ``solver="qpth"`` uses qpth's interior point method.

Infeasible QPs (the reference warns and passes u_des through): we flag them (``infeasible``) and return the
box control of least weighted constraint violation (``qp.solve_min_violation``). Default priority
``violation_weights`` = (100, 1, 1, 10, 10, 10): the chief collision row first, then the three axis speed
limits, then keep-in and speed-vs-distance.

Discrete-time option (``discrete_dt``): the rows above hold at the sample only, so with a long hold (the
training step, dt = 10 s) the state can leave the safe set between filter calls (measured in
tests/test_rta_closed_loop.py). With ``discrete_dt`` set, the rows are replaced by discrete-time conditions
over one zero-order-hold step of that length, x+ = Phi x + Gamma u (``discrete_rows``): each barrier must
satisfy  b(x+) >= exp(-alpha_linear dt) b(x),  the collision and keep-in barriers in a smooth form with the
same zero set, plus two rows that are exact: |p+| >= r_c (a supporting hyperplane) and |v+_j| <= v_max.
The rows are linear in u or linearized and re-solved ``discrete_iters`` times (sequential QP from
clip(u_des)). This is our addition, not the reference's (SPEC §6: the reference uses the continuous rows
whatever the period); it is off by default.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from inspection.dynamics import MASS, MEAN_MOTION, U_MAX, cw_matrices, zoh_matrices
from inspection.rta.cbf import CBFParams, barrier_values_and_gradients, check_state, constraint_rows
from inspection.rta.qp import select_candidate, solve_min_violation, solve_qp_exact, solve_qp_qpth

SOLVERS = ("exact", "qpth")
# discrete rows (see InspectionRTA.discrete_rows): 4-6 are v+_j <= w_j, 7-9 are -v+_j <= w_j
_DISCRETE_EXCLUSIVE = ((4, 7), (5, 8), (6, 9))
# infeasible fallback priority of the discrete rows: collision, distance and speeds first
_DISCRETE_WEIGHTS = (100.0, 1.0, 1.0, 100.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0)


def _compiled_select():
    """``select_candidate`` under torch.compile, falling back to eager (with a warning) if compiling fails."""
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


def _sane_rows(G: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rows ``G u <= b`` that the solvers can take at any finite state: (G, b, impossible [N, M] bool).

    At absurd states (|p| or |v| ~ 1e150 and beyond) the barrier terms overflow. A row with b = +inf holds for
    every u: it becomes 0 <= 0. A row with b = -inf or NaN, or a non-finite G, holds for no u: it becomes
    0 <= -1, which makes the QP infeasible (flagged), and it is marked ``impossible`` so the least-violation
    fallback ignores it (no control changes it). Finite rows with entries beyond 1e50 are divided by their
    size (same half-space) so no product in the solvers overflows. Rows of sane states are unchanged.
    """
    finite_G = torch.isfinite(G).all(-1)
    always = finite_G & (b == math.inf)
    impossible = ~finite_G | torch.isnan(b) | (b == -math.inf)
    blank = always | impossible
    G = torch.where(blank[..., None], torch.zeros_like(G), G)
    b = torch.where(always, torch.zeros_like(b), torch.where(impossible, -torch.ones_like(b), b))
    size = torch.maximum(G.abs().amax(-1), b.abs())
    scale = torch.where(size > _ROW_SCALE_LIMIT, size / _ROW_SCALE_LIMIT, torch.ones_like(size))
    return G / scale[..., None], b / scale, impossible


class InspectionRTA(nn.Module):
    """The ASIF filter. ``rta(state [N, 6], u_des [N, 3] N)`` -> TensorDict with batch size [N]:

    - ``action`` [N, 3] float64, N: the filtered thrust, inside [-u_max, u_max]^3.
    - ``intervened`` [N] bool: ||u_des - action|| > ``intervention_tol`` (1e-2 N).
    - ``infeasible`` [N] bool: no control satisfies all rows; ``action`` is then the least-violation control.
    - ``h`` [N, 6] float64: h1..h6 at ``state`` in SPEC order, without bias.

    Args:
        params: CBF constants (defaults: the paper's, a_max from constants).
        mean_motion: n, rad/s. mass: kg. u_max: N per axis.
        solver: one of ``SOLVERS``.
        intervention_tol: N.
        violation_weights: priority of the six rows in the infeasible fallback (larger = kept longer).
        discrete_dt: None (continuous-time rows, the reference) or the hold time in s for discrete rows.
        discrete_iters: sequential-QP iterations of the discrete option.
        compile_solver: wrap the enumeration in ``torch.compile`` (dynamic shapes): about 2x the eager
            throughput once compiled (tens of seconds the first time). Falls back to eager if compilation fails.
    """

    def __init__(
        self,
        params: CBFParams | None = None,
        mean_motion: float = MEAN_MOTION,
        mass: float = MASS,
        u_max: float = U_MAX,
        solver: str = "exact",
        intervention_tol: float = 1e-2,
        violation_weights: tuple[float, ...] = (100.0, 1.0, 1.0, 10.0, 10.0, 10.0),
        discrete_dt: float | None = None,
        discrete_iters: int = 2,
        compile_solver: bool = False,
    ):
        super().__init__()
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {list(SOLVERS)}, got {solver!r}")
        if len(violation_weights) != 6 or not all(w > 0 for w in violation_weights):
            raise ValueError(f"violation_weights must be 6 positive numbers, got {violation_weights!r}")
        if discrete_dt is not None and not discrete_dt > 0:
            raise ValueError(f"discrete_dt must be None or a positive number of seconds, got {discrete_dt!r}")
        if not (isinstance(discrete_iters, int) and discrete_iters >= 1):
            raise ValueError(f"discrete_iters must be an integer >= 1, got {discrete_iters!r}")
        if not u_max > 0:
            raise ValueError(f"u_max must be positive (N), got {u_max!r}")
        self.params = params if params is not None else CBFParams()
        self.mean_motion, self.mass, self.u_max = float(mean_motion), float(mass), float(u_max)
        self.solver = solver
        self.intervention_tol = float(intervention_tol)
        self.discrete_dt = None if discrete_dt is None else float(discrete_dt)
        self.discrete_iters = discrete_iters
        self._select = select_candidate
        if compile_solver:
            self._select = _compiled_select()
        A, B = cw_matrices(mean_motion, mass)
        self.register_buffer("A", A, persistent=False)
        self.register_buffer("B", B, persistent=False)
        self.register_buffer("violation_weights", torch.tensor(violation_weights, dtype=torch.float64), persistent=False)
        eye = torch.eye(3, dtype=torch.float64)
        self.register_buffer("box_G", torch.cat([eye, -eye]), persistent=False)  # [6, 3]
        if self.discrete_dt is not None:
            Phi, Gamma = zoh_matrices(self.discrete_dt, mean_motion, mass)
            self.register_buffer("Phi", Phi, persistent=False)
            self.register_buffer("Gamma", Gamma, persistent=False)
            lin = torch.tensor(self.params.alpha_linear, dtype=torch.float64)
            self.register_buffer("decay", torch.exp(-lin * self.discrete_dt), persistent=False)
            self.register_buffer(
                "discrete_weights", torch.tensor(_DISCRETE_WEIGHTS, dtype=torch.float64), persistent=False
            )

    def extra_repr(self) -> str:
        return f"solver={self.solver!r}, discrete_dt={self.discrete_dt}, a_max={self.params.a_max:.10f}"

    # --- rows -------------------------------------------------------------------------------------------
    def continuous_rows(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """CBF rows ``G u <= b`` (G [N, 6, 3], b [N, 6]) of SPEC §6 and h [N, 6] at ``state``."""
        return constraint_rows(state, self.A, self.B, self.params)

    def discrete_rows(self, state: torch.Tensor, u_lin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Discrete-time rows over one hold of ``discrete_dt`` s, linearized at u_lin [N, 3]: G [N, 10, 3], b [N, 10].

        With x+ = Phi x + Gamma u and decay_i = exp(-alpha_linear_i dt):
        0. collision, g1 = 2 a_max (d - r_c) + v_r |v_r| (zero set and sign of h1, but smooth: h1's square
           root has an infinite slope at d = r_c, where a linearization breaks): g1(x+) >= decay_1 g1(x);
        1. keep-in, g2 = 2 a_max (r_max - d) - v_r |v_r|, likewise;
        2. h3(x+) + bias >= decay_3 (h3(x) + bias);
        3. |p+| >= r_c + 0.1 mm through p_hat . p+(u) >= r_c + 0.1 mm with p_hat the direction of p+(u_lin): a supporting
           hyperplane of the ball, so the row implies |p+| >= r_c exactly (not only to first order);
        4-9. |v+_j| <= w_j with w_j^2 = v_max^2 + bias - decay_j (h_j(x) + bias): exact, v+ is affine in u.
        Rows 0-2 are first order in u; the sequential solve re-linearizes at each answer.
        """
        p = self.params
        N = state.shape[0]
        x_next = state @ self.Phi.T + u_lin @ self.Gamma.T

        def smooth_barriers(x):
            pos, vel = x[:, :3], x[:, 3:]
            d = torch.linalg.vector_norm(pos, dim=-1).clamp_min(1e-9)
            p_hat = pos / d[:, None]
            v_r = (pos * vel).sum(-1) / d
            dd = torch.cat([p_hat, torch.zeros_like(p_hat)], -1)  # d d / d x
            dvr = torch.cat([(vel - v_r[:, None] * p_hat) / d[:, None], p_hat], -1)  # d v_r / d x
            g1 = 2 * p.a_max * (d - p.collision_radius) + v_r * v_r.abs()
            g2 = 2 * p.a_max * (p.max_distance - d) - v_r * v_r.abs()
            dg1 = 2 * p.a_max * dd + 2 * v_r.abs()[:, None] * dvr
            return torch.stack([g1, g2], -1), torch.stack([dg1, -dg1], 1), p_hat

        g_now, _, _ = smooth_barriers(state)
        g_next, dg_next, p_hat_next = smooth_barriers(x_next)
        h_now, _ = barrier_values_and_gradients(state, p)
        h_next, dh_next = barrier_values_and_gradients(x_next, p)
        bias = state.new_tensor(p.bias)

        value_next = torch.cat([g_next, h_next[:, 2:3] + bias[2]], -1)  # [N, 3]
        target = torch.cat([g_now, h_now[:, 2:3] + bias[2]], -1) * self.decay[:3]
        slope = torch.cat([dg_next, dh_next[:, 2:3]], 1) @ self.Gamma  # [N, 3, 3]: d value / d u
        G_lin = -slope
        b_lin = value_next - (slope @ u_lin[:, :, None])[..., 0] - target

        Phi_p, Gamma_p = self.Phi[:3], self.Gamma[:3]
        G_dist = -(p_hat_next @ Gamma_p)[:, None, :]
        # 0.1 mm of margin: the env may round the action to float32 (~1e-7 m after a 10 s hold) and tests d < r_c
        b_dist = ((p_hat_next * (state @ Phi_p.T)).sum(-1) - p.collision_radius - 1e-4)[:, None]

        Phi_v, Gamma_v = self.Phi[3:], self.Gamma[3:]
        w = torch.sqrt((p.v_max**2 + bias[3:] - self.decay[3:] * (h_now[:, 3:] + bias[3:])).clamp_min(0.0))
        v_free = state @ Phi_v.T  # [N, 3]
        G_vel = torch.cat([Gamma_v.expand(N, 3, 3), -Gamma_v.expand(N, 3, 3)], 1)
        b_vel = torch.cat([w - v_free, w + v_free], 1)
        return torch.cat([G_lin, G_dist, G_vel], 1), torch.cat([b_lin, b_dist, b_vel], 1)

    def _bounds_from_axis_rows(self, G: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Fold the continuous-time axis-speed rows (h4..h6: (2 v_j / m) u_j <= b_j) into the box.

        Each of these rows involves u_j alone, so with the box it is a bound lo_j <= u_j <= hi_j; the QP then
        has 3 general rows instead of 6 (same feasible set, same optimum, 72 candidates instead of 299).
        Ratios are clamped to +-2 u_max: a bound past the box is either inactive or (below -u_max) makes the
        axis infeasible, and stays finite.
        """
        coef = torch.diagonal(G[:, 3:6, :], dim1=1, dim2=2)  # [N, 3]
        rhs = b[:, 3:6]
        safe = torch.where(coef != 0, coef, torch.ones_like(coef))
        ratio = (rhs / safe).clamp(-2 * self.u_max, 2 * self.u_max)
        u_max = torch.full_like(rhs, self.u_max)
        upper = torch.where(coef > 0, torch.minimum(ratio, u_max), u_max)
        lower = torch.where(coef < 0, torch.maximum(ratio, -u_max), -u_max)
        # a zero row with a negative right-hand side can never hold: empty the axis
        dead = (coef == 0) & (rhs < 0)
        upper = torch.where(dead, -u_max, upper)
        lower = torch.where(dead, u_max, lower)
        return lower, upper

    def _solve(
        self, G: torch.Tensor, b: torch.Tensor, u_des: torch.Tensor, continuous: bool
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """u [N, 3] and infeasible [N] for the CBF rows G [N, M, 3], b [N, M] plus the box; u_des in the box."""
        G, b, impossible = _sane_rows(G, b)
        if self.solver == "exact":
            if continuous:
                lower, upper = self._bounds_from_axis_rows(G, b)
                # h1's row is -p_hat/m, h2's is +p_hat/m: never active together
                u, feasible, _ = solve_qp_exact(G[:, :3], b[:, :3], u_des, lower, upper, ((0, 1),), self._select)
            else:
                box = u_des.new_full(u_des.shape, self.u_max)
                u, feasible, _ = solve_qp_exact(G, b, u_des, -box, box, _DISCRETE_EXCLUSIVE, self._select)
        else:
            N = G.shape[0]
            Gf = torch.cat([G, self.box_G.expand(N, 6, 3)], 1)
            bf = torch.cat([b, b.new_full((N, 6), self.u_max)], 1)
            u, feasible = solve_qp_qpth(Gf, bf, u_des)
        infeasible = ~feasible
        if infeasible.any():
            idx = infeasible.nonzero()[:, 0]
            weights = self.violation_weights if continuous else self.discrete_weights
            # a row no control can change (non-finite at this state) takes no part in the least violation
            b_fb = torch.where(impossible, torch.zeros_like(b), b)
            u_fb = solve_min_violation(G[idx], b_fb[idx], u_des[idx], weights, self.u_max)
            u = u.index_put((idx,), u_fb)
        # last line of defence: an answer that is not a number is no answer; flag it and coast
        lost = ~torch.isfinite(u).all(-1)
        if bool(lost.any()):
            u = torch.where(lost[:, None], torch.zeros_like(u), u)
            infeasible = infeasible | lost
        return u, infeasible

    def forward(self, state: torch.Tensor, u_des: torch.Tensor) -> TensorDict:
        """Filter ``u_des`` [N, 3] (N, float64) at ``state`` [N, 6] (m, m/s, float64); see the class doc.

        float64 numpy arrays are taken as tensors (the reference works in numpy); other dtypes are errors.
        """
        state = torch.from_numpy(state) if isinstance(state, np.ndarray) else state
        u_des = torch.from_numpy(u_des) if isinstance(u_des, np.ndarray) else u_des
        check_state(state)
        if not isinstance(u_des, torch.Tensor):
            raise ValueError(f"u_des must be a torch.Tensor of shape [N, 3], got {type(u_des).__name__}")
        if u_des.dim() != 2 or u_des.shape[-1] != 3 or u_des.shape[0] != state.shape[0]:
            raise ValueError(
                f"u_des must have shape [N, 3] with N = {state.shape[0]} (the state's), got {list(u_des.shape)}"
            )
        if u_des.dtype != torch.float64:
            raise ValueError(f"u_des must be float64 (the filter runs in float64), got {u_des.dtype}")
        if not torch.isfinite(u_des).all():
            bad = (~torch.isfinite(u_des)).any(-1).nonzero().flatten()[:5].tolist()
            raise ValueError(f"u_des must be finite; rows {bad} hold NaN or inf")
        if state.device != self.A.device:
            raise ValueError(f"state is on {state.device}, the filter on {self.A.device}: move one of them")

        if state.shape[0] <= FILTER_CHUNK:
            return self._filter(state, u_des)
        # in chunks: every stage's temporaries then stay bounded whatever N (10^6 states take < 2 GB)
        parts = [self._filter(s, u) for s, u in zip(state.split(FILTER_CHUNK), u_des.split(FILTER_CHUNK))]
        return torch.cat(parts)

    def _filter(self, state: torch.Tensor, u_des: torch.Tensor) -> TensorDict:
        # The actuator saturates each axis at u_max: the filter protects the command that can be applied, so
        # an out-of-box u_des is first clipped to the box (SPEC: actions are clipped before use) and the QP
        # projects the clipped command. This also keeps every term of the QP the size of the box.
        u_box = u_des.clamp(-self.u_max, self.u_max)
        G, b, h = self.continuous_rows(state)
        if self.discrete_dt is None:
            u, infeasible = self._solve(G, b, u_box, continuous=True)
        else:
            u = u_box
            for _ in range(self.discrete_iters):
                # linearize at the current answer; the detach keeps autograd to the last solve's active set
                Gd, bd = self.discrete_rows(state, u.detach().clamp(-self.u_max, self.u_max))
                u, infeasible = self._solve(Gd, bd, u_box, continuous=False)
        action = u.clamp(-self.u_max, self.u_max)
        intervened = torch.linalg.vector_norm(u_des - action, dim=-1) > self.intervention_tol
        return TensorDict(
            {"action": action, "intervened": intervened, "infeasible": infeasible, "h": h},
            batch_size=[state.shape[0]],
        )

    @torch.no_grad()
    def filtered_step(
        self, state: torch.Tensor, u_des: torch.Tensor, dt: float, substeps: int = 1
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Propagate ``state`` [N, 6] over ``dt`` s holding the desired thrust ``u_des`` [N, 3] and re-running
        the filter every dt/substeps s (exact ZOH between calls). The sub-stepping fix for long holds, for a
        simulator that can apply a thrust that changes inside a step.

        Returns the next state [N, 6] and, over the substeps, ``thrust`` [N, 3] (mean applied thrust, N),
        ``delta_v`` [N] (m/s), ``intervened`` [N] (any), ``infeasible`` [N] (any).
        """
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        h = dt / substeps
        Phi, Gamma = zoh_matrices(h, self.mean_motion, self.mass, state.dtype, state.device)
        thrust = torch.zeros_like(u_des)
        dv = state.new_zeros(state.shape[0])
        intervened = torch.zeros(state.shape[0], dtype=torch.bool, device=state.device)
        infeasible = torch.zeros_like(intervened)
        for _ in range(substeps):
            out = self(state, u_des)
            u = out["action"]
            state = state @ Phi.T + u @ Gamma.T
            thrust += u / substeps
            dv += u.abs().sum(-1) / self.mass * h
            intervened |= out["intervened"]
            infeasible |= out["infeasible"]
        return state, {"thrust": thrust, "delta_v": dv, "intervened": intervened, "infeasible": infeasible}
