"""The control barrier functions of the filter as data, with analytic gradients (docs/filter.md#the-six-cbfs).

Pure, batched, float64, on states [N, 6] (m, m/s, Hill's frame); h >= 0 is safe; finite at d = r_c, d = r_max and
p = 0. An entry with ``other = k`` reads x - ``others[:, k]`` [N, J, 6].
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

from inspection.constants import MAX_DISTANCE  # r_max, m
from inspection.dynamics import MASS, MEAN_MOTION, U_MAX

COLLISION_RADIUS = 10.0  # r_d + r_c, m
V_MAX = 1.0  # m/s, per axis
NU0 = 0.2  # m/s
NU1 = 2.0 * MEAN_MOTION  # 1/s
# Computed from constants, as the reference does; the paper rounds it to 0.078.
A_MAX = U_MAX / MASS - 3.0 * MEAN_MOTION**2 * MAX_DISTANCE - 2.0 * MEAN_MOTION * V_MAX  # m/s^2

_SQRT_FLOOR = 1e-24  # m^2/s^2 under the roots of h1, h2: a finite slope at the boundary
_D_FLOOR = 1e-9  # m under v_r = p.v / d: 0 at p = 0
_H3_EPS = 1e-5  # the reference's sqrt(|.|^2 + eps) of h3

CBF_NAMES = ("chief_collision", "keep_in", "speed_distance", "speed_x", "speed_y", "speed_z")
# least-violation priority of h1..h6 (larger = violated last): the chief collision first
PAPER_WEIGHTS = (100.0, 1.0, 1.0, 10.0, 10.0, 10.0)


@dataclass(frozen=True)
class CBFParams:
    """Constants of the six CBFs, the paper's by default (docs/filter.md#constants)."""

    collision_radius: float = COLLISION_RADIUS
    max_distance: float = MAX_DISTANCE
    v_max: float = V_MAX
    a_max: float = A_MAX
    nu0: float = NU0
    nu1: float = NU1
    # alpha(s) = alpha_linear * s + alpha_cubic * s^3, per CBF in the paper's order (h1..h6).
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
            raise ValueError(f"need 0 < collision_radius < max_distance, got {self.collision_radius!r}, "
                             f"{self.max_distance!r}")
        if not self.a_max > 0:
            raise ValueError(f"a_max must be positive (m/s^2), got {self.a_max!r}")


def check_tensor(value, name: str, shape: str, fits, expected: str) -> torch.Tensor:
    """``value`` unchanged if a finite float64 tensor that ``fits``; else a ValueError naming it."""
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape {shape}, got {type(value).__name__}")
    if not fits(value):
        raise ValueError(f"{name} must have shape {expected}, got {list(value.shape)}")
    if value.dtype != torch.float64:
        raise ValueError(f"{name} must be float64 (the filter runs in float64), got {value.dtype}")
    if not torch.isfinite(value).all():
        bad = (~torch.isfinite(value)).flatten(1).any(-1).nonzero().flatten()[:5].tolist()
        raise ValueError(f"{name} must be finite; rows {bad} hold NaN or inf")
    return value


def _signed_root(gap: torch.Tensor, a_max: float) -> torch.Tensor:
    """sign(gap) sqrt(2 a_max |gap|), the root at least sqrt(_SQRT_FLOOR)."""
    root = torch.sqrt((2.0 * a_max * gap.abs()).clamp_min(_SQRT_FLOOR))
    return torch.where(gap >= 0, root, -root)


def _signed_sqrt_term(gap: torch.Tensor, a_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_signed_root` and its derivative a_max / sqrt(2 a_max |gap|) (> 0)."""
    value = _signed_root(gap, a_max)
    return value, a_max / value.abs()


def _distance_and_radial_speed(state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """d [N] and v_r [N] at state [N, 6], guarded at p = 0."""
    p, v = state[:, :3], state[:, 3:]
    d = torch.linalg.vector_norm(p, dim=-1)
    return d, (p * v).sum(-1) / d.clamp_min(_D_FLOOR)


def _radial(state: torch.Tensor):
    """d [N], p_hat [N, 3], v_r [N] and d v_r / d p [N, 3], guarded at p = 0."""
    d, v_r = _distance_and_radial_speed(state)
    d_safe = d.clamp_min(_D_FLOOR)
    p_hat = state[:, :3] / d_safe[:, None]
    return d, p_hat, v_r, (state[:, 3:] - v_r[:, None] * p_hat) / d_safe[:, None]


def _braking_margin(state: torch.Tensor, a_max: float, radius: float, sign: float):
    """sign (2 a_max (d - radius) + v_r |v_r|) [N] and its gradient [N, 6]: the smooth braking margin
    outside (sign +1) or inside (sign -1) a sphere."""
    d, p_hat, v_r, dvr_dp = _radial(state)
    grad = (2 * a_max * torch.cat([p_hat, torch.zeros_like(p_hat)], -1)
            + 2 * v_r.abs()[:, None] * torch.cat([dvr_dp, p_hat], -1))
    return sign * (2 * a_max * (d - radius) + v_r * v_r.abs()), sign * grad


@dataclass(frozen=True)
class CBF:
    """One constraint h(x) >= 0, one QP row (docs/filter.md#constraints-are-data)."""

    name: str
    alpha_linear: float
    alpha_cubic: float
    bias: float = 0.0
    weight: float = 1.0
    negative_gain: float = 10.0
    negative_offset: float = -0.01

    axis = None  # class attribute: None, or the one control axis the row acts on
    other = None  # class attribute: None (reads the deputy's state), or k (reads x - others[:, k])

    def value_and_gradient(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """h [N] (without bias) and dh/dx [N, 6] at ``state`` [N, 6] (m, m/s)."""
        raise NotImplementedError

    def value(self, state: torch.Tensor) -> torch.Tensor:
        """h [N] alone, the same floats as ``value_and_gradient``'s."""
        return self.value_and_gradient(state)[0]

    def smooth_value_and_gradient(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """g [N], dg/dx [N, 6]: a smooth barrier with the zero set and sign of h + bias."""
        h, grad = self.value_and_gradient(state)
        return h + self.bias, grad


@dataclass(frozen=True)
class ChiefCollision(CBF):
    """h1, chief collision: +-sqrt(2 a_max |d - r_c|) + v_r (- inside r_c)."""

    collision_radius: float = COLLISION_RADIUS
    a_max: float = A_MAX

    def value_and_gradient(self, state):
        d, p_hat, v_r, dvr_dp = _radial(state)
        root, slope = _signed_sqrt_term(d - self.collision_radius, self.a_max)
        return root + v_r, torch.cat([slope[:, None] * p_hat + dvr_dp, p_hat], -1)

    def value(self, state):
        d, v_r = _distance_and_radial_speed(state)
        return _signed_root(d - self.collision_radius, self.a_max) + v_r

    def smooth_value_and_gradient(self, state):
        """g1 = 2 a_max (d - r_c) + v_r |v_r| and its gradient."""
        return _braking_margin(state, self.a_max, self.collision_radius, 1.0)


@dataclass(frozen=True)
class KeepIn(CBF):
    """h2, keep-in: +-sqrt(2 a_max |r_max - d|) - v_r (- outside r_max)."""

    max_distance: float = MAX_DISTANCE
    a_max: float = A_MAX

    def value_and_gradient(self, state):
        d, p_hat, v_r, dvr_dp = _radial(state)
        root, slope = _signed_sqrt_term(self.max_distance - d, self.a_max)
        return root - v_r, torch.cat([-slope[:, None] * p_hat - dvr_dp, -p_hat], -1)

    def value(self, state):
        d, v_r = _distance_and_radial_speed(state)
        return _signed_root(self.max_distance - d, self.a_max) - v_r

    def smooth_value_and_gradient(self, state):
        """g2 = 2 a_max (r_max - d) - v_r |v_r| and its gradient."""
        return _braking_margin(state, self.a_max, self.max_distance, -1.0)


@dataclass(frozen=True)
class SpeedDistance(CBF):
    """h3: nu0 + nu1 sqrt(|p|^2 + 1e-5) - sqrt(|v|^2 + 1e-5)."""

    nu0: float = NU0
    nu1: float = NU1

    def value_and_gradient(self, state):
        p, v = state[:, :3], state[:, 3:]
        p_soft = torch.sqrt((p * p).sum(-1) + _H3_EPS)
        v_soft = torch.sqrt((v * v).sum(-1) + _H3_EPS)
        grad = torch.cat([self.nu1 * p / p_soft[:, None], -v / v_soft[:, None]], -1)
        return self.nu0 + self.nu1 * p_soft - v_soft, grad

    def value(self, state):
        p, v = state[:, :3], state[:, 3:]
        return self.nu0 + self.nu1 * torch.sqrt((p * p).sum(-1) + _H3_EPS) - torch.sqrt((v * v).sum(-1) + _H3_EPS)


@dataclass(frozen=True)
class AxisSpeed(CBF):
    """h4..h6: v_max^2 - v_j^2 of axis j (a row on u_j alone)."""

    velocity_axis: int = 0
    v_max: float = V_MAX

    @property
    def axis(self):
        return self.velocity_axis

    def value_and_gradient(self, state):
        v = state[:, 3 + self.velocity_axis]
        onehot = torch.zeros(6, dtype=state.dtype, device=state.device)
        onehot[3 + self.velocity_axis] = 1.0
        return self.v_max**2 - v * v, (-2.0 * v)[:, None] * onehot

    def value(self, state):
        v = state[:, 3 + self.velocity_axis]
        return self.v_max**2 - v * v


@dataclass(frozen=True)
class PlaneKeepOut(CBF):
    """n.p >= offset (m, n the unit ``normal``): +-sqrt(2 a_max |n.p - c|) + n.v."""

    normal: tuple[float, float, float] = (1.0, 0.0, 0.0)
    offset: float = 0.0
    a_max: float = A_MAX

    def value_and_gradient(self, state):
        n = state.new_tensor(self.normal)
        n = n / n.norm()
        gap = state[:, :3] @ n - self.offset
        root, slope = _signed_sqrt_term(gap, self.a_max)
        return root + state[:, 3:] @ n, torch.cat([slope[:, None] * n, n.expand(state.shape[0], 3)], -1)


@dataclass(frozen=True)
class DeputyCollision(CBF):
    """The pair barrier on Δx = x_i - others[:, k] [N, 6] (docs/teams.md#the-pair-barrier)."""

    collision_radius: float = COLLISION_RADIUS
    a_max: float = A_MAX
    other: int = 0

    def value_and_gradient(self, state):
        d, p_hat, v_r, dvr_dp = _radial(state)
        root, slope = _signed_sqrt_term(d - self.collision_radius, 2.0 * self.a_max)
        return root + v_r, torch.cat([slope[:, None] * p_hat + dvr_dp, p_hat], -1)

    def value(self, state):
        d, v_r = _distance_and_radial_speed(state)
        return _signed_root(d - self.collision_radius, 2.0 * self.a_max) + v_r

    def smooth_value_and_gradient(self, state):
        """g = 4 a_max (d - R) + v_r |v_r| and its gradient."""
        return _braking_margin(state, 2.0 * self.a_max, self.collision_radius, 1.0)


def paper_cbfs(params: CBFParams = CBFParams(), weights: tuple[float, ...] = PAPER_WEIGHTS) -> tuple[CBF, ...]:
    """The paper's six CBFs (h1..h6, in that order) with the constants of ``params``."""
    common = lambda i: dict(  # noqa: E731
        name=CBF_NAMES[i], alpha_linear=params.alpha_linear[i], alpha_cubic=params.alpha_cubic[i],
        bias=params.bias[i], weight=weights[i], negative_gain=params.negative_gain,
        negative_offset=params.negative_offset,
    )
    return (
        ChiefCollision(**common(0), collision_radius=params.collision_radius, a_max=params.a_max),
        KeepIn(**common(1), max_distance=params.max_distance, a_max=params.a_max),
        SpeedDistance(**common(2), nu0=params.nu0, nu1=params.nu1),
        *(AxisSpeed(**common(3 + j), velocity_axis=j, v_max=params.v_max) for j in range(3)),
    )


def _frame(state: torch.Tensor, cbf: CBF, others: torch.Tensor | None) -> torch.Tensor:
    """The state [N, 6] that ``cbf`` reads: its own, or relative to ``others[:, k]``."""
    if cbf.other is None:
        return state
    if others is None or not 0 <= cbf.other < others.shape[1]:
        count = None if others is None else others.shape[1]
        raise ValueError(f"constraint {cbf.name!r} reads the state relative to others[:, {cbf.other}], "
                         f"but {'no others were given' if others is None else f'others holds {count} states'}")
    return state - others[:, cbf.other]


def barriers(state: torch.Tensor, cbfs, others: torch.Tensor | None = None,
             gradient: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
    """h [N, K] (without bias) and dh/dx [N, K, 6] of the entries ``cbfs`` at state [N, 6] (a relative
    entry's wrt the relative state). ``gradient=False``: (h, None), the same floats."""
    if not gradient:
        return torch.stack([c.value(_frame(state, c, others)) for c in cbfs], -1), None
    values, grads = zip(*(c.value_and_gradient(_frame(state, c, others)) for c in cbfs))
    return torch.stack(values, -1), torch.stack(grads, 1)


def barrier_values_and_gradients(
    state: torch.Tensor, params: CBFParams = CBFParams()
) -> tuple[torch.Tensor, torch.Tensor]:
    """h [N, 6] (without bias) and dh/dx [N, 6, 6] of h1..h6 at state [N, 6] (m, m/s)."""
    return barriers(state, paper_cbfs(params))


def barrier_values(state: torch.Tensor, params: CBFParams = CBFParams()) -> torch.Tensor:
    """h [N, 6] (without bias) for state [N, 6]."""
    return barrier_values_and_gradients(state, params)[0]


def constraint_rows(state: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
                    cbfs: CBFParams | tuple[CBF, ...] = CBFParams(),
                    others: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The continuous-time rows ``G u <= b`` (docs/filter.md#constraint-rows): G [N, K, 3] (per N),
    b [N, K] (h per s), h [N, K], for CW matrices ``A`` [6, 6], ``B`` [6, 3]."""
    cbfs = paper_cbfs(cbfs) if isinstance(cbfs, CBFParams) else tuple(cbfs)
    h, grad = barriers(state, cbfs, others)
    if all(c.other is None for c in cbfs):
        drift = (grad @ (state @ A.T)[:, :, None])[..., 0]  # [N, K]
    else:
        frames = torch.stack([_frame(state, c, others) for c in cbfs], 1)  # [N, K, 6]
        drift = (grad * (frames @ A.T)).sum(-1)
    G = -(grad @ B)  # [N, K, 3]
    return G, drift + _alpha_terms(h, cbfs), h


@functools.lru_cache(maxsize=32)
def _alpha_table(cbfs: tuple[CBF, ...]) -> torch.Tensor:
    """[5, K] float64: each constraint's alpha_linear, alpha_cubic, bias, negative_gain, negative_offset."""
    fields = ("alpha_linear", "alpha_cubic", "bias", "negative_gain", "negative_offset")
    return torch.tensor([[getattr(c, f) for c in cbfs] for f in fields], dtype=torch.float64)


def _alpha_terms(h: torch.Tensor, cbfs: tuple[CBF, ...]) -> torch.Tensor:
    """The alpha term [N, K] of every row (docs/filter.md#constraint-rows)."""
    lin, cub, bias, gain, offset = _alpha_table(cbfs).to(h.device)
    s = h + bias
    alpha = lin * s + cub * s**3
    return torch.where(s >= 0, alpha, gain * alpha + offset)


# ---------------------------------------------------------------- costs (docs/training.md, "Costs")
def violations(state: torch.Tensor) -> torch.Tensor:
    """max(0, −h) [N, 6] of the paper's h1..h6 (default constants, no bias) at state [N, 6] (h1..h3 m/s,
    h4..h6 m²/s²): :func:`barriers`' values."""
    p, v = state[:, :3], state[:, 3:]
    d2, v2 = (p * p).sum(-1), (v * v).sum(-1)
    d = d2.sqrt()
    v_r = (p * v).sum(-1) / d.clamp_min(_D_FLOOR)
    h = torch.stack([_signed_root(d - COLLISION_RADIUS, A_MAX) + v_r, _signed_root(MAX_DISTANCE - d, A_MAX) - v_r,
                     NU0 + NU1 * torch.sqrt(d2 + _H3_EPS) - torch.sqrt(v2 + _H3_EPS)], -1)
    return torch.cat([h, V_MAX**2 - v * v], -1).neg().clamp_min(0.0)


_PAIR = DeputyCollision("pair", alpha_linear=0.0, alpha_cubic=0.0)  # the team filter's constants (its h alone)


def _pair_violations(relative: torch.Tensor) -> torch.Tensor:
    """max(0, −h) [N] of the pair barrier (the team filter's constants) at Δx [N, 6]."""
    return _PAIR.value(relative).neg().clamp_min(0.0)


def constraint_costs(state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-constraint costs of states [B, 6] or [B, M, 6]: ``cost`` [B, 6] or [B, M, 6 + M − 1]
    (h1..h6, then the pair rows by teammate index), each deputy's sum [B, 1] or [B, M, 1], the total [B, 1] (pairs
    once)."""
    if state.dim() == 2:
        cost = violations(state)
        total = cost.sum(-1, keepdim=True)
        return cost, total, total
    B, M = state.shape[:2]
    own = violations(state.reshape(-1, 6)).reshape(B, M, 6)
    apart = ~torch.eye(M, dtype=torch.bool, device=state.device)
    relative = (state[:, :, None] - state[:, None])[:, apart]  # [B, M (M − 1), 6]: x_i − x_j, j ≠ i by row
    pair = _pair_violations(relative.reshape(-1, 6)).reshape(B, M, M - 1)
    cost = torch.cat([own, pair], -1)
    # h_ij = h_ji exactly (it reads Δx and −Δx alike): the pair sum counts each pair twice
    total = own.sum((1, 2)).unsqueeze(-1) + pair.sum((1, 2)).unsqueeze(-1) / 2
    return cost, cost.sum(-1, keepdim=True), total
