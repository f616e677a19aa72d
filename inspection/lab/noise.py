"""``LabNoise``: the state a controller and the RTA see in the lab's closed loop, for any env step.

The lab's closed loop (docs/lab.md) feeds the NNC and the RTA the quadrotor's motion-capture state converted
to the space frame. Relative to the simulated deputy that state is off by (lab units, then scaled):
- the quadrotor's tracking deviation: position std ``tracking_position_std`` and velocity std
  ``tracking_velocity_std`` per axis (defaults 5.3 mm, 9.1 mm/s: our quadrotor model hovering in its
  gusts, ``quadrotor.py``), drawn independently at each env step (one 10 s training step is ≥ 0.5 lab s,
  about the gusts' 1 s correlation time, so the draws are nearly independent there);
- the motion-capture latency, ``latency_ticks`` lab ticks = latency_ticks · S_t / rate space s:
  the state is taken that much earlier, to first order p − v τ (the CW acceleration over τ ≤ 1 s is
  below 1 mm);
- the motion-capture noise: measured position p̂ = p + e₁, velocity (p̂ − p̂_prev) / δ with δ = one tick
  in space s and e₀, e₁ independent with std S_p (σ_static + σ_per_speed ‖v_lab‖) (``mocap.py``).
Scaled to space: positions × S_p, velocities × S_p / S_t. At the defaults and S_p = 65, S_t = 10 the
measured position is off by ≈ 0.35 m per axis and the velocity by ≈ 0.09 m/s per axis (the training
env's velocities are a few tenths of m/s: the paper's "much noisier" relative speed).

The transform reads the true ``position`` and ``velocity`` [B, 3] (space m, m/s), writes
``measured_position`` and ``measured_velocity`` [B, 3] (float64, declared in the observation spec) and,
unless ``observation_key`` is None, puts them, docs/observations_and_reward.md-scaled, into the position and velocity entries of the
``observation``: put it *before* the float32 cast (``observation_norm``) in the ``Compose``, and point ``SafetyFilter``'s state keys at
the measured ones to filter on what the lab would see. The env's own ``position``/``velocity`` are untouched,
so the dynamics, the points and the metrics stay those of the true state.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from inspection.task import OBSERVATIONS, observation_entries, observation_size
from inspection.lab.frames import LAB_RATE_HZ, LabScale
from inspection.lab.mocap import MocapParams


class LabNoise(Transform):
    """See the module docstring. Args (lab units unless said):

    position_scale, time_scale: S_p, S_t of the emulated experiment (default: experiments 1–3).
    tracking_position_std: m. tracking_velocity_std: m/s. position_std: m (mocap, at rest).
    position_std_per_speed: m per m/s. latency_ticks: ticks of ``rate_hz``.
    observation_key: the raw observation whose first six entries to overwrite, or None.
    seed: of the transform's own generator (None: nondeterministic).
    """

    def __init__(
        self,
        position_scale: float = 65.0,
        time_scale: float = 10.0,
        tracking_position_std: float = 5.3e-3,
        tracking_velocity_std: float = 9.1e-3,
        position_std: float = MocapParams.position_std,
        position_std_per_speed: float = MocapParams.position_std_per_speed,
        latency_ticks: int = MocapParams.latency_ticks,
        rate_hz: float = LAB_RATE_HZ,
        observation_key: str | None = "observation",
        seed: int | None = None,
    ):
        super().__init__(in_keys=["position", "velocity"], out_keys=["measured_position", "measured_velocity"])
        self.scale = LabScale(position_scale, time_scale, rate_hz=rate_hz)
        self.mocap = MocapParams(position_std, position_std_per_speed, latency_ticks)  # validates them
        for name, value in (("tracking_position_std", tracking_position_std),
                            ("tracking_velocity_std", tracking_velocity_std)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        self.tracking_position_std = float(tracking_position_std)
        self.tracking_velocity_std = float(tracking_velocity_std)
        self.observation_key = observation_key
        # per observation size, the entries of the position and velocity features (the variants' layouts)
        self._entries = {}
        for variant in OBSERVATIONS:
            self._entries.setdefault(observation_size(variant), observation_entries(variant))
        self.generator = torch.Generator()
        self.generator.manual_seed(torch.seed() % 2**63 if seed is None else int(seed))

    def measure(self, position: torch.Tensor, velocity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Measured (position [..., 3] m, velocity [..., 3] m/s) in space units from the true ones."""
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
        position, velocity = self.measure(next_tensordict["position"], next_tensordict["velocity"])
        next_tensordict.set("measured_position", position)
        next_tensordict.set("measured_velocity", velocity)
        if self.observation_key is not None:
            # The env's observation is docs/observations_and_reward.md-scaled: scale the measured state the same
            # way, into the entries of the position and velocity features (their place in the variant's layout)
            observation = next_tensordict[self.observation_key].clone()
            for key, value in (("position", position), ("velocity", velocity)):
                if key in self._entries.get(observation.shape[-1], {}):
                    entries, factor = self._entries[observation.shape[-1]][key]
                    observation[..., entries] = (value * factor).to(observation.dtype)
            next_tensordict.set(self.observation_key, observation)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        reference = observation_spec["position"]
        for key in self.out_keys:
            observation_spec[key] = Unbounded(shape=reference.shape, dtype=torch.float64, device=reference.device)
        return observation_spec
