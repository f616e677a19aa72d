"""Clohessy-Wiltshire relative motion: matrices, the exact zero-order-hold step, delta-v.

Pure, batched tensor functions (docs/dynamics.md). A state is ``[..., 6]`` = (x, y, z, vx, vy, vz) in Hill's frame
(m, m/s); a control ``[..., 3]`` thrust N, held over a step. Physics runs in float64.
"""

from __future__ import annotations

import functools
import math

import torch

MEAN_MOTION = 0.001027  # n, rad/s
MASS = 12.0  # m_d, kg
U_MAX = 1.0  # N, per axis
ORBIT_PERIOD = 2.0 * math.pi / MEAN_MOTION  # s, about 6118


def cw_matrices(mean_motion: float = MEAN_MOTION, mass: float = MASS, dtype: torch.dtype = torch.float64,
                device: torch.device | str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A [6, 6] and B [6, 3] of x' = A x + B u."""
    n = mean_motion
    A = torch.zeros(6, 6, dtype=dtype, device=device)
    A[0, 3] = A[1, 4] = A[2, 5] = 1.0
    A[3, 0] = 3.0 * n * n
    A[3, 4] = 2.0 * n
    A[4, 3] = -2.0 * n
    A[5, 2] = -n * n
    B = torch.zeros(6, 3, dtype=dtype, device=device)
    B[3, 0] = B[4, 1] = B[5, 2] = 1.0 / mass
    return A, B


@functools.lru_cache(maxsize=64)
def _zoh_cached(dt: float, mean_motion: float, mass: float, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    A, B = cw_matrices(mean_motion, mass, torch.float64, "cpu")
    # exp([[A, B], [0, 0]] dt) = [[Phi, Gamma], [0, I]]: the exact ZOH pair in one matrix exponential.
    M = torch.zeros(9, 9, dtype=torch.float64)
    M[:6, :6] = A * dt
    M[:6, 6:] = B * dt
    E = torch.linalg.matrix_exp(M)
    return E[:6, :6].to(dtype=dtype, device=device), E[:6, 6:].to(dtype=dtype, device=device)


def zoh_matrices(dt: float, mean_motion: float = MEAN_MOTION, mass: float = MASS, dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Φ [6, 6] and Γ [6, 3] of the exact ZOH step of ``dt`` s (docs/dynamics.md#exact-zero-order-hold-propagation)."""
    if not dt > 0:
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    return _zoh_cached(float(dt), float(mean_motion), float(mass), dtype, torch.device(device or "cpu"))


def step(state: torch.Tensor, thrust: torch.Tensor, dt: float, mean_motion: float = MEAN_MOTION,
         mass: float = MASS) -> torch.Tensor:
    """State [..., 6] after ``dt`` s of ``thrust`` [..., 3] N, used unclipped, from ``state`` [..., 6]."""
    Phi, Gamma = zoh_matrices(dt, mean_motion, mass, state.dtype, state.device)
    return state @ Phi.T + thrust.to(state.dtype) @ Gamma.T


def delta_v(thrust: torch.Tensor, dt: float, mass: float = MASS) -> torch.Tensor:
    """Δv [...] m/s of one step of ``thrust`` [..., 3] N (docs/dynamics.md#δv-of-a-step)."""
    return thrust.abs().sum(-1) / mass * dt


def clip_thrust(thrust: torch.Tensor, u_max: float = U_MAX) -> torch.Tensor:
    """Thrust clipped to the box [-u_max, u_max]^3."""
    return thrust.clamp(-u_max, u_max)
