"""A quadrotor tracking a lab-frame setpoint (our model: docs/lab.md), per tick with the command held over ``substeps``:

1. position loop on the state the caller gives: a_cmd = a_ref + ω_n² (p_ref − p) + 2 ζ ω_n (v_ref − v), then the
   lab RTA;
2. thrust limits: |a_z| ≤ max_vertical_acceleration, then |a_xy| ≤ (g + a_z) tan(max_tilt);
3. the achieved acceleration follows through a first-order lag of ``attitude_time_constant``;
4. linear drag −drag·v and per axis an Ornstein-Uhlenbeck gust (std ``gust_std``, correlation time
   ``gust_time_constant``), unknown to the position loop.

Tensors float64, batched: position, velocity, acceleration ``[..., 3]`` lab m, m/s, m/s².
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

GRAVITY = 9.81  # m/s^2


@dataclass(frozen=True)
class QuadrotorParams:
    """Quadrotor constants (lab units)."""

    natural_frequency: float = 5.0  # ω_n of the position loop, rad/s
    damping: float = 1.0  # ζ of the position loop
    attitude_time_constant: float = 0.05  # s, lag from commanded to achieved acceleration
    max_tilt: float = math.radians(30.0)  # rad, thrust vector from vertical
    max_vertical_acceleration: float = 5.0  # m/s^2, |a_z|
    drag: float = 0.2  # 1/s, linear drag acceleration −drag·v
    gust_std: float = 0.15  # m/s^2, stationary std of the gust acceleration per axis
    gust_time_constant: float = 1.0  # s, gust correlation time
    substeps: int = 10  # integration steps per tick

    def __post_init__(self):
        for name in ("natural_frequency", "attitude_time_constant", "max_vertical_acceleration",
                     "gust_time_constant"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("damping", "drag", "gust_std"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 < self.max_tilt < math.pi / 2:
            raise ValueError(f"max_tilt must be in (0, pi/2) rad, got {self.max_tilt!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps!r}")


class QuadrotorState(NamedTuple):
    """position, velocity, acceleration (achieved, without drag and gust), gust: [..., 3] lab units."""

    position: torch.Tensor
    velocity: torch.Tensor
    acceleration: torch.Tensor
    gust: torch.Tensor


def hover(position: torch.Tensor, velocity: torch.Tensor | None = None) -> QuadrotorState:
    """At ``position`` [..., 3] m (``velocity`` default 0), no acceleration, calm air."""
    position = position.to(torch.float64)
    zeros = torch.zeros_like(position)
    velocity = zeros.clone() if velocity is None else velocity.to(torch.float64)
    return QuadrotorState(position, velocity, zeros.clone(), zeros.clone())


def tracking_acceleration(position: torch.Tensor, velocity: torch.Tensor, reference_position: torch.Tensor,
                          reference_velocity: torch.Tensor, reference_acceleration: torch.Tensor,
                          params: QuadrotorParams = QuadrotorParams()) -> torch.Tensor:
    """The position loop's a_cmd [..., 3] m/s²."""
    wn, zeta = params.natural_frequency, params.damping
    return (reference_acceleration + wn * wn * (reference_position - position)
            + 2.0 * zeta * wn * (reference_velocity - velocity))


def realizable_acceleration(acceleration: torch.Tensor, params: QuadrotorParams = QuadrotorParams(),
                            gravity: float = GRAVITY) -> torch.Tensor:
    """The command [..., 3] m/s² after the thrust and tilt limits (xy direction kept)."""
    a_z = acceleration[..., 2:].clamp(-params.max_vertical_acceleration, params.max_vertical_acceleration)
    a_xy = acceleration[..., :2]
    limit = (gravity + a_z).clamp_min(0.0) * math.tan(params.max_tilt)
    norm = a_xy.norm(dim=-1, keepdim=True)
    scale = torch.where(norm > limit, limit / norm.clamp_min(1e-12), torch.ones_like(norm))
    return torch.cat([a_xy * scale, a_z], -1)


def step(state: QuadrotorState, acceleration_command: torch.Tensor, dt: float,
         params: QuadrotorParams = QuadrotorParams(), generator: torch.Generator | None = None) -> QuadrotorState:
    """The state after ``dt`` lab s with ``acceleration_command`` [..., 3] m/s² held: lag and gust exact per
    substep, semi-implicit Euler for velocity and position."""
    target = realizable_acceleration(acceleration_command.to(torch.float64), params)
    h = dt / params.substeps
    lag = 1.0 - math.exp(-h / params.attitude_time_constant)
    gust_decay = math.exp(-h / params.gust_time_constant)
    gust_kick = params.gust_std * math.sqrt(1.0 - gust_decay**2)
    p, v, a, w = state
    for _ in range(params.substeps):
        a = a + lag * (target - a)
        if gust_kick > 0:
            noise = torch.randn(w.shape, dtype=w.dtype, device=w.device, generator=generator)
            w = gust_decay * w + gust_kick * noise
        v = v + h * (a + w - params.drag * v)
        p = p + h * v
    return QuadrotorState(p, v, a, w)
