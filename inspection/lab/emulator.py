"""The 50 Hz lab loop of docs/lab.md, open and closed loop, recorded tick by tick.

Each tick k (lab time k/50 s, space time k·S_t/50 s):
1. motion capture measures the quadrotor: sensed lab state -> space frame (``LabScale.state_to_space``);
2. the controller (NNC or LQR) and, if on, the RTA see the simulated deputy's state (open loop) or that
   sensed state (closed loop); in closed loop the NNC's other inputs (n_p, θ_Sun, cluster direction)
   stay the simulation's, which is where the inspection is computed (the paper records points and
   ΔV "based on the simulated position and control");
3. the simulated deputy integrates the (filtered, clipped) thrust over S_t/50 s: an ``InspectionEnv``
   with dt = S_t/50 does it, with ``inspection.dynamics.step``, the Sun, the points (illumination per
   experiment) and the cluster sensor;
4. the quadrotor's position loop takes the scaled new deputy state as its setpoint (position, velocity,
   and the CW acceleration of the applied thrust as feedforward), the lab RTA filters its command and
   the quadrotor flies 1/50 s.

Everything is written into arrays (``RECORD_KEYS``) and saved with ``np.savez`` every ``save_every``
ticks through a temporary file and ``os.replace``, and once more at the end or on an exception or
Ctrl-C, so a run stopped midway leaves a readable recording of the ticks it did.

Default horizon (``conf/lab.yaml``): 3000 space s, half an orbit: 300 lab s at S_t = 10 (a quadrotor
battery's flight), 150 lab s at S_t = 20. The paper does not give its runs' lengths; its figures show the
inspection done within a few hundred seconds and closed-loop effects after one circumnavigation.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from inspection import dynamics
from inspection.env import InspectionEnv
from inspection.lab import quadrotor
from inspection.lab.frames import LabScale
from inspection.lab.lab_rta import LabRTA, LabRTAParams
from inspection.lab.mocap import MocapParams, MotionCapture
from inspection.rollout import paper_reward

LOOPS = ("open", "closed")
FEEDBACK = ("onboard", "measured")
CONTROLLERS = ("nnc", "lqr")
F64 = torch.float64

# name: (shape after the tick axis, dtype); per tick k, at its start unless "after the tick".
RECORD_KEYS = {
    "time_space": ((), np.float64),  # s
    "time_lab": ((), np.float64),  # s
    "simulated_state": ((6,), np.float64),  # deputy, space m, m/s
    "sensed_state": ((6,), np.float64),  # motion capture converted to space, m, m/s
    "sensed_lab": ((6,), np.float64),  # motion capture, lab m, m/s
    "quadrotor_lab": ((6,), np.float64),  # true quadrotor, lab m, m/s
    "reference_lab": ((6,), np.float64),  # the quadrotor's setpoint during the tick, lab m, m/s
    "sun_angle": ((), np.float64),  # rad
    "thrust_desired": ((3,), np.float64),  # controller output, N
    "thrust": ((3,), np.float64),  # applied (after the RTA and the clip), N
    "delta_v": ((), np.float64),  # cumulative after the tick, m/s
    "num_inspected": ((), np.int64),  # after the tick
    "rta_intervened": ((), np.bool_),
    "rta_infeasible": ((), np.bool_),
    "h": ((6,), np.float64),  # the six CBFs at the state the RTA saw (NaN with the RTA off)
    "lab_acceleration_desired": ((3,), np.float64),  # position loop output, lab m/s^2
    "lab_acceleration": ((3,), np.float64),  # after the lab RTA, lab m/s^2
    "lab_rta_intervened": ((), np.bool_),
    "lab_rta_infeasible": ((), np.bool_),
}

# A controller maps the state it is given [1, 6] (space m, m/s) and the env's raw observation with the
# same state substituted [1, 6 or 11] to a desired thrust [1, 3] N (float64).
Controller = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def nnc_controller(policy: Callable[[torch.Tensor], torch.Tensor]) -> Controller:
    """An NNC (e.g. ``inspection.checkpoint.load_policy``'s) as a ``Controller``: it takes the docs/observations_and_reward.md
    observation (the env's), float32 at the policy's door."""

    def control(state: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            action = policy(observation.to(torch.float32))
        return torch.as_tensor(action).to(F64).reshape(1, 3)

    return control


@dataclass
class LabSetup:
    """Everything a run needs besides the experiment: lab constants (``conf/lab/default.yaml``)."""

    origin: tuple[float, float, float] = (0.0, 0.0, 1.5)
    rate_hz: float = 50.0
    feedback: str = "onboard"
    lab_rta: LabRTAParams = field(default_factory=LabRTAParams)
    quadrotor: quadrotor.QuadrotorParams = field(default_factory=quadrotor.QuadrotorParams)
    mocap: MocapParams = field(default_factory=MocapParams)

    @classmethod
    def from_config(cls, cfg: Mapping) -> LabSetup:
        """From the ``lab`` config group (a mapping of plain values)."""
        feedback = cfg.get("feedback", "onboard")
        if feedback not in FEEDBACK:
            raise ValueError(f"lab.feedback must be one of {list(FEEDBACK)}, got {feedback!r}")
        tup = lambda d: {k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in dict(d).items()}  # noqa: E731
        return cls(
            origin=tuple(cfg.get("origin", (0.0, 0.0, 1.5))),
            rate_hz=float(cfg.get("rate_hz", 50.0)),
            feedback=feedback,
            lab_rta=LabRTAParams(**tup(cfg.get("lab_rta", {}))),
            quadrotor=quadrotor.QuadrotorParams(**dict(cfg.get("quadrotor", {}))),
            mocap=MocapParams(**dict(cfg.get("mocap", {}))),
        )


def _save(path: Path, arrays: dict[str, np.ndarray], ticks: int, meta: dict) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, ticks=np.int64(ticks), **{k: v[:ticks] for k, v in arrays.items()},
             **{f"meta_{k}": np.asarray(v) for k, v in meta.items()})
    os.replace(tmp, path)


def load_recording(path: str | Path) -> dict[str, np.ndarray]:
    """A recording written by ``run`` as a dict of arrays (``ticks`` = how many ticks it holds)."""
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def run(
    experiment: Mapping,
    controller: Controller,
    loop: str = "open",
    lab: LabSetup | None = None,
    duration: float = 3000.0,
    seed: int = 0,
    recording: str | Path | None = None,
    save_every: int = 500,
    progress: Callable[[int, int], None] | None = None,
    sun_angle_obs: str = "wrapped",
    rta_options: Mapping | None = None,
) -> dict[str, np.ndarray]:
    """Emulate ``experiment`` (a ``conf/experiment/*.yaml`` mapping) for ``duration`` space s.

    ``controller``: see ``Controller`` (``nnc_controller`` or ``lqr_controller``). ``loop``: "open" |
    "closed". ``sun_angle_obs``: the θ_Sun convention of the NNC's observation (its training env's).
    Returns the recording (``RECORD_KEYS`` arrays over the ticks, ``ticks``, ``meta_*``), also written to
    ``recording`` if given.
    """
    if loop not in LOOPS:
        raise ValueError(f"loop must be one of {list(LOOPS)}, got {loop!r}")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of space seconds, got {duration!r}")
    lab = lab or LabSetup()
    scale = LabScale(experiment["position_scale"], experiment["time_scale"], lab.origin, lab.rate_hz)
    ticks = max(1, int(round(duration / scale.space_dt)))
    generator = torch.Generator().manual_seed(int(seed))

    env = InspectionEnv(batch_size=1, obs=experiment["obs"], illumination=bool(experiment["illumination"]),
                        dt=scale.space_dt, max_steps=ticks + 1, sun_angle_obs=sun_angle_obs, seed=int(seed))
    state_scale = env.observation_scale[:6]
    x0 = torch.tensor([experiment["initial_state"]], dtype=F64)
    td = env.reset(TensorDict({"position": x0[:, :3], "velocity": x0[:, 3:],
                               "sun_angle": torch.tensor([[float(experiment["sun_angle"])]], dtype=F64)},
                              batch_size=[1]), set_state=True)
    rta = None
    if experiment["rta"]:
        from inspection.rta import InspectionRTA

        rta = InspectionRTA(**dict(rta_options or {}))
    A, B = dynamics.cw_matrices()
    lab_rta = LabRTA(lab.lab_rta)
    start = scale.state_to_lab(x0)
    vehicle = quadrotor.hover(start[:, :3], start[:, 3:])
    mocap = MotionCapture(lab.mocap, scale.lab_dt, generator)
    mocap.reset(vehicle.position, vehicle.velocity)

    arrays = {k: np.zeros((ticks, *shape), dtype=dtype) for k, (shape, dtype) in RECORD_KEYS.items()}
    meta = {"experiment": int(experiment["id"]), "loop": loop, "position_scale": scale.position_scale,
            "time_scale": scale.time_scale, "duration": float(duration), "seed": int(seed),
            "origin": np.asarray(lab.origin), "walls_lower": np.asarray(lab.lab_rta.lower),
            "walls_upper": np.asarray(lab.lab_rta.upper), "margin": lab.lab_rta.margin,
            "feedback": lab.feedback, "illumination": bool(experiment["illumination"]),
            "rta": bool(experiment["rta"])}
    path = None if recording is None else Path(recording)
    done = 0
    wall_start = time.perf_counter()
    try:
        for k in range(ticks):
            simulated = torch.cat([td["position"], td["velocity"]], -1)
            sun_angle = float(td["sun_angle"][0, 0])
            sensed_position, sensed_velocity = mocap.measure(vehicle.position, vehicle.velocity)
            sensed_lab = torch.cat([sensed_position, sensed_velocity], -1)
            sensed = scale.state_to_space(sensed_lab)

            seen = simulated if loop == "open" else sensed
            # The env's observation is docs/observations_and_reward.md-scaled; the controller sees the state of its loop likewise.
            observation = torch.cat([seen * state_scale, td["observation"][:, 6:]], -1)
            u_desired = controller(seen, observation)
            if rta is not None:
                filtered = rta(seen, u_desired)
                thrust, h = filtered["action"], filtered["h"]
                intervened, infeasible = bool(filtered["intervened"][0]), bool(filtered["infeasible"][0])
            else:
                thrust, h, intervened, infeasible = u_desired, torch.full((1, 6), math.nan, dtype=F64), False, False
            thrust = dynamics.clip_thrust(thrust)

            td["action"] = thrust.to(torch.float32)  # the env's action spec; it casts back to float64
            td = env.step(td)["next"]
            thrust = thrust.to(torch.float32).to(F64)  # what the deputy received

            nxt = torch.cat([td["position"], td["velocity"]], -1)
            reference = scale.state_to_lab(nxt)
            reference_acceleration = scale.acceleration_to_lab((nxt @ A.T + thrust @ B.T)[:, 3:])
            if lab.feedback == "measured":
                fb_position, fb_velocity = sensed_position, sensed_velocity
            else:
                fb_position, fb_velocity = vehicle.position, vehicle.velocity
            command = quadrotor.tracking_acceleration(fb_position, fb_velocity, reference[:, :3], reference[:, 3:],
                                                      reference_acceleration, lab.quadrotor)
            safe = lab_rta(fb_position, fb_velocity, command)
            true_lab = torch.cat([vehicle.position, vehicle.velocity], -1)
            vehicle = quadrotor.step(vehicle, safe["acceleration"], scale.lab_dt, lab.quadrotor, generator)

            row = {
                "time_space": k * scale.space_dt, "time_lab": k * scale.lab_dt,
                "simulated_state": simulated[0], "sensed_state": sensed[0], "sensed_lab": sensed_lab[0],
                "quadrotor_lab": true_lab[0], "reference_lab": reference[0],
                "sun_angle": sun_angle,
                "thrust_desired": u_desired[0], "thrust": thrust[0],
                "delta_v": float(td["episode_delta_v"][0, 0]), "num_inspected": int(td["num_inspected"][0, 0]),
                "rta_intervened": intervened, "rta_infeasible": infeasible, "h": h[0],
                "lab_acceleration_desired": command[0], "lab_acceleration": safe["acceleration"][0],
                "lab_rta_intervened": bool(safe["intervened"][0]), "lab_rta_infeasible": bool(safe["infeasible"][0]),
            }
            for key, value in row.items():
                arrays[key][k] = value.detach().numpy() if isinstance(value, torch.Tensor) else value
            done = k + 1
            if path is not None and done % save_every == 0:
                _save(path, arrays, done, {**meta, "wall_seconds": time.perf_counter() - wall_start})
            if progress is not None:
                progress(done, ticks)
    finally:
        meta["wall_seconds"] = time.perf_counter() - wall_start
        meta["completed"] = done == ticks
        if path is not None:
            _save(path, arrays, done, meta)
    out = {k: v[:done] for k, v in arrays.items()}
    out.update(ticks=np.int64(done), **{f"meta_{k}": np.asarray(v) for k, v in meta.items()})
    return out


def total_variation(signal: np.ndarray) -> float:
    """Σ_k ‖s_{k+1} − s_k‖₁ of a [T, ...] signal (the chattering measure of the thrust)."""
    return float(np.abs(np.diff(signal, axis=0)).sum()) if len(signal) > 1 else 0.0


def summarize(rec: Mapping[str, np.ndarray], crash_radius: float = 10.0) -> dict:
    """The run's numbers (``summary.json``) from a recording."""
    n = int(rec["ticks"])
    if n == 0:
        return {"ticks": 0}
    scale = float(rec["meta_position_scale"])
    origin = np.asarray(rec["meta_origin"], dtype=np.float64)
    sim, sensed = rec["simulated_state"], rec["sensed_state"]
    reference_now = sim[:, :3] / scale + origin  # the scaled deputy at the same tick
    lab_error = np.linalg.norm(rec["sensed_lab"][:, :3] - reference_now, axis=-1)
    true_error = np.linalg.norm(rec["quadrotor_lab"][:, :3] - reference_now, axis=-1)
    space_error = np.linalg.norm(sensed[:, :3] - sim[:, :3], axis=-1)
    distance = np.linalg.norm(sim[:, :3], axis=-1)
    sensed_distance = np.linalg.norm(sensed[:, :3], axis=-1)
    lower, upper = np.asarray(rec["meta_walls_lower"]), np.asarray(rec["meta_walls_upper"])
    quad = rec["quadrotor_lab"][:, :3]
    return {
        "experiment": int(rec["meta_experiment"]), "loop": str(rec["meta_loop"]),
        "ticks": n, "completed": bool(rec.get("meta_completed", True)),
        "duration_space_s": float(rec["time_space"][-1] + float(rec["meta_time_scale"]) / 50.0),
        "wall_seconds": float(rec.get("meta_wall_seconds", float("nan"))),
        "points_inspected": int(rec["num_inspected"][-1]),
        "delta_v": float(rec["delta_v"][-1]),
        "reward": float(paper_reward(int(rec["num_inspected"][-1]), float(rec["delta_v"][-1]))),
        "min_distance_m": float(distance.min()),
        "min_sensed_distance_m": float(sensed_distance.min()),
        "collided": bool(distance.min() < crash_radius),
        "final_distance_m": float(distance[-1]),
        "rta_interventions": int(rec["rta_intervened"].sum()),
        "rta_infeasible": int(rec["rta_infeasible"].sum()),
        "lab_rta_interventions": int(rec["lab_rta_intervened"].sum()),
        "lab_rta_infeasible": int(rec["lab_rta_infeasible"].sum()),
        "tracking_error_lab_cm": float(100.0 * lab_error.mean()),
        "tracking_error_lab_max_cm": float(100.0 * lab_error.max()),
        "tracking_error_lab_true_cm": float(100.0 * true_error.mean()),
        "tracking_error_space_m": float(space_error.mean()),
        "thrust_total_variation": total_variation(rec["thrust"]),
        "inside_aviary": bool(((quad > lower) & (quad < upper)).all()),
        "closest_wall_m": float(np.minimum(quad - lower, upper - quad).min()),
    }


def lqr_controller() -> Controller:
    """Experiment 2's primary controller, the LQR of ``inspection.controllers`` driving the deputy to the
    origin, as a ``Controller`` (it reads the state it is given)."""
    from inspection.controllers import lqr_control

    def control(state: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
        return lqr_control(state)

    return control
