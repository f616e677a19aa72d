"""SixDofRTA: the filter of a 6-DOF deputy, two exact QPs (docs/filter.md, "Six degrees of freedom").

The body thrust takes §6's six rows through R(q) (``rta.attitude.thrust_rows``), the torque the rate rows and the
Sun keep-out (``rta.attitude.torque_rows``); no row reads both, so each is its own QP, min ‖u − clip(u_des)‖² over
its box, solved by ``solve_qp_exact`` with ``InspectionRTA``'s rules (``sane_rows``, the least-violation
``fall_back``). ``filtered_hold`` flies an agent's held action for dt s, re-filtering every ``filter_dt`` s.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from tensordict import TensorDict
from torch import nn

from inspection import attitude, dynamics
from inspection.rta.attitude import SUN_MARGIN, AttitudeParams, thrust_rows, torque_rows
from inspection.rta.cbf import COLLISION_RADIUS, CBFParams, check_tensor
from inspection.rta.filter import InspectionRTA, axis_bounds, fall_back, sane_rows
from inspection.rta.qp import solve_qp_exact

FILTER_DT = 0.5  # s: the filter's period inside the agent's 10 s hold (docs/filter.md, "Six degrees of freedom")
# m: added to the chief's collision radius in the thrust rows, covering the hold (the thrust turns with the body)
COLLISION_MARGIN = 0.05
# least-violation priorities of the torque rows (rate x, y, z, Sun): the rate limit is kept longer, as it bounds
# how fast the boresight can swing toward the Sun
TORQUE_WEIGHTS = (10.0, 10.0, 10.0, 1.0)


class SixDofRTA(nn.Module):
    """``rta(state [N, 13], action [N, 6], sun_angle [N, 1])`` -> TensorDict [N] of ``action`` [N, 6] (body thrust N,
    body torque N·m, in their boxes), ``intervened`` [N] (thrust moved by more than ``intervention_tol`` N or torque
    by more than ``intervention_tol``·torque_max N·m), ``infeasible`` [N] (either QP; ``thrust_infeasible``,
    ``torque_infeasible`` apart: the least-violation control there) and ``h`` [N, 10] (§6's six, the three rates,
    the Sun's h1).

    ``translation``: the ``InspectionRTA`` whose rows, weights and tolerance the thrust takes (its continuous rows;
    default: the paper's six with the collision radius COLLISION_MARGIN larger);
    ``params``: the attitude rows' constants; ``sun_margin`` rad is added to ``params.keep_out`` in the rows.
    NaN or inf in any input is refused (ValueError); finite commands of any size are clipped first.
    """

    def __init__(self, translation: InspectionRTA | None = None, params: AttitudeParams = AttitudeParams(),
                 sun_margin: float = SUN_MARGIN, torque_max: float = attitude.TORQUE_MAX):
        super().__init__()
        self.translation = translation if translation is not None else InspectionRTA(
            CBFParams(collision_radius=COLLISION_RADIUS + COLLISION_MARGIN))
        if self.translation.discrete_dt is not None or self.translation.solver != "exact":
            raise ValueError("SixDofRTA takes the translational filter's continuous rows and exact solver, got "
                             f"{self.translation.extra_repr()}")
        if not (0 <= sun_margin and params.keep_out + sun_margin < math.pi and torque_max > 0):
            raise ValueError(f"sun_margin must be >= 0 with keep_out + sun_margin < pi, torque_max > 0, got "
                             f"{sun_margin!r}, {torque_max!r}")
        self.params, self.sun_margin, self.torque_max = params, float(sun_margin), float(torque_max)
        self.row_params = dataclasses.replace(params, keep_out=params.keep_out + sun_margin)
        self.register_buffer("torque_weights", torch.tensor(TORQUE_WEIGHTS, dtype=torch.float64), persistent=False)

    def thrust(self, state: torch.Tensor, thrust: torch.Tensor):
        """The thrust QP at ``state`` [N, 13] for the body ``thrust`` [N, 3] N in the box: (u [N, 3], infeasible [N],
        h [N, 6])."""
        rta = self.translation
        G, b, h = thrust_rows(state[:, :6], state[:, 6:10], rta.A, rta.B, rta.cbfs)
        G, b, impossible = sane_rows(G, b)
        box = thrust.new_full(thrust.shape, rta.u_max)
        u, feasible, _ = solve_qp_exact(G, b, thrust, -box, box)
        return (*fall_back(u, ~feasible, G, b, impossible, thrust, rta.violation_weights, rta.u_max), h)

    def torque(self, state: torch.Tensor, torque: torch.Tensor, sun_angle: torch.Tensor):
        """The torque QP for the body ``torque`` [N, 3] N·m in the box: (τ [N, 3], infeasible [N], h [N, 4]).

        Solved in units of torque_max with each row divided by its norm (so the least-violation weights compare
        violations in those units); the rate rows fold into per-axis bounds, the Sun row is the one general row."""
        G, b, h = torque_rows(state[:, 6:10], state[:, 10:], sun_angle, self.row_params)
        G = G * self.torque_max
        size = torch.linalg.vector_norm(G, dim=-1).clamp_min(1e-12)
        G, b, impossible = sane_rows(G / size[..., None], b / size)
        axes = torch.arange(3, device=G.device)
        lower, upper = axis_bounds(G, b, axes, axes, 1.0)
        target = torque / self.torque_max
        u, feasible, _ = solve_qp_exact(G[:, 3:], b[:, 3:], target, lower, upper)
        u, infeasible = fall_back(u, ~feasible, G, b, impossible, target, self.torque_weights, 1.0)
        # the command kept (no row active) is returned as given, not rescaled twice
        return torch.where(u == target, torque, u * self.torque_max), infeasible, h

    def forward(self, state: torch.Tensor, action: torch.Tensor, sun_angle: torch.Tensor) -> TensorDict:
        """Filter ``action`` [N, 6] at ``state`` [N, 13] and ``sun_angle`` [N, 1] rad, float64 (class doc)."""
        check_tensor(state, "state", "[N, 13]", lambda s: s.dim() == 2 and s.shape[-1] == 13,
                     "[N, 13] (position, velocity, q, rate)")
        N = state.shape[0]
        check_tensor(action, "action", "[N, 6]", lambda a: a.shape == (N, 6), f"[{N}, 6] (thrust N, torque N·m)")
        check_tensor(sun_angle, "sun_angle", "[N, 1]", lambda s: s.shape == (N, 1), f"[{N}, 1] rad")
        u_max = self.translation.u_max
        thrust, thrust_infeasible, h_thrust = self.thrust(state, action[:, :3].clamp(-u_max, u_max))
        torque, torque_infeasible, h_torque = self.torque(
            state, action[:, 3:].clamp(-self.torque_max, self.torque_max), sun_angle)
        thrust, torque = thrust.clamp(-u_max, u_max), torque.clamp(-self.torque_max, self.torque_max)
        tol = self.translation.intervention_tol
        intervened = ((torch.linalg.vector_norm(action[:, :3] - thrust, dim=-1) > tol)
                      | (torch.linalg.vector_norm(action[:, 3:] - torque, dim=-1) > tol * self.torque_max))
        return TensorDict({"action": torch.cat([thrust, torque], -1), "intervened": intervened,
                           "infeasible": thrust_infeasible | torque_infeasible, "thrust_infeasible": thrust_infeasible,
                           "torque_infeasible": torque_infeasible, "h": torch.cat([h_thrust, h_torque], -1)},
                          batch_size=[N])


def filtered_hold(rta: SixDofRTA, state: torch.Tensor, action: torch.Tensor, sun_angle: torch.Tensor, dt: float,
                  filter_dt: float = FILTER_DT, mean_motion: float = dynamics.MEAN_MOTION) -> TensorDict:
    """The agent's ``action`` [N, 6] held for ``dt`` s from ``state`` [N, 13] and ``sun_angle`` [N, 1] rad, filtered
    every ``filter_dt`` s (dt a whole number of them) and flown by ``attitude.step``: TensorDict [N] of ``state``
    [N, 13] and ``sun_angle`` [N, 1] after dt, ``action`` [N, 6] (the filtered commands' mean over the hold),
    ``delta_v`` [N] m/s (the sub-steps' sum), ``intervened`` and ``infeasible`` [N] (at any sub-step), ``h`` [N, 10]
    (at the first: the state read)."""
    steps = round(dt / filter_dt)
    if not (filter_dt > 0 and steps >= 1 and abs(steps * filter_dt - dt) <= 1e-9 * dt):
        raise ValueError(f"dt must be a whole number of filter_dt > 0, got dt={dt!r}, filter_dt={filter_dt!r}")
    intervened = torch.zeros(state.shape[0], dtype=torch.bool, device=state.device)
    infeasible, total, delta_v, h = torch.zeros_like(intervened), torch.zeros_like(action), 0.0, None
    for _ in range(steps):
        out = rta(state, action, sun_angle)
        state = attitude.step(state, out["action"], filter_dt, mean_motion)
        sun_angle = sun_angle + mean_motion * filter_dt
        intervened, infeasible = intervened | out["intervened"], infeasible | out["infeasible"]
        total, delta_v = total + out["action"], delta_v + dynamics.delta_v(out["action"][:, :3], filter_dt)
        h = out["h"] if h is None else h
    return TensorDict({"state": state, "sun_angle": sun_angle, "action": total / steps, "delta_v": delta_v,
                       "intervened": intervened, "infeasible": infeasible, "h": h}, batch_size=[state.shape[0]])
