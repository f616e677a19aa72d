"""TeamRTA: the run-time-assurance filter of a team of M deputies (1 <= M <= 8) around one chief.

Modes ``decentralized`` and ``centralized``; batched over N teams, float64, differentiable wrt u_des; with M = 1
both modes are ``InspectionRTA`` bit for bit. Why: docs/teams.md#the-team-filter.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import torch
from tensordict import TensorDict
from torch import nn

from inspection.dynamics import MASS, MEAN_MOTION, U_MAX, cw_matrices
from inspection.rta.cbf import COLLISION_RADIUS, CBFParams, DeputyCollision, constraint_rows
from inspection.rta.filter import InspectionRTA, sane_rows, zero_if_not_finite
from inspection.constants import MAX_DEPUTIES, check_choice
from inspection.rta.robust import worst_case_state
from inspection.rta.least_violation import solve_min_violation_active_set
from inspection.rta.qp import feasibility_tolerance, solve_qp_active_set

MODES = ("decentralized", "centralized")
SETTINGS = ("off", *MODES)  # a team filter setting: off, or one of the modes
PAIR_WEIGHT = 100.0  # least-violation priority of a pair row: that of the chief collision
TEAM_CHUNK = 4096  # teams per pass of the centralized solver
JOINT_NEWTON_STEPS = 6  # past these the joint least violation's QP in (u, s), also certified, costs less


def pair_constraint(other: int = 0, collision_radius: float = COLLISION_RADIUS, a_max: float | None = None,
                    weight: float = PAIR_WEIGHT) -> DeputyCollision:
    """The pair barrier's constraint entry for teammate slot ``other``: alpha(s) = 0.01 s + 0.001 s^3, bias 0."""
    return DeputyCollision(
        name=f"deputy_collision_{other}", alpha_linear=0.01, alpha_cubic=0.001, bias=0.0, weight=weight,
        collision_radius=collision_radius, a_max=CBFParams().a_max if a_max is None else a_max, other=other,
    )


@functools.lru_cache(maxsize=32)
def teammates(num_deputies: int, device=None) -> torch.Tensor:
    """[M, M - 1] long: row i the teammates j != i of deputy i, in increasing order (cached per M)."""
    table = torch.arange(num_deputies, device=device).expand(num_deputies, num_deputies)
    return table[_apart(num_deputies, device)].reshape(num_deputies, num_deputies - 1)


@functools.lru_cache(maxsize=32)
def _apart(num_deputies: int, device=None) -> torch.Tensor:
    """[M, M] bool: True off the diagonal (row-major: each row i's ``teammates``)."""
    return ~torch.eye(num_deputies, dtype=torch.bool, device=device)


def pair_barrier(states: torch.Tensor, pair: DeputyCollision | None = None,
                 gradient: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
    """h_ij [..., M, M] and g_ij = dh_ij/dΔx_ij [..., M, M, 6] (Δx_ij = x_i - x_j) at states [..., M, 6]
    (m, m/s); diagonal h = +inf, g = 0. ``gradient=False``: g is None, h the same floats."""
    pair = pair_constraint() if pair is None else pair
    M = states.shape[-2]
    first, second = torch.triu_indices(M, M, 1, device=states.device)
    rel = states[..., first, :] - states[..., second, :]  # [..., P, 6]: each pair once, i < j
    h_p, g_p = pair.value_and_gradient(rel.reshape(-1, 6)) if gradient else (pair.value(rel.reshape(-1, 6)), None)
    h = states.new_full((*states.shape[:-1], M), float("inf"))
    h[..., first, second] = h[..., second, first] = h_p.reshape(rel.shape[:-1])
    if g_p is None:
        return h, None
    g = states.new_zeros((*states.shape[:-1], M, 6))
    g[..., first, second, :] = g_p.reshape(rel.shape)
    g[..., second, first, :] = -g_p.reshape(rel.shape)
    return h, g


class TeamRTA(nn.Module):
    """The team filter. ``rta(states [N, M, 6], u_des [N, M, 3] N)`` -> TensorDict with batch size [N]:

    - ``action`` [N, M, 3] float64 N, in the box.
    - ``intervened`` [N, M] bool: ||u_des,i - action_i|| > ``intervention_tol``.
    - ``infeasible`` [N] bool: a deputy's QP (decentralized) or the joint QP (centralized) has no point; ``action`` is
      then the least-violation control.
    - ``h`` [N, M, 6] float64: each deputy's six CBFs, no bias.
    - ``h_pair`` [N, M, M] float64: h_ij, symmetric, +inf on the diagonal.

    ``mode``: one of ``MODES``; ``pair_radius``: R, m; ``max_iterations``: the centralized active-set cap;
    ``discrete_dt``: None or the hold in s; the rest as ``InspectionRTA``'s (``params``' a_max also the pair's).
    """

    def __init__(self, mode: str = "decentralized", params: CBFParams | None = None, mean_motion: float = MEAN_MOTION,
                 mass: float = MASS, u_max: float = U_MAX, intervention_tol: float = 1e-2,
                 violation_weights: tuple[float, ...] | None = None, pair_radius: float = COLLISION_RADIUS,
                 pair_weight: float = PAIR_WEIGHT, max_iterations: int | None = None,
                 discrete_dt: float | None = None, discrete_iters: int = 2):
        super().__init__()
        check_choice("mode", mode, MODES)
        if not pair_radius > 0:
            raise ValueError(f"pair_radius must be positive (m), got {pair_radius!r}")
        if not pair_weight > 0:
            raise ValueError(f"pair_weight must be positive, got {pair_weight!r}")
        if max_iterations is not None and not (isinstance(max_iterations, int) and max_iterations >= 1):
            raise ValueError(f"max_iterations must be None or an integer >= 1, got {max_iterations!r}")
        self.mode = mode
        self.params = params if params is not None else CBFParams()
        self.u_max = float(u_max)
        self.intervention_tol = float(intervention_tol)
        self.max_iterations = max_iterations
        self.pair = pair_constraint(0, pair_radius, self.params.a_max, pair_weight)
        options = dict(params=self.params, mean_motion=mean_motion, mass=mass, u_max=u_max,
                       intervention_tol=intervention_tol, violation_weights=violation_weights)
        six = InspectionRTA(**options).cbfs
        if violation_weights is not None:  # the pair entries keep their own weight
            options["violation_weights"] = None
        # filters[0]: a deputy's own filter, its six CBFs; the team adds its pair rows (``pair_rows``)
        self.filters = nn.ModuleList([InspectionRTA(**options, constraints=six)])
        # the pair barrier on a relative state given as the state itself (the teammate drifts: A x_i - A x_j)
        self.relative_pair = dataclasses.replace(self.pair, other=None)
        A, B = cw_matrices(mean_motion, mass)
        self.register_buffer("A", A, persistent=False)
        self.register_buffer("B", B, persistent=False)
        # discrete time: each deputy's six rows are InspectionRTA's discrete rows, the pair rows ours (docs/teams.md)
        self.discrete = None if discrete_dt is None else InspectionRTA(
            **options, constraints=six, discrete_dt=discrete_dt, discrete_iters=discrete_iters)
        self.discrete_dt = None if discrete_dt is None else self.discrete.discrete_dt
        if self.discrete is not None:
            self.pair_decay = math.exp(-self.pair.alpha_linear * self.discrete_dt)

    def extra_repr(self) -> str:
        return (f"mode={self.mode!r}, pair_radius={self.pair.collision_radius}, u_max={self.u_max}, "
                f"discrete_dt={self.discrete_dt}")

    # --- input ------------------------------------------------------------------------------------------
    def _check(self, states, u_des) -> None:
        if not isinstance(states, torch.Tensor) or states.dim() != 3 or states.shape[-1] != 6:
            shape = list(states.shape) if isinstance(states, torch.Tensor) else type(states).__name__
            raise ValueError(f"states must be a tensor of shape [N, M, 6] (x, y, z, vx, vy, vz per deputy), got {shape}")
        N, M, _ = states.shape
        if not 1 <= M <= MAX_DEPUTIES:
            raise ValueError(f"a team has 1 to {MAX_DEPUTIES} deputies (states [N, M, 6]), got M = {M}")
        if not isinstance(u_des, torch.Tensor) or u_des.shape != (N, M, 3):
            shape = list(u_des.shape) if isinstance(u_des, torch.Tensor) else type(u_des).__name__
            raise ValueError(f"u_des must be a tensor of shape [N, M, 3] = {[N, M, 3]} (the states'), got {shape}")
        for name, value in (("states", states), ("u_des", u_des)):
            if value.dtype != torch.float64:
                raise ValueError(f"{name} must be float64 (the filter runs in float64), got {value.dtype}")
            if not torch.isfinite(value).all():
                bad = (~torch.isfinite(value)).flatten(1).any(-1).nonzero().flatten()[:5].tolist()
                raise ValueError(f"{name} must be finite; teams {bad} hold NaN or inf")
        if states.device != self.A.device or u_des.device != self.A.device:
            raise ValueError(f"states and u_des must be on the filter's device {self.A.device}, got "
                             f"{states.device} and {u_des.device}")

    def _check_margins(self, margins, shape) -> None:
        N, M, _ = shape
        if not isinstance(margins, torch.Tensor) or margins.shape != (N, M, 2):
            got = list(margins.shape) if isinstance(margins, torch.Tensor) else type(margins).__name__
            raise ValueError(f"margins must be a tensor of shape [N, M, 2] = {[N, M, 2]} (position m, velocity m/s "
                             f"per deputy), got {got}")
        if margins.dtype != torch.float64 or margins.device != self.A.device:
            raise ValueError(f"margins must be float64 on the filter's device {self.A.device}, got {margins.dtype} "
                             f"on {margins.device}")
        if not bool(torch.isfinite(margins).all()) or bool((margins < 0).any()):
            bad = (~torch.isfinite(margins) | (margins < 0)).flatten(1).any(-1).nonzero().flatten()[:5].tolist()
            raise ValueError(f"margins must be finite and >= 0 (m, m/s); teams {bad} are not")

    def protected_states(self, states: torch.Tensor, margins: torch.Tensor | None = None):
        """``(own [N, M, 6], others [N, M, M - 1, 6] or None at M = 1)``: the states the rows are
        built at (``others[:, i, k]``: deputy i's k-th of ``teammates``); with margins δ [N, M, 2] the worst cases, a
        pair's as the teammate own_i − Δx'_ij (docs/teams.md#robust-margin-an-estimate-of-the-state)."""
        N, M, _ = states.shape
        slots = teammates(M, states.device)
        if margins is None or not bool((margins != 0).any()):
            return states, (None if M == 1 else states[:, slots])
        own = worst_case_state(states.reshape(-1, 6), margins[..., 0].reshape(-1),
                               margins[..., 1].reshape(-1)).reshape(N, M, 6)
        if M == 1:
            return own, None
        rel = states[:, :, None] - states[:, slots]  # [N, M, M - 1, 6]
        pair = margins[:, :, None] + margins[:, slots]  # δ_i + δ_j
        rel = worst_case_state(rel.reshape(-1, 6), pair[..., 0].reshape(-1), pair[..., 1].reshape(-1))
        return own, own[:, :, None] - rel.reshape(N, M, M - 1, 6)

    def forward(self, states: torch.Tensor, u_des: torch.Tensor, margins: torch.Tensor | None = None) -> TensorDict:
        """Filter ``u_des`` [N, M, 3] N at ``states`` [N, M, 6] m, m/s (float64; class doc);
        ``margins`` [N, M, 2] m, m/s >= 0 (optional): error bounds of the states read."""
        self._check(states, u_des)
        if margins is not None:
            self._check_margins(margins, states.shape)
        N, M, _ = states.shape
        own, others = self.protected_states(states, margins)
        # the actuator saturates: protect the command that can be applied (as InspectionRTA._filter)
        u_box = u_des.clamp(-self.u_max, self.u_max)
        h_pair = None
        if self.discrete is not None and (self.mode == "decentralized" or M == 1):
            action, infeasible, h = self._decentralized_discrete(own, others, u_box)
        elif self.mode == "decentralized" or M == 1:
            action, infeasible, h, h_rows = self._decentralized(own, others, u_box)
            if h_rows is not None and own is states:  # the rows' h_ij are those of the state read (no margin)
                h_pair = states.new_full((N, M, M), math.inf).masked_scatter_(_apart(M, states.device), h_rows)
        else:
            solve = self._centralized if self.discrete is None else self._centralized_discrete
            parts = [solve(s, o, u) for s, o, u in zip(own.split(TEAM_CHUNK), others.split(TEAM_CHUNK),
                                                       u_box.split(TEAM_CHUNK))]
            action, infeasible, h = (torch.cat(t) for t in zip(*parts))
        action = action.clamp(-self.u_max, self.u_max)
        return TensorDict(
            {
                "action": action,
                "intervened": torch.linalg.vector_norm(u_des - action, dim=-1) > self.intervention_tol,
                "infeasible": infeasible,
                "h": h,
                "h_pair": pair_barrier(states, self.pair, gradient=False)[0] if h_pair is None else h_pair,
            },
            batch_size=[N],
        )

    # --- the two modes ----------------------------------------------------------------------------------
    def _decentralized(self, states: torch.Tensor, others: torch.Tensor | None, u_box: torch.Tensor):
        """(action [N, M, 3], infeasible [N], h [N, M, 6], the pair rows' h_ij [N, M, M - 1] or
        None at M = 1): the N M single-deputy QPs, teammates drifting, in one batch of the single filter's solver."""
        N, M, _ = states.shape
        single = self.filters[0]
        if M == 1:
            out = single(states.reshape(N, 6), u_box.reshape(N, 3))
            return out["action"].reshape(N, 1, 3), out["infeasible"], out["h"].reshape(N, 1, 6), None
        G6, b6, h = single.continuous_rows(states.reshape(N * M, 6))
        G_pair, b_pair, h_pair = self.pair_rows(states, others)  # [N, M, M - 1, 3], [N, M, M - 1] twice
        weights = torch.cat([single.violation_weights, single.violation_weights.new_full((M - 1,), self.pair.weight)])
        u, infeasible, _ = single.solve(torch.cat([G6, G_pair.reshape(N * M, M - 1, 3)], 1),
                                     torch.cat([b6, b_pair.reshape(N * M, M - 1)], 1),
                                     u_box.reshape(N * M, 3), continuous=True, weights=weights)
        return (u.clamp(-self.u_max, self.u_max).reshape(N, M, 3), infeasible.reshape(N, M).any(-1),
                h.reshape(N, M, 6), h_pair)

    def pair_rows(self, states: torch.Tensor, others: torch.Tensor):
        """Each deputy's continuous-time pair rows ``G u_i <= b`` (teammates drifting) at ``states``
        [N, M, 6] and ``others`` [N, M, M - 1, 6] (``protected_states``): G [N, M, M - 1, 3], b and h [N, M, M - 1]."""
        N, M, _ = states.shape
        rel = (states[:, :, None] - others).reshape(-1, 6)
        G, b, h = constraint_rows(rel, self.A, self.B, (self.relative_pair,))
        return G.reshape(N, M, M - 1, 3), b.reshape(N, M, M - 1), h.reshape(N, M, M - 1)

    def _pair_rows(self, states: torch.Tensor, others: torch.Tensor):
        """The joint pair rows, each pair {i < j} once: C [N, P, 3M], d [N, P], ``impossible`` [N, P]
        (``sane_rows``)."""
        N, M, _ = states.shape
        first, _, rel, on = _pairs(states, others)
        P = first.numel()
        # deputy ``first``'s row with ``second`` drifting: G = -g B on u_first
        G, d, _ = constraint_rows(rel.reshape(N * P, 6), self.A, self.B, (self.relative_pair,))
        G, d, impossible = sane_rows(G.reshape(N, P, 3), d.reshape(N, P))
        on = on[None, :, :, None]  # [1, P, M, 1]
        return (on * G[:, :, None, :]).reshape(N, P, 3 * M), d, impossible

    def _centralized(self, states: torch.Tensor, others: torch.Tensor, u_box: torch.Tensor):
        """(action [N, M, 3], infeasible [N], h [N, M, 6]) of the joint QP
        (docs/teams.md#the-solver-of-the-centralized-mode)."""
        N, M, _ = states.shape
        single = self.filters[0]
        G6, b6, h = single.continuous_rows(states.reshape(N * M, 6))
        u, infeasible = self._joint(states, others, u_box, single, G6, b6, *self._pair_rows(states, others),
                                    continuous=True)
        return u, infeasible, h.reshape(N, M, 6)

    def _joint(self, states, others, u_box, single: InspectionRTA, G6, b6, C_pair, d_pair, impossible_pair,
               continuous: bool):
        """(action [N, M, 3], infeasible [N]) of the joint QP: each deputy's rows G6 [N M, k, 3] <= b6
        (``single``'s, continuous or discrete), the pair rows C_pair [N, P, 3M] <= d_pair, the box."""
        N, M, _ = states.shape
        n = 3 * M
        target = u_box.reshape(N * M, 3)
        G6, b6, impossible6 = sane_rows(G6, b6)
        if continuous:  # the axis speeds fold into bounds (InspectionRTA's layout)
            bounds = single.bounds_from_axis_rows(G6, b6)
            lower, upper = (t.reshape(N, n) for t in bounds)
            general, weights6 = single.general_rows, single.violation_weights
        else:  # discrete rows are all general (a velocity after the hold moves with two axes' thrust)
            bounds, upper = None, u_box.new_full((N, n), self.u_max)
            lower = -upper
            general, weights6 = list(range(G6.shape[1])), single.discrete_weights
        # stage 1: the M single QPs (the joint QP without its pair rows)
        u, deputy_infeasible, active = single.solve(G6, b6, target, continuous=continuous, bounds=bounds)
        u = u.reshape(N, n)
        infeasible = deputy_infeasible.reshape(N, M).any(-1)
        tol = feasibility_tolerance(C_pair, d_pair, lower, upper)
        pairs_hold = ((C_pair @ u.detach()[:, :, None])[..., 0] - d_pair <= tol).all(-1)
        # stage 2: the joint QP where a pair row binds
        joint = (~infeasible & ~pairs_hold).nonzero()[:, 0]
        failed = infeasible.clone()
        k = G6.shape[1]
        if joint.numel():
            C_own = _block_diagonal(G6[:, general].reshape(N, M, len(general), 3))  # [N, M k, 3M]
            C = torch.cat([C_own, C_pair], 1)[joint]
            d = torch.cat([b6[:, general].reshape(N, -1), d_pair], 1)[joint]
            # started from the team split's working sets (its multipliers are >= 0: each single QP's optimum), so
            # only the pair rows remain to add; where that start certifies nothing, from the clip
            start = _joint_working_set(active, target, lower.reshape(-1, 3), upper.reshape(-1, 3), M, len(general),
                                       C_pair.shape[1])[joint]
            for working in (start, None):
                u_joint, certified, empty, _ = solve_qp_active_set(
                    C, d, u_box.reshape(N, n)[joint], lower[joint], upper[joint], self.max_iterations, working
                )
                u = u.index_put((joint[certified],), u_joint[certified])
                # a Farkas certificate holds from any start (its working rows are tight): no second try
                failed = failed.index_put((joint[empty],), torch.ones_like(joint[empty], dtype=torch.bool))
                retry = ~certified & ~empty
                joint, C, d, start = joint[retry], C[retry], d[retry], start[retry]
            failed = failed.index_put((joint,), torch.ones_like(joint, dtype=torch.bool))
        # stage 3: the joint least-violation control where the joint QP is infeasible or not certified
        lost = failed.nonzero()[:, 0]
        if lost.numel():
            C_all = torch.cat([_block_diagonal(G6.reshape(N, M, k, 3)), C_pair], 1)[lost]
            # a row no control changes (non-finite at this state) takes no part in the least violation
            b_all = torch.where(torch.cat([impossible6.reshape(N, -1), impossible_pair], 1), 0.0,
                                torch.cat([b6.reshape(N, -1), d_pair], 1))[lost]
            weights = torch.cat([weights6.repeat(M), torch.full_like(d_pair[0], self.pair.weight)])
            u_fb, certified = solve_min_violation_active_set(C_all, b_all, u_box.reshape(N, n)[lost], weights, self.u_max,
                                                            max_newton=JOINT_NEWTON_STEPS)
            u = u.index_put((lost,), u_fb)
            if not bool(certified.all()):
                rest = lost[~certified]
                fallback = self._decentralized if continuous else self._decentralized_discrete
                u = u.index_put((rest,), fallback(states[rest], others[rest], u_box[rest])[0].reshape(-1, n))
        u, failed = zero_if_not_finite(u, failed)
        return u.reshape(N, M, 3), failed

    # --- discrete time ----------------------------------------------------------------------------------
    def _pair_step(self, rel: torch.Tensor, w_lin: torch.Tensor | None):
        """The two discrete rows ``coef . w <= rhs`` (coef [..., 2, 3], rhs [..., 2]) of pairs
        rel = x_i - x_j [..., 6] over one hold, on w = u_i - u_j linearized at w_lin [..., 3] (None: w = 0): the smooth
        barrier, then the hyperplane along Δp+(w_lin) (Δp where that is 0)."""
        Phi, Gamma = self.discrete.Phi, self.discrete.Gamma  # the ZOH of the hold, the discrete filter's
        free = rel @ Phi.T
        lin = free if w_lin is None else free + w_lin @ Gamma.T
        shape = rel.shape[:-1]
        g_now, _ = self.pair.smooth_value_and_gradient(rel.reshape(-1, 6))
        g_lin, dg_lin = self.pair.smooth_value_and_gradient(lin.reshape(-1, 6))
        g_now, g_lin, dg_lin = g_now.reshape(shape), g_lin.reshape(shape), dg_lin.reshape(*shape, 6)
        slope = dg_lin @ Gamma  # [..., 3]: d g(rel+) / d w
        offset = 0.0 if w_lin is None else (slope * w_lin).sum(-1)
        smooth_rhs = g_lin - offset - self.pair_decay * g_now
        p_lin = lin[..., :3]
        length = torch.linalg.vector_norm(p_lin, dim=-1, keepdim=True)
        p_now = rel[..., :3]
        p_hat = torch.where(length > 1e-9, p_lin / length.clamp_min(1e-9),
                            p_now / torch.linalg.vector_norm(p_now, dim=-1, keepdim=True).clamp_min(1e-9))
        # 0.1 mm of margin, as InspectionRTA's chief row: the env may round the action to float32
        plane_rhs = (p_hat * free[..., :3]).sum(-1) - self.pair.collision_radius - 1e-4
        coef = torch.stack([-slope, -(p_hat @ Gamma[:3])], -2)
        return coef, torch.stack([smooth_rhs, plane_rhs], -1)

    def _decentralized_discrete(self, states: torch.Tensor, others: torch.Tensor | None, u_box: torch.Tensor):
        """(action [N, M, 3], infeasible [N], h [N, M, 6]): each deputy's QP of its six
        discrete rows and, per teammate, two pair rows with half the pair's slack."""
        N, M, _ = states.shape
        f = self.discrete
        x, target = states.reshape(N * M, 6), u_box.reshape(N * M, 3)
        if M > 1:
            rel = states[:, :, None] - others  # [N, M, M - 1, 6]
            coef, rhs = self._pair_step(rel, None)  # linearized at the free drift: antisymmetric in (i, j)
            G_pair, b_pair = coef.reshape(N * M, 2 * (M - 1), 3), (0.5 * rhs).reshape(N * M, 2 * (M - 1))
        else:
            G_pair, b_pair = x.new_zeros(N * M, 0, 3), x.new_zeros(N * M, 0)
        weights = torch.cat([f.discrete_weights, f.discrete_weights.new_full((2 * (M - 1),), self.pair.weight)])
        u = target
        for _ in range(f.discrete_iters):
            G6, b6 = f.discrete_rows(x, u.detach().clamp(-self.u_max, self.u_max))
            if M == 1:  # InspectionRTA's discrete solve itself
                u, infeasible, _ = f.solve(G6, b6, target, continuous=False)
            else:
                u, infeasible = self._solve_rows(torch.cat([G6, G_pair], 1), torch.cat([b6, b_pair], 1), target, weights)
        h = f.continuous_rows(x)[2]
        return u.reshape(N, M, 3), infeasible.reshape(N, M).any(-1), h.reshape(N, M, 6)

    def _solve_rows(self, G: torch.Tensor, b: torch.Tensor, target: torch.Tensor, weights: torch.Tensor):
        """(u [K, 3], infeasible [K]): min ||u - target||^2 s.t. G u <= b and the box, by the dual
        active-set method; uncertified (flagged): the least-violation control, else the own discrete rows' answer."""
        G, b, impossible = sane_rows(G, b)
        box = target.new_full(target.shape, self.u_max)
        u, certified, _, _ = solve_qp_active_set(G, b, target, -box, box, self.max_iterations)
        failed = ~certified
        if bool(failed.any()):
            idx = failed.nonzero()[:, 0]
            # a row no control changes (non-finite at this state) takes no part in the least violation
            b_fb = torch.where(impossible, torch.zeros_like(b), b)
            u_fb, ok = solve_min_violation_active_set(G[idx], b_fb[idx], target[idx], weights, self.u_max)
            if not bool(ok.all()):
                own = self.discrete.discrete_weights.numel()
                rest = idx[~ok]
                u_own, _, _ = self.discrete.solve(G[rest, :own], b[rest, :own], target[rest], continuous=False)
                u_fb = u_fb.index_put(((~ok).nonzero()[:, 0],), u_own)
            u = u.index_put((idx,), u_fb)
        return zero_if_not_finite(u, failed)

    def _centralized_discrete(self, states: torch.Tensor, others: torch.Tensor, u_box: torch.Tensor):
        """(action [N, M, 3], infeasible [N], h [N, M, 6]): the sequential joint QP of the
        discrete rows (docs/teams.md#discrete-time-the-10-s-training-step)."""
        N, M, _ = states.shape
        f = self.discrete
        x = states.reshape(N * M, 6)
        first, second, rel, on = _pairs(states, others)
        on = on[None, :, None, :, None]  # [1, P, 1, M, 1]
        u, infeasible = u_box, None
        for k in range(f.discrete_iters):
            u_lin = u.detach().clamp(-self.u_max, self.u_max)
            G6, b6 = f.discrete_rows(x, u_lin.reshape(N * M, 3))
            w_lin = None if k == 0 else u_lin[:, first] - u_lin[:, second]
            coef, rhs = self._pair_step(rel, w_lin)  # [N, P, 2, 3], [N, P, 2]
            C_pair = (on * coef[:, :, :, None, :]).reshape(N, 2 * first.numel(), 3 * M)
            C_pair, d_pair, impossible_pair = sane_rows(C_pair, rhs.reshape(N, 2 * first.numel()))
            u_new, infeasible_new = self._joint(states, others, u_box, f, G6, b6, C_pair, d_pair, impossible_pair,
                                                continuous=False)
            if infeasible is None:
                u, infeasible = u_new, infeasible_new
            else:
                keep = infeasible_new & ~infeasible
                u = torch.where(keep[:, None, None], u, u_new)
                infeasible = infeasible & infeasible_new
        return u, infeasible, f.continuous_rows(x)[2].reshape(N, M, 6)


def _pairs(states: torch.Tensor, others: torch.Tensor):
    """Each pair i < j of the team once, P = M (M - 1) / 2: (first, second [P] long: i, j; rel [N, P, 6] = x_i − x_j,
    x_j as deputy i reads it (``others[:, i, j - 1]``, states [N, M, 6], others [N, M, M - 1, 6]); on [P, M]: +1 on
    u_i, −1 on u_j)."""
    M = states.shape[1]
    first, second = torch.triu_indices(M, M, 1, device=states.device)
    eye = torch.eye(M, dtype=states.dtype, device=states.device)
    return first, second, states[:, first] - others[:, first, second - 1], eye[first] - eye[second]


def _block_diagonal(G: torch.Tensor) -> torch.Tensor:
    """Rows of each deputy on its own controls: G [N, M, k, 3] -> [N, M k, 3 M]."""
    N, M, k, _ = G.shape
    eye = torch.eye(M, dtype=G.dtype, device=G.device)
    return (eye[None, :, None, :, None] * G[:, :, :, None, :]).reshape(N, M * k, 3 * M)


def _joint_working_set(active: torch.Tensor, target: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, M: int,
                       general: int, pairs: int) -> torch.Tensor:
    """The team split's working set in the joint rows: [N, 3M] long ids of ``qp.stack_rows`` (M
    ``general`` own rows, ``pairs`` pair rows, upper, lower bounds) from each deputy's ``active`` [N M, 3]
    (``InspectionRTA.solve``'s; all -1 at the clip: the bounds held read off ``target``, ``lower``, ``upper``)."""
    K, n = M * general + pairs, 3 * M
    first = 3 * torch.arange(M, device=active.device).repeat(active.shape[0] // M)[:, None]  # [N M, 1]: 3 i
    row = torch.where(active < general, first // 3 * general + active,
                      torch.where(active < general + 3, K + first + active - general, K + n + first + active - general - 3))
    row = torch.where(active < 0, -1, row)
    axis = first + torch.arange(3, device=active.device)
    held = torch.where(target > upper, K + axis, torch.where(target < lower, K + n + axis, -1))
    return torch.where((active < 0).all(-1, keepdim=True), held, row).reshape(-1, n)

