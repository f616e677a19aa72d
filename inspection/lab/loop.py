"""``LabLoop``: the quadrotor, the lab RTA and the motion capture around the env at the lab tick, a torchrl transform.

Placed before the ``SafetyFilter`` (docs/lab.md#the-50-hz-loop). Writes, for the next tick, ``measured_position`` /
``measured_velocity`` [B, 3] (space m, m/s), ``sensed_lab``, ``quadrotor_lab`` [B, 6] (lab m, m/s), and the
transition's ``lab_reference`` [B, 6], ``lab_acceleration_desired``, ``lab_acceleration`` [B, 3] (lab m/s²),
``lab_rta_intervened``, ``lab_rta_infeasible`` [B, 1]; with ``group`` each under the group, [B, M, ...].
``closed=True`` also puts the measured state into the observation. At reset the quadrotor hovers at the scaled
start state.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs.transforms import Transform

from inspection import dynamics
from inspection.constants import GROUP
from inspection.task import OBSERVATIONS, observation_entries, observation_size
from inspection.lab import quadrotor
from inspection.lab.frames import LabScale
from inspection.lab.lab_rta import LabRTA
from inspection.lab.mocap import MotionCapture

F64 = torch.float64
# key: its last dimension, float64 (the lab RTA's flags: bool); the state for the next tick, then the transition's
STATE_SIZES = {"measured_position": 3, "measured_velocity": 3, "sensed_lab": 6, "quadrotor_lab": 6}
TRANSITION_SIZES = {"lab_reference": 6, "lab_acceleration_desired": 3, "lab_acceleration": 3, "lab_rta_intervened": 1,
                    "lab_rta_infeasible": 1}
FLAGS = ("lab_rta_intervened", "lab_rta_infeasible")


def lab_reference(state: torch.Tensor, thrust: torch.Tensor, scale: LabScale, A: torch.Tensor,
                  B: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Setpoint for the deputy at ``state`` [..., 6] (space m, m/s) under ``thrust`` [..., 3] N: reference
    [..., 6] lab m, m/s, and feedforward (A x + B u)[3:] [..., 3] lab m/s²."""
    reference = scale.state_to_lab(state)
    acceleration = scale.acceleration_to_lab((state @ A.T + thrust @ B.T)[..., 3:])
    return reference, acceleration


class LabTick(NamedTuple):
    """What one lab tick did (lab units, ``[..., 3]``)."""

    vehicle: quadrotor.QuadrotorState  # the quadrotor after the tick
    measured: tuple[torch.Tensor, torch.Tensor]  # the motion capture's (position m, velocity m/s) after it
    command: torch.Tensor  # the position loop's acceleration, m/s²
    rta: dict | None  # the lab RTA's output (``acceleration``, ``intervened``, ``infeasible``); None without one


def lab_tick(vehicle: quadrotor.QuadrotorState, measured: tuple[torch.Tensor, torch.Tensor],
             reference: torch.Tensor, reference_acceleration: torch.Tensor, lab, mocap: MotionCapture, dt: float,
             generator: torch.Generator, lab_rta=None) -> LabTick:
    """One tick of ``dt`` lab s toward ``reference`` [..., 6] with feedforward ``reference_acceleration``
    [..., 3]: position loop on ``lab.feedback``'s state, ``lab_rta`` (None: none), flight, then ``mocap``."""
    if lab.feedback == "measured":
        position, velocity = measured
    else:
        position, velocity = vehicle.position, vehicle.velocity
    command = quadrotor.tracking_acceleration(position, velocity, reference[..., :3], reference[..., 3:],
                                              reference_acceleration, lab.quadrotor)
    rta = None if lab_rta is None else lab_rta(position, velocity, command)
    vehicle = quadrotor.step(vehicle, command if rta is None else rta["acceleration"], dt, lab.quadrotor, generator)
    return LabTick(vehicle, mocap.measure(vehicle.position, vehicle.velocity), command, rta)


def substitute_state(out: TensorDictBase, entries: dict, state: torch.Tensor, key="observation") -> None:
    """``out`` with ``state`` [..., 6] space m, m/s in its observation, scaled as the env's own."""
    observation = out[key].clone()
    for name, value in (("position", state[..., :3]), ("velocity", state[..., 3:])):
        if name in entries:
            index, factor = entries[name]
            observation[..., index] = (value * factor).to(observation.dtype)
    out.set(key, observation)


def entries_by_size() -> dict[int, dict]:
    """Every observation variant's :func:`inspection.task.observation_entries`, by its vector's length."""
    entries = {}
    for variant in OBSERVATIONS:
        entries.setdefault(observation_size(variant), observation_entries(variant))
    return entries


def substitute_own_state(out: TensorDictBase, entries: dict, state: torch.Tensor, key, team: bool) -> None:
    """:func:`substitute_state` with the ``entries`` (:func:`entries_by_size`'s) of the variant the observation's
    length names (none: it stays); a team's ``state`` [B, M, 6] goes only into each deputy's own entries (its own
    vector comes first, then 6 per teammate)."""
    teammates = 6 * (state.shape[-2] - 1) if team else 0
    substitute_state(out, entries.get(out[key].shape[-1] - teammates, {}), state, key)


def measured_spec(transform: Transform, observation_spec: Composite) -> Composite:
    """Float64 ``measured_position``, ``measured_velocity`` shaped as ``position`` into ``observation_spec``
    (a team's: under the group, and ``transform``'s keys moved there); returns the spec they went into."""
    team = GROUP in observation_spec.keys()
    spec = observation_spec[GROUP] if team else observation_spec
    reference = spec["position"]
    for key in ("measured_position", "measured_velocity"):
        spec[key] = Unbounded(shape=reference.shape, dtype=F64, device=reference.device)
    if team:  # the keys torchrl checks a step's output against
        transform.in_keys = [(GROUP, "position"), (GROUP, "velocity")]
        transform.out_keys = [(GROUP, k if isinstance(k, str) else k[-1]) for k in transform.out_keys]
    return spec


class GroupKeys:
    """``self._key(name)``: ``name`` at the root, or under ``self.group`` (a team's agent group) unless None."""

    def _key(self, key: str):
        return key if self.group is None else (self.group, key)


class LabLoop(GroupKeys, Transform):
    """The module's transform: ``lab`` a ``LabSetup``, ``generator`` the noise and gust stream, ``group`` a
    team's agent group (None: root keys)."""

    def __init__(self, scale: LabScale, lab, generator: torch.Generator, obs: str = "none", closed: bool = False,
                 group: str | None = None):
        keys = (*STATE_SIZES, *TRANSITION_SIZES)
        super().__init__(in_keys=[], out_keys=list(keys) if group is None else [(group, k) for k in keys])
        self.group = group
        self.scale, self.lab, self.generator, self.closed = scale, lab, generator, bool(closed)
        self.lab_rta = LabRTA(lab.lab_rta, team=group is not None)
        self.mocap = MotionCapture(lab.mocap, scale.lab_dt, generator)
        self.A, self.B = dynamics.cw_matrices()
        self._entries = observation_entries(obs)
        self.vehicle = None
        self._sensed = None

    def _write_state(self, out: TensorDictBase) -> TensorDictBase:
        position, velocity = self._sensed
        sensed_lab = torch.cat([position, velocity], -1)
        sensed = self.scale.state_to_space(sensed_lab)
        out.set(self._key("measured_position"), sensed[..., :3])
        out.set(self._key("measured_velocity"), sensed[..., 3:])
        out.set(self._key("sensed_lab"), sensed_lab)
        out.set(self._key("quadrotor_lab"), torch.cat([self.vehicle.position, self.vehicle.velocity], -1))
        if self.closed:
            substitute_state(out, self._entries, sensed, self._key("observation"))
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        state = torch.cat([tensordict_reset[self._key("position")], tensordict_reset[self._key("velocity")]], -1)
        start = self.scale.state_to_lab(state)
        self.vehicle = quadrotor.hover(start[..., :3], start[..., 3:])
        self.mocap.reset(self.vehicle.position, self.vehicle.velocity)
        self._sensed = self.mocap.measure(self.vehicle.position, self.vehicle.velocity)
        shape = state.shape[:-1]  # [B] or [B, M]
        for key, size in TRANSITION_SIZES.items():
            tensordict_reset.set(self._key(key), torch.zeros(*shape, size, dtype=torch.bool if key in FLAGS else F64))
        return self._write_state(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        thrust = dynamics.clip_thrust(tensordict[self._key("action")].to(F64))  # what the deputy received
        nxt = torch.cat([next_tensordict[self._key("position")], next_tensordict[self._key("velocity")]], -1)
        reference, reference_acceleration = lab_reference(nxt, thrust, self.scale, self.A, self.B)
        tick = lab_tick(self.vehicle, self._sensed, reference, reference_acceleration, self.lab, self.mocap,
                        self.scale.lab_dt, self.generator, self.lab_rta)
        self.vehicle, self._sensed = tick.vehicle, tick.measured
        next_tensordict.set(self._key("lab_reference"), reference)
        next_tensordict.set(self._key("lab_acceleration_desired"), tick.command)
        next_tensordict.set(self._key("lab_acceleration"), tick.rta["acceleration"])
        next_tensordict.set(self._key("lab_rta_intervened"), tick.rta["intervened"].unsqueeze(-1))
        next_tensordict.set(self._key("lab_rta_infeasible"), tick.rta["infeasible"].unsqueeze(-1))
        return self._write_state(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec if self.group is None else observation_spec[self.group]
        B, dev = spec.shape, observation_spec.device
        for key, size in {**STATE_SIZES, **TRANSITION_SIZES}.items():
            if key in FLAGS:
                spec[key] = Binary(n=1, shape=(*B, 1), dtype=torch.bool, device=dev)
            else:
                spec[key] = Unbounded(shape=(*B, size), dtype=F64, device=dev)
        return observation_spec
