"""A Kalman filter on the motion-capture positions for the closed loop.

Per axis and vehicle, constant acceleration (state p, v, a; white jerk of spectral density ``q``):

    x_{k+1} = F x_k + w_k,   F = [[1, dt, dt²/2], [0, 1, dt], [0, 0, 1]],
    Q = q [[dt⁵/20, dt⁴/8, dt³/6], [dt⁴/8, dt³/3, dt²/2], [dt³/6, dt²/2, dt]],
    z_k = p_{k−L} + n_k,   n_k ~ N(0, σ²),   σ = position_std + position_std_per_speed · ‖v̂‖,

L = ``latency_ticks``: the estimate of instant k − L is predicted L ticks to now; the axes share one covariance.
The controller's smoothed estimate scales q by ``controller_jerk_scale``.
Why: docs/lab.md#state-estimation-estimatorenabledtrue-our-addition.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from inspection.task import observation_entries
from inspection.lab.frames import LabScale
from inspection.lab.loop import GroupKeys, substitute_state
from inspection.lab.mocap import MocapParams
from inspection.lab.quadrotor import QuadrotorParams

F64 = torch.float64
FILTER_READS = ("estimate", "smoothed")
# key: its last dimension (float64)
ESTIMATE_SIZES = {"estimated_position": 3, "estimated_velocity": 3, "estimate_std": 2, "smoothed_position": 3,
                  "smoothed_velocity": 3}


@dataclass(frozen=True)
class EstimatorParams:
    """Kalman filter settings (lab units); ``jerk_density`` None: from the gusts."""

    jerk_density: float | None = None  # q, (m/s³)² s
    jerk_factor: float = 4.0           # q = jerk_factor · 2 σ_g² / τ when jerk_density is None
    initial_velocity_std: float = 0.05  # m/s, the prior at reset (the vehicle hovers)
    initial_acceleration_std: float = 0.5  # m/s²
    controller_jerk_scale: float | None = 0.005  # the controller's filter: q scaled by this (None: the filter's own)
    filter_reads: str = "estimate"  # the safety filter's state: "estimate" (with its 1σ) or "smoothed" (no σ)

    def __post_init__(self):
        if self.filter_reads not in FILTER_READS:
            raise ValueError(f"filter_reads must be one of {list(FILTER_READS)}, got {self.filter_reads!r}")
        if self.jerk_density is not None and not self.jerk_density > 0:
            raise ValueError(f"jerk_density must be None or > 0, got {self.jerk_density!r}")
        if self.controller_jerk_scale is not None and not self.controller_jerk_scale > 0:
            raise ValueError(f"controller_jerk_scale must be None or > 0, got {self.controller_jerk_scale!r}")
        for name in ("jerk_factor", "initial_velocity_std", "initial_acceleration_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")

    def density(self, quad: QuadrotorParams) -> float:
        if self.jerk_density is not None:
            return float(self.jerk_density)
        return self.jerk_factor * 2.0 * quad.gust_std**2 / quad.gust_time_constant

    def filters(self, mocap: MocapParams, dt: float, quad: QuadrotorParams) -> tuple["MocapKalman", ...]:
        """The filter's :class:`MocapKalman` (q: :meth:`density`), then, unless ``controller_jerk_scale`` is None,
        the controller's smoother (q scaled by it); ``dt`` lab s per tick."""
        q = self.density(quad)
        densities = [q] if self.controller_jerk_scale is None else [q, q * self.controller_jerk_scale]
        return tuple(MocapKalman(mocap, dt, density, self.initial_velocity_std, self.initial_acceleration_std)
                     for density in densities)


def filter_prefix(params: "EstimatorParams | None") -> str:
    """Key prefix the closed loop's filter reads: ``measured_``, ``estimated_`` or ``smoothed_``."""
    if params is None:
        return "measured_"
    return "smoothed_" if params.filter_reads == "smoothed" else "estimated_"


def controller_prefix(params: "EstimatorParams | None") -> str:
    """Key prefix the closed loop's controller reads: ``measured_`` or ``smoothed_``."""
    return "measured_" if params is None else "smoothed_"


class MocapKalman:
    """The filter for B vehicles (lab units): ``reset(position)``, then per tick ``update(measured)`` ->
    (position, velocity [B, 3], std [B, 2] 1σ) of now."""

    def __init__(self, mocap: MocapParams, dt: float, jerk_density: float, initial_velocity_std: float = 0.05,
                 initial_acceleration_std: float = 0.5):
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        if not jerk_density > 0:
            raise ValueError(f"jerk_density must be > 0, got {jerk_density!r}")
        self.mocap, self.dt, self.latency = mocap, float(dt), int(mocap.latency_ticks)
        self.prior = (initial_velocity_std**2, initial_acceleration_std**2)
        t = self.dt
        self.F = torch.tensor([[1.0, t, t * t / 2], [0.0, 1.0, t], [0.0, 0.0, 1.0]], dtype=F64)
        self.Q = jerk_density * torch.tensor([[t**5 / 20, t**4 / 8, t**3 / 6], [t**4 / 8, t**3 / 3, t**2 / 2],
                                              [t**3 / 6, t**2 / 2, t]], dtype=F64)
        self.x = None  # [B, 3 axes, 3 (p, v, a)], the state of the measured instant
        self.P = None  # [B, 3, 3], shared by the axes

    def _noise_variance(self, speed: torch.Tensor) -> torch.Tensor:
        return (self.mocap.position_std + self.mocap.position_std_per_speed * speed) ** 2

    def reset(self, position: torch.Tensor) -> None:
        """Start at the measured ``position`` [B, 3] lab m, hovering."""
        position = position.to(F64)
        B = position.shape[0]
        self.x = torch.zeros(B, 3, 3, dtype=F64)
        self.x[:, :, 0] = position
        r = self._noise_variance(torch.zeros(B, dtype=F64))
        self.P = torch.zeros(B, 3, 3, dtype=F64)
        self.P[:, 0, 0], self.P[:, 1, 1], self.P[:, 2, 2] = r, self.prior[0], self.prior[1]

    def _predict(self, x: torch.Tensor, P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return x @ self.F.T, self.F @ P @ self.F.T + self.Q

    def correct(self, measured: torch.Tensor) -> None:
        """Predict the measured instant, correct with ``measured`` [B, 3] lab m."""
        if self.x is None:
            self.reset(measured)
        else:
            self.x, self.P = self._predict(self.x, self.P)
        r = self._noise_variance(torch.linalg.vector_norm(self.x[:, :, 1], dim=-1))  # [B]
        s = self.P[:, 0, 0] + r
        gain = self.P[:, :, 0] / s[:, None]  # [B, 3]
        innovation = measured.to(F64) - self.x[:, :, 0]  # [B, 3 axes]
        self.x = self.x + innovation[:, :, None] * gain[:, None, :]
        self.P = self.P - gain[:, :, None] * self.P[:, None, 0, :]
        self.P = 0.5 * (self.P + self.P.transpose(1, 2))

    def estimate(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(position, velocity, std) of now."""
        x, P = self.x, self.P
        for _ in range(self.latency):  # the measurement is L ticks old: predict it to now
            x, P = self._predict(x, P)
        std = torch.stack([P[:, 0, 0], P[:, 1, 1]], -1).clamp_min(0.0).sqrt()
        return x[:, :, 0], x[:, :, 1], std

    def update(self, measured: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One tick: :meth:`correct` with ``measured`` [B, 3] lab m, then :meth:`estimate`."""
        self.correct(measured)
        return self.estimate()


class StateEstimator(GroupKeys, Transform):
    """Transform after ``LabLoop``: writes ``estimated_*`` and ``smoothed_*`` position, velocity [B, 3]
    space m, m/s and ``estimate_std`` [B, 2] (1σ of position, velocity). ``closed``: the smoothed estimate goes into
    the observation; ``group``: a team's agent group ([B, M, ...])."""

    def __init__(self, scale: LabScale, mocap: MocapParams, quad: QuadrotorParams,
                 params: EstimatorParams = EstimatorParams(), obs: str = "none", closed: bool = False,
                 group: str | None = None):
        super().__init__(in_keys=[], out_keys=list(ESTIMATE_SIZES) if group is None
                         else [(group, key) for key in ESTIMATE_SIZES])
        self.scale, self.closed, self.group = scale, bool(closed), group
        self.kalman, *smoother = params.filters(mocap, scale.lab_dt, quad)
        self.smoother = smoother[0] if smoother else None
        self._entries = observation_entries(obs)

    def _run(self, kalman: MocapKalman, measured: torch.Tensor, reset: bool):
        if reset:
            kalman.reset(measured)
            P = kalman.P
            return measured.to(F64), torch.zeros_like(measured, dtype=F64), torch.stack([P[:, 0, 0], P[:, 1, 1]], -1).sqrt()
        return kalman.update(measured)

    def _estimate(self, out: TensorDictBase, reset: bool) -> TensorDictBase:
        sensed = out[self._key("sensed_lab")]
        batch = sensed.shape[:-1]  # [B] or [B, M]: the filters run over the vehicles flattened
        measured = sensed[..., :3].reshape(-1, 3)
        position, velocity, std = self._run(self.kalman, measured, reset)
        space = self.scale.state_to_space(torch.cat([position, velocity], -1)).reshape(*batch, 6)
        factor = torch.tensor([self.scale.position_scale, self.scale.position_scale / self.scale.time_scale], dtype=F64)
        out.set(self._key("estimated_position"), space[..., :3])
        out.set(self._key("estimated_velocity"), space[..., 3:])
        out.set(self._key("estimate_std"), (std * factor).reshape(*batch, 2))
        if self.smoother is not None:
            smooth = self.scale.state_to_space(torch.cat(self._run(self.smoother, measured, reset)[:2], -1))
            smooth = smooth.reshape(*batch, 6)
        else:
            smooth = space
        out.set(self._key("smoothed_position"), smooth[..., :3])
        out.set(self._key("smoothed_velocity"), smooth[..., 3:])
        if self.closed:
            substitute_state(out, self._entries, smooth, self._key("observation"))
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._estimate(tensordict_reset, reset=True)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._estimate(next_tensordict, reset=False)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec if self.group is None else observation_spec[self.group]
        B, dev = spec.shape, observation_spec.device
        for key, size in ESTIMATE_SIZES.items():
            spec[key] = Unbounded(shape=(*B, size), dtype=F64, device=dev)
        return observation_spec
