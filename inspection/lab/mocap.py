"""Motion capture: noisy, late positions, and velocities from their differences.

Model (docs/lab.md publishes only proxies: ≈ 0.15 mm static and < 2 mm dynamic error, 8–26 ms latency):
- the measurement at tick k is the true position of tick k − latency_ticks plus white Gaussian noise,
  per axis, of std  position_std + position_std_per_speed · ‖v‖  (markers blur when moving);
- the measured velocity is the backward difference of consecutive measured positions over one tick,
  (p̂_k − p̂_{k−1}) / dt, so its noise is about √2 σ / dt: ≈ 10 mm/s at rest, ≈ 80 mm/s at 1 m/s,
  far noisier than the position (the paper's "much noisier" relative speed).

Defaults (``MocapParams``, their one definition: ``conf/lab/default.yaml`` and ``conf/lab_noise/on.yaml`` leave
them out): position_std 0.15 mm, position_std_per_speed 1 mm per m/s (so
≈ 1.8 mm mean 3-D error at 1 m/s), latency 1 tick = 20 ms at 50 Hz (inside 8–26 ms).
Before the first tick the vehicle is taken to have hovered at its initial position (the buffer is
filled with it), so the first velocity is noise only. Tensors float64, ``[..., 3]`` lab m, m/s.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class MocapParams:
    """Motion-capture constants (lab units)."""

    position_std: float = 0.15e-3  # m, per axis, at rest
    position_std_per_speed: float = 1.0e-3  # m per (m/s), added std when moving
    latency_ticks: int = 1  # ticks of the lab loop (1 tick = 20 ms at 50 Hz)

    def __post_init__(self):
        if not (self.position_std >= 0 and self.position_std_per_speed >= 0):
            raise ValueError(f"noise stds must be >= 0, got position_std={self.position_std!r}, "
                             f"position_std_per_speed={self.position_std_per_speed!r}")
        if not (isinstance(self.latency_ticks, int) and self.latency_ticks >= 0):
            raise ValueError(f"latency_ticks must be an integer >= 0, got {self.latency_ticks!r}")


class MotionCapture:
    """One motion-capture system for a batch of vehicles, sampled once per lab tick.

    ``reset(position)`` then, every tick, ``measure(position, velocity) -> (position, velocity)``;
    ``take(other, mask)`` restarts some vehicles of the batch from another system's state.
    """

    def __init__(self, params: MocapParams = MocapParams(), dt: float = 0.02,
                 generator: torch.Generator | None = None):
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        self.params, self.dt, self.generator = params, float(dt), generator
        self._history: deque = deque(maxlen=params.latency_ticks + 1)
        self._previous: torch.Tensor | None = None

    def _noisy(self, position: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        std = self.params.position_std + self.params.position_std_per_speed * velocity.norm(dim=-1, keepdim=True)
        noise = torch.randn(position.shape, dtype=position.dtype, device=position.device, generator=self.generator)
        return position + std * noise

    def reset(self, position: torch.Tensor, velocity: torch.Tensor | None = None) -> None:
        """Start at true ``position`` [..., 3] m (``velocity`` [..., 3], default 0)."""
        position = position.to(torch.float64)
        velocity = torch.zeros_like(position) if velocity is None else velocity.to(torch.float64)
        self._history.clear()
        for _ in range(self.params.latency_ticks + 1):
            self._history.append((position, velocity))
        self._previous = self._noisy(position, velocity)

    def measure(self, position: torch.Tensor, velocity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """This tick's measured (position [..., 3] m, velocity [..., 3] m/s) from the true state."""
        if self._previous is None:
            self.reset(position, velocity)
        self._history.append((position.to(torch.float64), velocity.to(torch.float64)))
        measured = self._noisy(*self._history[0])
        velocity_measured = (measured - self._previous) / self.dt
        self._previous = measured
        return measured, velocity_measured

    def take(self, other: MotionCapture, mask: torch.Tensor) -> None:
        """Where ``mask`` [B] (bool) is true, take ``other``'s state for vehicle b: its latency buffer (the true
        positions and velocities of the last ``latency_ticks`` + 1 ticks, lab m, m/s) and its last measured
        position (lab m, what the next velocity differences against); elsewhere keep this one's. Both systems
        track the same batch [B, 3] with the same ``latency_ticks`` (the partial reset of a batch of vehicles)."""
        m = mask[:, None]
        history = [(torch.where(m, p_other, p), torch.where(m, v_other, v))
                   for (p_other, v_other), (p, v) in zip(other._history, self._history)]
        self._history.clear()
        self._history.extend(history)
        self._previous = torch.where(m, other._previous, self._previous)
