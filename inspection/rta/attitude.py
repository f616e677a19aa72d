"""The 6-DOF filter's rows: the rate limit and the Sun keep-out on the body torque, §6's six on the body thrust.

Pure, batched, float64; rows ``G u <= b`` as ``rta.cbf.constraint_rows``'s. q [N, 4] (scalar last, body to Hill),
ω [N, 3] rad/s (body axes, relative to inertial space), sun_angle [N, 1] rad. Why: docs/dynamics.md#attitude-rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from inspection import attitude
from inspection.chief import sun_vector
from inspection.rta.cbf import CBFParams, constraint_rows


SUN_MARGIN = math.radians(0.5)  # rad: added to the keep-out cone in SixDofRTA's rows, covering one hold of its FILTER_DT


@dataclass(frozen=True)
class AttitudeParams:
    """Constants of the attitude rows (docs/dynamics.md#attitude-rows)."""

    rate_max: float = attitude.RATE_MAX  # rad/s per body axis
    rate_gain: float = 0.5  # 1/s: α(s) = rate_gain·s of the rate rows
    keep_out: float = math.radians(30.0)  # rad: the boresight stays this far from the Sun (the Sun out of view)
    sun_gains: tuple[float, float] = (0.1, 0.1)  # 1/s: k1, k2 of the high-order barrier
    inertia: float = attitude.INERTIA  # kg·m²

    def __post_init__(self):
        if not (self.rate_max > 0 and self.rate_gain > 0 and 0 < self.keep_out < math.pi and self.inertia > 0
                and len(self.sun_gains) == 2 and min(self.sun_gains) > 0):
            raise ValueError(f"attitude rows need rate_max, rate_gain, inertia, both sun_gains > 0 and 0 < keep_out < "
                             f"pi, got {self!r}")


def rate_rows(rate: torch.Tensor, params: AttitudeParams = AttitudeParams()):
    """The rate rows 2 ω_i τ_i / inertia ≤ rate_gain·h_i, h_i = ω_max² − ω_i²: (G [N, 3, 3], b [N, 3],
    h [N, 3], dh/dω [N, 3, 3])."""
    h = params.rate_max**2 - rate * rate
    gradient = torch.diag_embed(-2.0 * rate)
    return -gradient / params.inertia, params.rate_gain * h, h, gradient


def sun_keep_out(q: torch.Tensor, rate: torch.Tensor, sun_angle: torch.Tensor,
                 params: AttitudeParams = AttitudeParams()):
    """The Sun keep-out's high-order barrier row on τ, h0 = cos(keep_out) − b·ŝ (docs/dynamics.md#attitude-rows):
    (G [N, 1, 3], b [N, 1], h1 [N, 1], h0 [N], ḣ0 [N]). ḣ0 = −ω·g with ω the inertial rate: the Hill frame's turn
    moves b and ŝ alike."""
    k1, k2 = params.sun_gains
    sun = (attitude.rotation_matrix(q).transpose(-1, -2) @ sun_vector(sun_angle).unsqueeze(-1)).squeeze(-1)
    e1 = torch.zeros_like(sun)
    e1[..., 0] = 1.0
    g = torch.linalg.cross(e1, sun, dim=-1)
    h0 = math.cos(params.keep_out) - sun[..., 0]
    h0_dot = -(rate * g).sum(-1)
    curvature = (rate * torch.linalg.cross(e1, torch.linalg.cross(rate, sun, dim=-1), dim=-1)).sum(-1)
    h1 = h0_dot + k1 * h0
    b = curvature + (k1 + k2) * h0_dot + k1 * k2 * h0
    return (g / params.inertia).unsqueeze(-2), b.unsqueeze(-1), h1.unsqueeze(-1), h0, h0_dot


def torque_rows(q: torch.Tensor, rate: torch.Tensor, sun_angle: torch.Tensor,
                params: AttitudeParams = AttitudeParams()) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The torque QP's rows, the three rate rows then the Sun row: G [N, 4, 3], b [N, 4], h [N, 4] (Sun: h1)."""
    G_rate, b_rate, h_rate, _ = rate_rows(rate, params)
    G_sun, b_sun, h_sun, _, _ = sun_keep_out(q, rate, sun_angle, params)
    return torch.cat([G_rate, G_sun], -2), torch.cat([b_rate, b_sun], -1), torch.cat([h_rate, h_sun], -1)


def thrust_rows(state: torch.Tensor, q: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
                cbfs=CBFParams()) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """§6's rows (``constraint_rows`` of ``cbfs`` at the state [N, 6]) on the body thrust: (G [N, K, 3],
    b [N, K], h [N, K]); G is the Hill thrust's rows times R(q) (u_hill = R(q) u_body)."""
    G, b, h = constraint_rows(state, A, B, cbfs)
    return G @ attitude.rotation_matrix(q), b, h


def start_attitudes(sun_angle: torch.Tensor, generator: torch.Generator, shape: tuple[int, ...]) -> torch.Tensor:
    """The sixdof task's starts: unit quaternions [*shape, 4] ([n], a team's [n, M]), uniform on SO(3) less the
    attitudes whose boresight lies within the keep-out cone plus ``SUN_MARGIN`` of the Sun at ``sun_angle`` [n, 1]
    (redrawn), so the Sun row holds from the first step."""
    cone = AttitudeParams.keep_out + SUN_MARGIN  # rad
    device = sun_angle.device
    sun = sun_vector(sun_angle).reshape(shape[0], *(1,) * (len(shape) - 1), 3)
    q = attitude.random_quaternion(shape, generator, device=device)
    inside = (attitude.boresight(q) * sun).sum(-1) > math.cos(cone)
    while inside.any():
        q[inside] = attitude.random_quaternion((int(inside.sum()),), generator, device=device)
        inside = (attitude.boresight(q) * sun).sum(-1) > math.cos(cone)
    return q
