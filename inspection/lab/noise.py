"""``LabNoise``: the state a controller and the RTA see in the lab's closed loop, drawn at each env step.

Relative to the simulated deputy (lab units, then positions × S_p, velocities × S_p / S_t):
- the tracking deviation, per axis std ``tracking_position_std``, ``tracking_velocity_std``, drawn at each step;
- the latency of ``latency_ticks`` ticks τ, to first order p − v τ;
- the motion-capture noise: p̂ = p + e₁, velocity (p̂ − p̂_prev) / δ with δ one tick in space s and e₀, e₁
  independent of std S_p (σ_static + σ_per_speed ‖v_lab‖).

Reads ``position``, ``velocity`` [B, 3] space m, m/s; writes float64 ``measured_position``, ``measured_velocity``
[B, 3] and, unless ``observation_key`` is None, into the observation (place it before ``observation_norm``). A
team's keys sit under the group [B, M, ...], each deputy drawn on its own and only its own entries replaced (the
teammates' relative ones stay the simulation's). The env's state is untouched. Why: docs/lab.md.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs.transforms import Transform

from inspection.constants import GROUP
from inspection.lab.frames import LAB_RATE_HZ, LabScale
from inspection.lab.loop import entries_by_size, measured_spec, substitute_own_state
from inspection.lab.mocap import MocapParams


class LabNoise(Transform):
    """The module's transform; stds in lab m, m/s (``position_std_per_speed`` m per m/s); ``seed`` None:
    nondeterministic."""

    def __init__(self, position_scale: float = 65.0, time_scale: float = 10.0, tracking_position_std: float = 5.3e-3,
                 tracking_velocity_std: float = 9.1e-3, position_std: float = MocapParams.position_std,
                 position_std_per_speed: float = MocapParams.position_std_per_speed,
                 latency_ticks: int = MocapParams.latency_ticks, rate_hz: float = LAB_RATE_HZ,
                 observation_key: str | None = "observation", seed: int | None = None):
        super().__init__(in_keys=["position", "velocity"], out_keys=["measured_position", "measured_velocity"])
        self.scale = LabScale(position_scale, time_scale, rate_hz=rate_hz)
        self.mocap = MocapParams(position_std, position_std_per_speed, latency_ticks)
        for name, value in (("tracking_position_std", tracking_position_std),
                            ("tracking_velocity_std", tracking_velocity_std)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        self.tracking_position_std = float(tracking_position_std)
        self.tracking_velocity_std = float(tracking_velocity_std)
        self.observation_key = observation_key
        self._entries = entries_by_size()
        self.generator = torch.Generator()
        self.generator.manual_seed(torch.seed() % 2**63 if seed is None else int(seed))

    def measure(self, position: torch.Tensor, velocity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """True (position, velocity) [..., 3] -> measured, space m, m/s."""
        s, S_p = self.scale, self.scale.position_scale
        position, velocity = position.to(torch.float64), velocity.to(torch.float64)

        def normal():
            return torch.randn(position.shape, dtype=torch.float64, device=position.device, generator=self.generator)

        latency = self.mocap.latency_ticks * s.space_dt
        speed_lab = s.velocity_to_lab(velocity).norm(dim=-1, keepdim=True)
        mocap_std = S_p * (self.mocap.position_std + self.mocap.position_std_per_speed * speed_lab)
        tracked_position = position - velocity * latency + S_p * self.tracking_position_std * normal()
        tracked_velocity = velocity + s.velocity_to_space(self.tracking_velocity_std * normal())
        e_now, e_before = mocap_std * normal(), mocap_std * normal()
        return tracked_position + e_now, tracked_velocity + (e_now - e_before) / s.space_dt

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        team = GROUP in next_tensordict.keys()
        key = (lambda k: (GROUP, k)) if team else (lambda k: k)  # noqa: E731
        position, velocity = self.measure(next_tensordict[key("position")], next_tensordict[key("velocity")])
        next_tensordict.set(key("measured_position"), position)
        next_tensordict.set(key("measured_velocity"), velocity)
        if self.observation_key is not None:
            substitute_own_state(next_tensordict, self._entries, torch.cat([position, velocity], -1),
                                 key(self.observation_key), team)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        measured_spec(self, observation_spec)
        return observation_spec
