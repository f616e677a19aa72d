"""Space frame (Hill's: x radial, y along-track, z cross-track) <-> lab frame (the aviary's, z up).

Axes map one to one, the chief at ``origin``; the scalings with S_p, S_t: docs/lab.md#space--lab-scaling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

LAB_RATE_HZ = 50.0  # the lab loop (docs/lab.md)


def _positive(name: str, value: float) -> float:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class LabScale:
    """The space <-> lab map of one experiment."""

    position_scale: float  # S_p, space m per lab m (> 0)
    time_scale: float  # S_t, space s per lab s (> 0)
    origin: tuple[float, float, float] = (0.0, 0.0, 1.5)  # the chief's lab position, m
    rate_hz: float = LAB_RATE_HZ  # ticks per lab s (> 0)

    def __post_init__(self):
        for name in ("position_scale", "time_scale", "rate_hz"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        origin = tuple(float(o) for o in self.origin)
        if len(origin) != 3 or not all(math.isfinite(o) for o in origin):
            raise ValueError(f"origin must be 3 finite numbers (lab m), got {self.origin!r}")
        object.__setattr__(self, "origin", origin)

    @property
    def lab_dt(self) -> float:
        """Lab s per tick (0.02 s at 50 Hz)."""
        return 1.0 / self.rate_hz

    @property
    def space_dt(self) -> float:
        """Space s per tick: S_t / rate (0.2 s at S_t = 10)."""
        return self.time_scale / self.rate_hz

    def time_to_lab(self, t_space):
        """Lab time s of a space time s; tensors or floats."""
        return t_space / self.time_scale

    def time_to_space(self, t_lab):
        """Space time s of a lab time s; tensors or floats."""
        return t_lab * self.time_scale

    def _origin(self, like: torch.Tensor) -> torch.Tensor:
        return torch.tensor(self.origin, dtype=like.dtype, device=like.device)

    def position_to_lab(self, position: torch.Tensor) -> torch.Tensor:
        """[..., 3] lab m from [..., 3] space m."""
        return self._origin(position) + position / self.position_scale

    def position_to_space(self, position: torch.Tensor) -> torch.Tensor:
        """[..., 3] space m from [..., 3] lab m."""
        return (position - self._origin(position)) * self.position_scale

    def velocity_to_lab(self, velocity: torch.Tensor) -> torch.Tensor:
        """[..., 3] lab m/s from [..., 3] space m/s."""
        return velocity * (self.time_scale / self.position_scale)

    def velocity_to_space(self, velocity: torch.Tensor) -> torch.Tensor:
        """[..., 3] space m/s from [..., 3] lab m/s."""
        return velocity * (self.position_scale / self.time_scale)

    def acceleration_to_lab(self, acceleration: torch.Tensor) -> torch.Tensor:
        """[..., 3] lab m/s^2 from [..., 3] space m/s^2."""
        return acceleration * (self.time_scale**2 / self.position_scale)

    def acceleration_to_space(self, acceleration: torch.Tensor) -> torch.Tensor:
        """[..., 3] space m/s^2 from [..., 3] lab m/s^2."""
        return acceleration * (self.position_scale / self.time_scale**2)

    def state_to_lab(self, state: torch.Tensor) -> torch.Tensor:
        """[..., 6] lab (position m, velocity m/s) from a [..., 6] space state."""
        return torch.cat([self.position_to_lab(state[..., :3]), self.velocity_to_lab(state[..., 3:])], -1)

    def state_to_space(self, state: torch.Tensor) -> torch.Tensor:
        """[..., 6] space state from a [..., 6] lab (position m, velocity m/s)."""
        return torch.cat([self.position_to_space(state[..., :3]), self.velocity_to_space(state[..., 3:])], -1)
