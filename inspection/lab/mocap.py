"""Motion capture (our model of docs/lab.md's proxies), tensors float64 ``[..., 3]`` lab m, m/s.

At tick k: p̂_k = p_{k − latency_ticks} + white Gaussian noise per axis of std position_std + position_std_per_speed
· ‖v‖; velocity (p̂_k − p̂_{k−1}) / dt. Before the first tick the vehicle hovered at its start: the first velocity is
noise only.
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
    """A motion capture for a batch: ``reset(position)``, then per tick ``measure(position, velocity)``."""

    def __init__(self, params: MocapParams = MocapParams(), dt: float = 0.02, generator: torch.Generator | None = None):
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
        """Partial reset: where ``mask`` [B], take ``other``'s latency buffer and last measurement."""
        m = mask[:, None]
        history = [(torch.where(m, p_other, p), torch.where(m, v_other, v))
                   for (p_other, v_other), (p, v) in zip(other._history, self._history)]
        self._history.clear()
        self._history.extend(history)
        self._previous = torch.where(m, other._previous, self._previous)
