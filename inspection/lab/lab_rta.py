"""The lab RTA (ours): keeps the quadrotor in the aviary, |a_i| ≤ a_max,i, on p̈ = a (a [..., 3] lab m/s²).

Per axis i, with [lo_i, hi_i] the walls shrunk by ``margin``:
    upper wall: h = √(2 a_b (hi − p)) − v          lower wall: h = √(2 a_b (p − lo)) + v
(outside the interval, −√(2 a_b |d|) replaces √(2 a_b d)). Each row ḣ + α h ≥ 0 bounds a_i:
    a_i ≤ α h_up − a_b v / √(2 a_b |hi − p|)        a_i ≥ −α h_lo − a_b v / √(2 a_b |p − lo|)
so the QP is a clip of a_des to [max(L, −a_max), min(U, a_max)] per axis; an axis with no feasible a is flagged
``infeasible`` and saturates toward the violated wall's side (both walls: the bounds' midpoint, clipped). Distances
are floored at 1e-9 m. "Intervened": ‖a_des − a‖ > ``intervention_tol``.

A team's quadrotors also keep ``separation.distance`` apart, a row per pair (Δp = p_i − p_j, d = ‖Δp‖, n = Δp/d,
ḋ = n·Δv):
    h_ij = √(2 a_b (d − d_sep)) + ḋ,   ḣ_ij = a_b ḋ / √(2 a_b (d − d_sep)) + (‖Δv‖² − ḋ²)/d + n·(a_i − a_j) ≥ −α h_ij.
Why: docs/lab.md#the-50-hz-loop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch

from inspection.rta.qp import solve_qp_active_set, solve_qp_exact

_MIN_DISTANCE = 1e-9  # m


@dataclass(frozen=True)
class SeparationParams:
    """The pair rows of a team's lab RTA (lab units)."""

    distance: float = 0.12  # d_sep, m between vehicle centres
    braking_acceleration: float = 1.0  # a_b of the pair, m/s^2
    alpha: float = 5.0  # 1/s

    def __post_init__(self):
        for name in ("distance", "braking_acceleration", "alpha"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"separation {name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class LabRTAParams:
    """Aviary walls and filter constants (lab units)."""

    lower: tuple[float, float, float] = (-1.0, -1.0, 0.0)  # walls and floor, m
    upper: tuple[float, float, float] = (1.0, 1.0, 3.0)  # walls and ceiling, m
    margin: float = 0.15  # m, the centre is kept this far inside the walls
    max_acceleration: tuple[float, float, float] = (2.0, 2.0, 2.0)  # m/s^2 per axis
    braking_acceleration: float = 1.0  # a_b, m/s^2, at most min(max_acceleration)
    alpha: float = 5.0  # 1/s, linear class-K gain
    intervention_tol: float = 1e-3  # m/s^2
    separation: SeparationParams = SeparationParams()  # between the quadrotors of a team

    def __post_init__(self):
        if isinstance(self.separation, Mapping):
            object.__setattr__(self, "separation", SeparationParams(**self.separation))
        lower, upper = tuple(map(float, self.lower)), tuple(map(float, self.upper))
        acc = tuple(map(float, self.max_acceleration))
        if len(lower) != 3 or len(upper) != 3 or len(acc) != 3:
            raise ValueError(f"lower, upper, max_acceleration need 3 values each, got "
                             f"{self.lower!r}, {self.upper!r}, {self.max_acceleration!r}")
        if not self.margin >= 0:
            raise ValueError(f"margin must be >= 0 m, got {self.margin!r}")
        for i in range(3):
            if not upper[i] - lower[i] > 2 * self.margin:
                raise ValueError(f"axis {i}: walls {lower[i]}..{upper[i]} m leave no room inside a "
                                 f"margin of {self.margin} m")
        if not all(a > 0 for a in acc):
            raise ValueError(f"max_acceleration must be > 0 on every axis, got {self.max_acceleration!r}")
        if not 0 < self.braking_acceleration <= min(acc):
            raise ValueError(f"braking_acceleration must be in (0, min(max_acceleration) = {min(acc)}], "
                             f"got {self.braking_acceleration!r}")
        if not self.alpha > 0:
            raise ValueError(f"alpha must be > 0, got {self.alpha!r}")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "max_acceleration", acc)

    def keep_in(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(lo [3], hi [3]) lab m, tensors like ``like``."""
        lo = torch.tensor(self.lower, dtype=like.dtype, device=like.device) + self.margin
        hi = torch.tensor(self.upper, dtype=like.dtype, device=like.device) - self.margin
        return lo, hi


def _braking_root(distance: torch.Tensor, braking: float) -> torch.Tensor:
    """Signed √(2 a_b |d|)."""
    return torch.sign(distance) * torch.sqrt(2.0 * braking * distance.abs())


def wall_barriers(position: torch.Tensor, velocity: torch.Tensor, params: LabRTAParams = LabRTAParams()):
    """h [..., 6] m/s: upper walls x, y, z, then lower; ≥ 0 is safe."""
    lo, hi = params.keep_in(position)
    a_b = params.braking_acceleration
    h_up = _braking_root(hi - position, a_b) - velocity
    h_lo = _braking_root(position - lo, a_b) + velocity
    return torch.cat([h_up, h_lo], -1)


def acceleration_bounds(position: torch.Tensor, velocity: torch.Tensor,
                        params: LabRTAParams = LabRTAParams()) -> dict[str, torch.Tensor]:
    """Wall bounds [..., 3] m/s² at position, velocity [..., 3]: ``lower``, ``upper`` (rows alone),
    ``bottom``, ``top`` (with the box), and ``h`` [..., 6]."""
    lo, hi = params.keep_in(position)
    a_b, alpha = params.braking_acceleration, params.alpha
    a_max = torch.tensor(params.max_acceleration, dtype=position.dtype, device=position.device)
    d_up, d_lo = hi - position, position - lo
    h = wall_barriers(position, velocity, params)
    h_up, h_lo = h[..., :3], h[..., 3:]
    # dh/dp = ∓ a_b / √(2 a_b |d|); ḣ = dh/dp v ± a
    upper = alpha * h_up - a_b * velocity / torch.sqrt(2.0 * a_b * d_up.abs().clamp_min(_MIN_DISTANCE))
    lower = -alpha * h_lo - a_b * velocity / torch.sqrt(2.0 * a_b * d_lo.abs().clamp_min(_MIN_DISTANCE))
    return {"lower": lower, "upper": upper, "bottom": torch.maximum(lower, -a_max), "top": torch.minimum(upper, a_max),
            "h": h}


def lab_rta_filter(position: torch.Tensor, velocity: torch.Tensor, acceleration: torch.Tensor,
                   params: LabRTAParams = LabRTAParams(), bounds: dict | None = None) -> dict[str, torch.Tensor]:
    """Desired acceleration [..., 3] m/s² at position, velocity [..., 3] -> ``acceleration`` [..., 3],
    ``intervened``, ``infeasible`` [...] bool, ``h`` [..., 6]. ``bounds``: :func:`acceleration_bounds` of the
    float64 position and velocity where the caller has them (None: computed here)."""
    position, velocity = position.to(torch.float64), velocity.to(torch.float64)
    desired = acceleration.to(torch.float64)
    bounds = acceleration_bounds(position, velocity, params) if bounds is None else bounds
    lower, upper, bottom, top, h = (bounds[k] for k in ("lower", "upper", "bottom", "top", "h"))
    a_max = torch.tensor(params.max_acceleration, dtype=position.dtype, device=position.device)
    infeasible_axis = bottom > top
    filtered = torch.minimum(torch.maximum(desired, bottom), top)
    backup = torch.where(upper < -a_max, -a_max, torch.where(lower > a_max, a_max, 0.5 * (lower + upper)))
    backup = torch.where((upper < -a_max) & (lower > a_max), 0.5 * (lower + upper), backup)
    backup = torch.maximum(torch.minimum(backup, a_max), -a_max)
    safe = torch.where(infeasible_axis, backup, filtered)
    intervened = (safe - desired).norm(dim=-1) > params.intervention_tol
    return {"acceleration": safe, "intervened": intervened, "infeasible": infeasible_axis.any(-1), "h": h}


def separation_barriers(position: torch.Tensor, velocity: torch.Tensor,
                        params: SeparationParams = SeparationParams()) -> torch.Tensor:
    """h_ij [..., M, M] m/s at position, velocity [..., M, 3] lab m, m/s; +inf on the diagonal."""
    return _pair_rows(position, velocity, params)[0]


def _pair_rows(position, velocity, params):
    """(h [..., M, M], n [..., M, M, 3] unit p_i − p_j, bound [..., M, M]: n·a_i ≥ bound for each j)."""
    M = position.shape[-2]
    dp = position.unsqueeze(-2) - position.unsqueeze(-3)  # [..., i, j, 3] = p_i - p_j
    dv = velocity.unsqueeze(-2) - velocity.unsqueeze(-3)
    d = dp.norm(dim=-1).clamp_min(_MIN_DISTANCE)
    n = dp / d.unsqueeze(-1)
    d_dot = (n * dv).sum(-1)
    gap = d - params.distance
    h = _braking_root(gap, params.braking_acceleration) + d_dot
    slope = params.braking_acceleration * d_dot / torch.sqrt(2.0 * params.braking_acceleration
                                                              * gap.abs().clamp_min(_MIN_DISTANCE))
    curvature = ((dv * dv).sum(-1) - d_dot**2) / d
    bound = 0.5 * (-params.alpha * h - slope - curvature)
    eye = torch.eye(M, dtype=torch.bool, device=position.device)
    return h.masked_fill(eye, math.inf), n, bound.masked_fill(eye, -math.inf)


def team_lab_rta_filter(position: torch.Tensor, velocity: torch.Tensor, acceleration: torch.Tensor,
                        walls: LabRTAParams = LabRTAParams(),
                        separation: SeparationParams | None = None) -> dict[str, torch.Tensor]:
    """M quadrotors at position, velocity [..., M, 3], commands [..., M, 3] lab m/s² ->
    ``acceleration`` [..., M, 3], ``intervened``, ``infeasible`` [..., M] bool, ``h`` [..., M, 6], ``h_pair``
    [..., M, M]."""
    position, velocity = position.to(torch.float64), velocity.to(torch.float64)
    desired = acceleration.to(torch.float64)
    h_pair, n, bound = _pair_rows(position, velocity, walls.separation if separation is None else separation)
    command = desired
    for j in range(position.shape[-2]):
        normal, need = n[..., j, :], bound[..., j]  # vehicle i's row for its pair with j (i = j: no row)
        shortfall = (need - (normal * command).sum(-1)).clamp_min(0.0)
        command = command + shortfall.unsqueeze(-1) * normal
    bounds = acceleration_bounds(position, velocity, walls)
    out = lab_rta_filter(position, velocity, command, walls, bounds)  # the sequential projection, then the walls
    joint, solved = _joint_projection(position, desired, n, bound, bounds)
    out["acceleration"] = torch.where(solved.unsqueeze(-1), joint, out["acceleration"])
    if position.shape[-2] > 1:
        team, solved = _team_projection(position, desired, n, bound, bounds)
        out["acceleration"] = torch.where(solved[..., None, None], team, out["acceleration"])
    out["intervened"] = (out["acceleration"] - desired).norm(dim=-1) > walls.intervention_tol
    out["h_pair"] = h_pair
    return out


def _joint_projection(position, desired, n, bound, bounds):
    """A 3-variable QP per vehicle on its pair rows and wall ``bounds``: (acceleration, solved [..., M])."""
    bottom, top = bounds["bottom"], bounds["top"]
    M = position.shape[-2]
    eye = torch.eye(M, dtype=torch.bool, device=position.device)
    G = torch.where(eye.unsqueeze(-1), 0.0, -n)  # n·a_i >= bound  <=>  -n·a_i <= -bound; no row for i = j
    b = torch.where(eye, 1.0, -bound)
    shape = desired.shape
    u, feasible, _ = solve_qp_exact(G.reshape(-1, M, 3), b.reshape(-1, M), desired.reshape(-1, 3),
                                    bottom.reshape(-1, 3), top.reshape(-1, 3))
    solved = feasible.reshape(shape[:-1]) & (bottom <= top).all(-1) & torch.isfinite(u).all(-1).reshape(shape[:-1])
    return u.reshape(shape), solved


def _team_projection(position, desired, n, bound, bounds):
    """min Σ_i ‖a_i − a_des,i‖² s.t. n_ij·(a_i − a_j) ≥ 2 bound_ij and the wall ``bounds``, KKT-certified:
    (acceleration [..., M, 3], solved [...])."""
    M = position.shape[-2]
    lead = position.shape[:-2]
    first, second = torch.triu_indices(M, M, 1, device=position.device)
    eye = torch.eye(M, dtype=position.dtype, device=position.device)
    normal = n[..., first, second, :]  # [..., P, 3]: n_ij = (p_i - p_j)/d
    # -n.(a_i - a_j) <= -2 bound_ij, on the team's controls [a_0, ..., a_{M-1}]
    C = -((eye[first] - eye[second])[..., :, None] * normal[..., None, :]).reshape(*lead, first.numel(), 3 * M)
    d = -2.0 * bound[..., first, second]
    flat = lambda t, *s: t.reshape(-1, *s)  # noqa: E731
    u, certified, _, _ = solve_qp_active_set(flat(C, first.numel(), 3 * M), flat(d, first.numel()),
                                             flat(desired, 3 * M), flat(bounds["bottom"], 3 * M),
                                             flat(bounds["top"], 3 * M))
    solved = certified & (flat(bounds["bottom"], 3 * M) <= flat(bounds["top"], 3 * M)).all(-1) & torch.isfinite(u).all(-1)
    return u.reshape(desired.shape), solved.reshape(lead)


class LabRTA:
    """The lab RTA with running counts ``interventions`` and ``infeasible`` (ticks × batch); ``team``: [..., M, 3]
    vehicles kept ``params.separation`` apart too."""

    def __init__(self, params: LabRTAParams = LabRTAParams(), team: bool = False):
        self.params, self.team = params, bool(team)
        self.interventions = 0
        self.infeasible = 0

    def __call__(self, position, velocity, acceleration) -> dict[str, torch.Tensor]:
        out = (team_lab_rta_filter if self.team else lab_rta_filter)(position, velocity, acceleration, self.params)
        self.interventions += int(out["intervened"].sum())
        self.infeasible += int(out["infeasible"].sum())
        return out
