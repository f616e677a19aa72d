"""``LabInTheLoop``: the lab's closed loop flown under every env step, for robust training and evaluation.

Under one env step of ``dt`` space s it flies ``dt / space_dt`` lab ticks (``loop.lab_tick``) on the deputy's exact
reference (start state and held thrust, CW propagated), with the motion capture and, with ``estimator``, both
Kalman filters, carried across steps and restarted where an env is reset. Writes ``measured_position`` /
``measured_velocity`` [B, 3] (space m, m/s: the filter's state), ``estimate_std`` [B, 2] (with the estimator) and
the controller's state into the observation. A team's B·M quadrotors fly as one batch, keys under the group
[B, M, ...], only each deputy's own observation entries replaced (as ``LabNoise``).
Why: docs/lab.md#training-in-the-loop-lab_noiseclosed_loop-our-addition.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from inspection import dynamics
from inspection.constants import GROUP
from inspection.lab import quadrotor
from inspection.lab.estimator import EstimatorParams, MocapKalman
from inspection.lab.frames import LabScale
from inspection.lab.lab_rta import LabRTA
from inspection.lab.loop import GroupKeys, entries_by_size, lab_reference, lab_tick, measured_spec, substitute_own_state
from inspection.lab.mocap import MotionCapture
from inspection.lab.setup import LabSetup

F64 = torch.float64


class LabInTheLoop(GroupKeys, Transform):
    """The module's transform. ``lab``: the ``lab`` group's constants; ``env_dt``: the env's step in space s
    (None: the base env's), whole ticks; ``observation_key``: gets the controller's state (None: keys only);
    ``lab_rta``: off by default; ``seed`` None: nondeterministic."""

    def __init__(self, position_scale: float = 65.0, time_scale: float = 10.0, estimator: bool = True,
                 estimator_params: Mapping | None = None, lab: Mapping | None = None, lab_rta: bool = False,
                 env_dt: float | None = None, observation_key: str | None = "observation", seed: int | None = None):
        self.estimator = bool(estimator)
        out_keys = ["measured_position", "measured_velocity"] + (["estimate_std"] if self.estimator else [])
        super().__init__(in_keys=["position", "velocity"], out_keys=out_keys)
        self.lab = LabSetup.from_config(dict(lab or {}))
        self.scale = LabScale(position_scale, time_scale, origin=self.lab.origin, rate_hz=self.lab.rate_hz)
        self.params = EstimatorParams(**dict(estimator_params or {}))
        if env_dt is not None and not (isinstance(env_dt, (int, float)) and math.isfinite(env_dt) and env_dt > 0):
            raise ValueError(f"env_dt must be None or a number of space seconds > 0, got {env_dt!r}")
        self.env_dt = None if env_dt is None else float(env_dt)
        self._lab_rta_on, self.lab_rta = bool(lab_rta), None  # LabRTA, built at the first reset (a team's or not)
        self.observation_key = observation_key
        self._entries = entries_by_size()
        self.generator = torch.Generator()
        self.generator.manual_seed(torch.seed() % 2**63 if seed is None else int(seed))
        self.A, self.B = dynamics.cw_matrices()
        self._propagation = None  # (Phi [N, 6, 6], Gamma [N, 6, 3]) from the step's start to each tick
        self.vehicle = self.mocap = None
        self.filters = None  # (the filter's Kalman, the controller's) with the estimator
        self._estimates = None  # per filter: (position, velocity, std) of the step's last tick, lab units
        self.group, self._shape = None, None  # GROUP on a team env; the deputies' batch shape, [B] or [B, M]

    def _flat(self, tensordict: TensorDictBase, name: str) -> torch.Tensor:
        """``name`` [B, n] or [B, M, n] -> float64 [B·M, n]."""
        value = tensordict[self._key(name)]
        return value.reshape(-1, value.shape[-1]).to(F64)

    def _paired_lab_rta(self, position, velocity, command) -> dict:
        """The lab RTA on the flat batch [N, 3], a team's as [B, M, 3]."""
        out = self.lab_rta(*(x.reshape(*self._shape, 3) for x in (position, velocity, command)))
        return {**out, "acceleration": out["acceleration"].reshape(command.shape)}

    def ticks(self) -> int:
        """Lab ticks per env step."""
        dt = self.env_dt if self.env_dt is not None else float(self.parent.base_env.dt)
        ticks = dt / self.scale.space_dt
        if not (ticks >= 1 and abs(ticks - round(ticks)) < 1e-9 * ticks):
            raise ValueError(f"the env step of {dt} space s is not a whole number of lab ticks of "
                             f"{self.scale.space_dt} space s (S_t / rate_hz); choose time_scale or rate_hz to fit")
        return int(round(ticks))

    def _tick_propagation(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._propagation is None:
            n, h = self.ticks(), self.scale.space_dt
            matrices = [dynamics.zoh_matrices(j * h, dtype=F64) for j in range(1, n + 1)]
            self._propagation = (torch.stack([m[0] for m in matrices]), torch.stack([m[1] for m in matrices]))
        return self._propagation

    def _new_filters(self, measured: torch.Tensor) -> tuple[MocapKalman, ...]:
        filters = self.params.filters(self.lab.mocap, self.scale.lab_dt, self.lab.quadrotor)
        for kalman in filters:
            kalman.reset(measured)
        return filters

    def _start(self, start_lab: torch.Tensor, mask: torch.Tensor | None) -> None:
        """(Re)start vehicles where ``mask`` [B] (None: all), hovering at ``start_lab`` [B, 6]."""
        fresh = quadrotor.hover(start_lab[:, :3], start_lab[:, 3:])
        mocap = MotionCapture(self.lab.mocap, self.scale.lab_dt, self.generator)
        mocap.reset(fresh.position, fresh.velocity)
        last = mocap.measure(fresh.position, fresh.velocity)  # measured once at the start, as LabLoop does
        measured = last[0]
        if mask is None or self.vehicle is None or mask.all():
            self.vehicle, self.mocap, self._last = fresh, mocap, last
            self.filters = self._new_filters(measured) if self.estimator else None
            return
        m = mask[:, None]
        self.vehicle = quadrotor.QuadrotorState(*(torch.where(m, f, o) for f, o in zip(fresh, self.vehicle)))
        self.mocap.take(mocap, mask)
        self._last = tuple(torch.where(m, f, o) for f, o in zip(last, self._last))
        if self.estimator:
            mm = mask[:, None, None]
            for old, new in zip(self.filters, self._new_filters(measured)):
                old.x, old.P = torch.where(mm, new.x, old.x), torch.where(mm, new.P, old.P)

    def _fly(self, start: torch.Tensor, thrust: torch.Tensor) -> None:
        """The step's ticks from the true start state [B, 6] (space) with ``thrust`` [B, 3] N held."""
        Phi, Gamma = self._tick_propagation()
        states = torch.einsum("nij,bj->nbi", Phi, start) + torch.einsum("nij,bj->nbi", Gamma, thrust)  # [N, B, 6]
        references, accelerations = lab_reference(states, thrust, self.scale, self.A, self.B)
        for reference, acceleration in zip(references, accelerations):
            tick = lab_tick(self.vehicle, self._last, reference, acceleration, self.lab, self.mocap, self.scale.lab_dt,
                            self.generator, None if self.lab_rta is None else self._paired_lab_rta)
            self.vehicle, self._last = tick.vehicle, tick.measured
            if self.estimator:
                for kalman in self.filters:
                    kalman.correct(self._last[0])
        if self.estimator:  # only the step's last tick is seen
            self._estimates = [kalman.estimate() for kalman in self.filters]

    def _write(self, out: TensorDictBase) -> TensorDictBase:
        shape = self._shape
        if self.estimator:
            position, velocity, std = self._estimates[0]
            filtered = self.scale.state_to_space(torch.cat([position, velocity], -1))
            controller = self.scale.state_to_space(torch.cat(self._estimates[-1][:2], -1))
            factor = torch.tensor([self.scale.position_scale, self.scale.position_scale / self.scale.time_scale],
                                  dtype=F64)
            out.set(self._key("estimate_std"), (std * factor).reshape(*shape, 2))
        else:
            filtered = controller = self.scale.state_to_space(torch.cat(self._last, -1))
        out.set(self._key("measured_position"), filtered[:, :3].reshape(*shape, 3))
        out.set(self._key("measured_velocity"), filtered[:, 3:].reshape(*shape, 3))
        if self.observation_key is not None:
            substitute_own_state(out, self._entries, controller.reshape(*shape, 6), self._key(self.observation_key),
                                 self.group is not None)
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._tick_propagation()  # a step that is no whole number of ticks is refused here, before any step
        self.group = GROUP if GROUP in tensordict_reset.keys() else None
        self._shape = tensordict_reset[self._key("position")].shape[:-1]
        if self.lab_rta is None and self._lab_rta_on:  # a team's quadrotors are kept apart too (M > 1)
            self.lab_rta = LabRTA(self.lab.lab_rta, team=self.group is not None and self._shape[-1] > 1)
        start = torch.cat([self._flat(tensordict_reset, "position"), self._flat(tensordict_reset, "velocity")], -1)
        mask = None  # per env [B], from the root's or the group's flags, then per vehicle [B·M]
        for key in ("_reset", (GROUP, "_reset")):
            flags = None if tensordict is None else tensordict.get(key, None)
            if flags is not None:
                flags = flags.reshape(self._shape[0], -1).any(-1)
                mask = flags if mask is None else mask | flags
        if mask is not None:
            mask = mask.repeat_interleave(start.shape[0] // self._shape[0])
        self._start(self.scale.state_to_lab(start), mask)
        if self.estimator:  # at a start the estimate is the measured position, at rest (StateEstimator's)
            lab = self._last[0]
            zeros = torch.zeros_like(lab)
            fresh = [(lab, zeros, torch.stack([k.P[:, 0, 0], k.P[:, 1, 1]], -1).sqrt()) for k in self.filters]
            if mask is not None and self._estimates is not None and not mask.all():
                m = mask[:, None]
                fresh = [tuple(torch.where(m, f, o) for f, o in zip(new, old))
                         for new, old in zip(fresh, self._estimates)]
            self._estimates = fresh
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        thrust = dynamics.clip_thrust(self._flat(tensordict, "action"))  # what the deputy received
        start = torch.cat([self._flat(tensordict, "position"), self._flat(tensordict, "velocity")], -1)
        self._fly(start, thrust)
        return self._write(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("LabInTheLoop flies the lab under env steps: use it in a TransformedEnv, not on a tensordict")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = measured_spec(self, observation_spec)
        if self.estimator:
            reference = spec["position"]
            spec["estimate_std"] = Unbounded(shape=(*reference.shape[:-1], 2), dtype=F64, device=reference.device)
        return observation_spec
