"""The six control barrier functions of the inspection task (SPEC §6), with analytic gradients.

Pure, batched tensor functions of a state ``[N, 6]`` = (x, y, z, vx, vy, vz) in Hill's frame (m, m/s),
float64. ``h >= 0`` is safe. Every function stays finite at ``d = r_c``, ``d = r_max`` and ``p = 0``
(where the reference returns NaN): square roots and divisions are guarded, see ``_SQRT_FLOOR`` and
``_D_FLOOR``. Away from those points the guards change nothing in float64.

| # | h(x)                                                   | alpha(s)            | bias  |
|---|--------------------------------------------------------|---------------------|-------|
| 1 | +-sqrt(2 a_max |d - r_c|) + v_r   (- when d < r_c)    | 0.01 s + 0.001 s^3  | 0     |
| 2 | +-sqrt(2 a_max |r_max - d|) - v_r (- when d > r_max)  | 0.01 s + 0.001 s^3  | -1e-3 |
| 3 | nu0 + nu1 sqrt(|p|^2 + 1e-5) - sqrt(|v|^2 + 1e-5)      | 0.05 s + 0.005 s^3  | -1e-3 |
| 4-6 | v_max^2 - v_i^2                                      | 0.1 s + 0.01 s^3    | -1e-3 |

with d = |p|, v_r = p.v / d (m/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from inspection.dynamics import MASS, MEAN_MOTION, U_MAX

COLLISION_RADIUS = 10.0  # r_d + r_c, m
MAX_DISTANCE = 1000.0  # r_max, m
V_MAX = 1.0  # m/s, per axis
NU0 = 0.2  # m/s
NU1 = 2.0 * MEAN_MOTION  # 1/s
# Computed from constants, as the reference does; the paper rounds it to 0.078.
A_MAX = U_MAX / MASS - 3.0 * MEAN_MOTION**2 * MAX_DISTANCE - 2.0 * MEAN_MOTION * V_MAX  # m/s^2

# sqrt(2 a_max |d - r_c|) has an infinite slope at the boundary; flooring its argument keeps the gradient
# finite (a_max / 1e-12 ~ 8e10) and only touches states within 1e-24 m^2/s^2 of it.
_SQRT_FLOOR = 1e-24
# v_r = p.v / d is undefined at p = 0; a 1e-9 m floor on d makes it 0 there and changes nothing elsewhere.
_D_FLOOR = 1e-9
# sqrt(|.|^2 + eps) of h3, part of its definition in the reference.
_H3_EPS = 1e-5

CBF_NAMES = ("chief_collision", "keep_in", "speed_distance", "speed_x", "speed_y", "speed_z")


@dataclass(frozen=True)
class CBFParams:
    """Constants of the six CBFs; the defaults are the paper's (SPEC §6)."""

    collision_radius: float = COLLISION_RADIUS
    max_distance: float = MAX_DISTANCE
    v_max: float = V_MAX
    a_max: float = A_MAX
    nu0: float = NU0
    nu1: float = NU1
    # alpha(s) = alpha_linear * s + alpha_cubic * s^3, per CBF in SPEC order.
    alpha_linear: tuple[float, ...] = (0.01, 0.01, 0.05, 0.1, 0.1, 0.1)
    alpha_cubic: tuple[float, ...] = (0.001, 0.001, 0.005, 0.01, 0.01, 0.01)
    bias: tuple[float, ...] = (0.0, -1e-3, -1e-3, -1e-3, -1e-3, -1e-3)
    # where s = h + bias < 0 the strengthening term is negative_gain * alpha(s) + negative_offset.
    negative_gain: float = 10.0
    negative_offset: float = -0.01

    def __post_init__(self):
        for name in ("alpha_linear", "alpha_cubic", "bias"):
            value = getattr(self, name)
            if len(value) != 6:
                raise ValueError(f"{name} must hold 6 numbers (one per CBF), got {value!r}")
        if not 0 < self.collision_radius < self.max_distance:
            raise ValueError(
                f"need 0 < collision_radius < max_distance, got {self.collision_radius!r}, {self.max_distance!r}"
            )
        if not self.a_max > 0:
            raise ValueError(f"a_max must be positive (m/s^2), got {self.a_max!r}")


def check_state(state: torch.Tensor, name: str = "state") -> torch.Tensor:
    """Validate a state: a float64 tensor ``[N, 6]`` with finite entries; returns it unchanged."""
    if not isinstance(state, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape [N, 6], got {type(state).__name__}")
    if state.dim() != 2 or state.shape[-1] != 6:
        raise ValueError(f"{name} must have shape [N, 6] (x, y, z, vx, vy, vz), got {list(state.shape)}")
    if state.dtype != torch.float64:
        raise ValueError(f"{name} must be float64 (the filter runs in float64), got {state.dtype}")
    if not torch.isfinite(state).all():
        bad = (~torch.isfinite(state)).any(-1).nonzero().flatten()[:5].tolist()
        raise ValueError(f"{name} must be finite; rows {bad} hold NaN or inf")
    return state


def _signed_sqrt_term(gap: torch.Tensor, a_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """sign(gap) sqrt(2 a_max |gap|) and its derivative wrt gap, a_max / sqrt(2 a_max |gap|) (> 0)."""
    root = torch.sqrt((2.0 * a_max * gap.abs()).clamp_min(_SQRT_FLOOR))
    value = torch.where(gap >= 0, root, -root)
    # Both branches have the same slope: d/dg sqrt(2a g) = a/sqrt(2a g), d/dg -sqrt(-2a g) = a/sqrt(-2a g).
    return value, a_max / root


def barrier_values_and_gradients(
    state: torch.Tensor, params: CBFParams = CBFParams()
) -> tuple[torch.Tensor, torch.Tensor]:
    """h [N, 6] (without bias) and its gradient dh/dx [N, 6, 6] (CBF, state component).

    ``state``: [N, 6] float64 (m, m/s). Rows of h in SPEC order: collision, keep-in, speed vs distance,
    speed x, y, z.
    """
    p, v = state[:, :3], state[:, 3:]
    N = state.shape[0]
    d = torch.linalg.vector_norm(p, dim=-1)
    d_safe = d.clamp_min(_D_FLOOR)
    p_hat = p / d_safe[:, None]
    v_r = (p * v).sum(-1) / d_safe
    # d v_r / d p = (v - v_r p_hat) / d, d v_r / d v = p_hat
    dvr_dp = (v - v_r[:, None] * p_hat) / d_safe[:, None]

    h = state.new_empty(N, 6)
    grad = state.new_zeros(N, 6, 6)

    root1, slope1 = _signed_sqrt_term(d - params.collision_radius, params.a_max)
    h[:, 0] = root1 + v_r
    grad[:, 0, :3] = slope1[:, None] * p_hat + dvr_dp
    grad[:, 0, 3:] = p_hat

    root2, slope2 = _signed_sqrt_term(params.max_distance - d, params.a_max)
    h[:, 1] = root2 - v_r
    grad[:, 1, :3] = -slope2[:, None] * p_hat - dvr_dp
    grad[:, 1, 3:] = -p_hat

    p_soft = torch.sqrt((p * p).sum(-1) + _H3_EPS)
    v_soft = torch.sqrt((v * v).sum(-1) + _H3_EPS)
    h[:, 2] = params.nu0 + params.nu1 * p_soft - v_soft
    grad[:, 2, :3] = params.nu1 * p / p_soft[:, None]
    grad[:, 2, 3:] = -v / v_soft[:, None]

    h[:, 3:] = params.v_max**2 - v * v
    idx = torch.arange(3)
    grad[:, 3 + idx, 3 + idx] = -2.0 * v
    return h, grad


def barrier_values(state: torch.Tensor, params: CBFParams = CBFParams()) -> torch.Tensor:
    """h [N, 6] (without bias) for state [N, 6]; see ``barrier_values_and_gradients``."""
    return barrier_values_and_gradients(state, params)[0]


def strengthening(h: torch.Tensor, params: CBFParams = CBFParams()) -> torch.Tensor:
    """The alpha term of each row, [N, 6]: alpha(s) with s = h + bias, or 10 alpha(s) - 0.01 where s < 0."""
    lin = h.new_tensor(params.alpha_linear)
    cub = h.new_tensor(params.alpha_cubic)
    s = h + h.new_tensor(params.bias)
    alpha = lin * s + cub * s**3
    return torch.where(s >= 0, alpha, params.negative_gain * alpha + params.negative_offset)


def constraint_rows(
    state: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    params: CBFParams = CBFParams(),
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The CBF rows as ``G u <= b``: G [N, 6, 3] (1/N... per newton), b [N, 6], and h [N, 6].

    Row i is grad h_i . (A x + B u) + alpha_term_i >= 0, i.e. ``-(grad h_i B) u <= grad h_i A x + alpha_term_i``
    (continuous time, units of h per second). ``A`` [6, 6], ``B`` [6, 3] are the CW matrices.
    """
    h, grad = barrier_values_and_gradients(state, params)
    drift = grad @ (state @ A.T)[:, :, None]  # [N, 6, 1]
    G = -(grad @ B)  # [N, 6, 3]
    b = drift[..., 0] + strengthening(h, params)
    return G, b, h
