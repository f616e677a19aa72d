"""SixDofRTA: the filter of a 6-DOF deputy or a team of them, two exact QPs a deputy.

The body thrust takes §6's six rows and, in a team, the pair rows through R(q); the body torque the rate rows and the
Sun keep-out; each QP follows ``InspectionRTA``'s rules (``sane_rows``, ``fall_back``).
Why: docs/filter.md#six-degrees-of-freedom, docs/teams.md#six-degrees-of-freedom.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from tensordict import TensorDict
from torch import nn

from inspection import attitude
from inspection.rta.attitude import SUN_MARGIN, AttitudeParams, thrust_rows, torque_rows
from inspection.rta.cbf import check_tensor
from inspection.rta.filter import InspectionRTA, axis_bounds, fall_back, sane_rows
from inspection.rta.hold import FILTER_DT, hold_params
from inspection.rta.qp import solve_qp_exact
from inspection.rta.team import TeamRTA, pair_barrier

# least-violation priorities of the torque rows (rate x, y, z, Sun): the rate limit is kept longer, as it bounds
# how fast the boresight can swing toward the Sun
TORQUE_WEIGHTS = (10.0, 10.0, 10.0, 1.0)
NO_CENTRALIZED_ATTITUDE = ("a team of 6-DOF deputies is filtered decentralized inside the env's hold, each deputy's "
                           "thrust in its own body axes (rta.mode=decentralized, continuous rows, not learn=layer)")


def turn_rate(params: AttitudeParams) -> float:
    """rad/s: the fastest a body (and its thrust) turns under the rate limit, √3·rate_max."""
    return math.sqrt(3) * params.rate_max


class SixDofRTA(nn.Module):
    """``rta(state [N, 13], action [N, 6], sun_angle [N, 1])`` -> TensorDict [N]: ``action`` [N, 6] (body
    thrust N, torque N·m, in their boxes), ``intervened`` [N] (thrust moved > ``intervention_tol`` N or torque >
    ``intervention_tol``·torque_max), ``infeasible`` [N] (either QP; apart: ``thrust_infeasible``,
    ``torque_infeasible``), ``h`` [N, 10] (§6's six, three rates, the Sun's h1). With ``team`` (a decentralized
    ``TeamRTA``): N teams of M, [N, M, ...] per deputy, ``infeasible`` [N] (any deputy's), ``h_pair`` [N, M, M].

    ``translation``: the ``InspectionRTA`` whose continuous rows, weights and tolerance the thrust takes (default:
    ``hold_params`` of FILTER_DT and the rate limit); ``sun_margin`` rad widens ``params.keep_out``. Non-finite input:
    ValueError; finite commands are clipped first.
    """

    def __init__(self, translation: InspectionRTA | None = None, params: AttitudeParams = AttitudeParams(),
                 sun_margin: float = SUN_MARGIN, torque_max: float = attitude.TORQUE_MAX, team: TeamRTA | None = None):
        super().__init__()
        self.translation = translation if translation is not None else InspectionRTA(
            hold_params(FILTER_DT, turn_rate(params)))
        if self.translation.discrete_dt is not None or self.translation.solver != "exact":
            raise ValueError("SixDofRTA takes the translational filter's continuous rows and exact solver, got "
                             f"{self.translation.extra_repr()}")
        if not (0 <= sun_margin and params.keep_out + sun_margin < math.pi and torque_max > 0):
            raise ValueError(f"sun_margin must be >= 0 with keep_out + sun_margin < pi, torque_max > 0, got "
                             f"{sun_margin!r}, {torque_max!r}")
        if team is not None and (team.mode != "decentralized" or team.discrete_dt is not None):
            raise ValueError(f"{NO_CENTRALIZED_ATTITUDE}, got TeamRTA({team.extra_repr()})")
        self.params, self.sun_margin, self.torque_max, self.team = params, float(sun_margin), float(torque_max), team
        self.row_params = dataclasses.replace(params, keep_out=params.keep_out + sun_margin)
        self.register_buffer("torque_weights", torch.tensor(TORQUE_WEIGHTS, dtype=torch.float64), persistent=False)

    def pair_rows(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each deputy's pair rows G u_i <= b on its body thrust (G [N, M, M - 1, 3], b [N, M, M - 1])
        at the team's ``state`` [N, M, 13]: ``TeamRTA.pair_rows`` through R(q_i), half the pair's slack."""
        G, b, _ = self.team.pair_rows(*self.team.protected_states(state[..., :6]))
        return G @ attitude.rotation_matrix(state[..., 6:10]), 0.5 * b

    def thrust(self, state: torch.Tensor, thrust: torch.Tensor, pair_rows=None):
        """The thrust QP at ``state`` [N, 13] for the body ``thrust`` [N, 3] N in the box: (u [N, 3],
        infeasible [N], h [N, 6]); ``pair_rows`` (G [N, K, 3], b [N, K]): more rows, of the pair weight."""
        rta, weights = self.translation, self.translation.violation_weights
        G, b, h = thrust_rows(state[:, :6], state[:, 6:10], rta.A, rta.B, rta.cbfs)
        if pair_rows is not None:
            G, b = torch.cat([G, pair_rows[0]], 1), torch.cat([b, pair_rows[1]], 1)
            weights = torch.cat([weights, weights.new_full(pair_rows[1].shape[1:], self.team.pair.weight)])
        G, b, impossible = sane_rows(G, b)
        box = thrust.new_full(thrust.shape, rta.u_max)
        u, feasible, _ = solve_qp_exact(G, b, thrust, -box, box)
        return (*fall_back(u, ~feasible, G, b, impossible, thrust, weights, rta.u_max), h)

    def torque(self, state: torch.Tensor, torque: torch.Tensor, sun_angle: torch.Tensor):
        """The torque QP for the body ``torque`` [N, 3] N·m in the box: (τ [N, 3], infeasible [N], h [N, 4]),
        in units of torque_max with each row normalized (the fallback's weights compare violations in those units)."""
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
        """Filter ``action`` [N, (M,) 6] at ``state`` [N, (M,) 13], ``sun_angle`` [N, 1] rad, float64."""
        lead, dims = ("[N, M, ", 3) if self.team is not None else ("[N, ", 2)
        check_tensor(state, "state", f"{lead}13]", lambda s: s.dim() == dims and s.shape[-1] == 13,
                     f"{lead}13] (position, velocity, q, rate)")
        batch = state.shape[:-1]
        check_tensor(action, "action", f"{lead}6]", lambda a: a.shape == (*batch, 6),
                     f"{[*batch, 6]} (thrust N, torque N·m)")
        N = batch[0]
        check_tensor(sun_angle, "sun_angle", "[N, 1]", lambda s: s.shape == (N, 1), f"[{N}, 1] rad")
        pair_rows, extra = None, {}
        if self.team is not None:
            if batch[1] > 1:
                pair_rows = tuple(t.flatten(0, 1) for t in self.pair_rows(state))
            extra = {"h_pair": pair_barrier(state[..., :6], self.team.pair, gradient=False)[0]}
            sun_angle = sun_angle[:, None].expand(*batch, 1)
        state, action, sun_angle = state.reshape(-1, 13), action.reshape(-1, 6), sun_angle.reshape(-1, 1)
        u_max = self.translation.u_max
        thrust, thrust_infeasible, h_thrust = self.thrust(state, action[:, :3].clamp(-u_max, u_max), pair_rows)
        torque, torque_infeasible, h_torque = self.torque(
            state, action[:, 3:].clamp(-self.torque_max, self.torque_max), sun_angle)
        thrust, torque = thrust.clamp(-u_max, u_max), torque.clamp(-self.torque_max, self.torque_max)
        tol = self.translation.intervention_tol
        intervened = ((torch.linalg.vector_norm(action[:, :3] - thrust, dim=-1) > tol)
                      | (torch.linalg.vector_norm(action[:, 3:] - torque, dim=-1) > tol * self.torque_max))
        thrust_infeasible, torque_infeasible = thrust_infeasible.reshape(batch), torque_infeasible.reshape(batch)
        return TensorDict({"action": torch.cat([thrust, torque], -1).reshape(*batch, 6),
                           "intervened": intervened.reshape(batch),
                           "infeasible": (thrust_infeasible | torque_infeasible).reshape(N, -1).any(-1),
                           "thrust_infeasible": thrust_infeasible, "torque_infeasible": torque_infeasible,
                           "h": torch.cat([h_thrust, h_torque], -1).reshape(*batch, 10), **extra}, batch_size=[N])
