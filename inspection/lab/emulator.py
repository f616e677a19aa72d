"""The 50 Hz lab loop for one deputy or a team (docs/lab.md#the-50-hz-loop, docs/teams.md#the-team-in-the-lab).

:func:`run` records every tick (``RECORD_KEYS``; saved atomically every ``save_every`` ticks, at the end and on an
exception).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from inspection import dynamics
from inspection.constants import GROUP
from inspection.controllers import lqr_control
from inspection.factory import make_env
from inspection.runs import atomic_write, composed_group
from inspection.lab.frames import LabScale
from inspection.lab.estimator import EstimatorParams, StateEstimator, controller_prefix, filter_prefix
from inspection.lab.lab_rta import LabRTAParams
from inspection.lab.loop import LabLoop
from inspection.lab.schema import LOOPS
from inspection.lab.setup import LabSetup
from inspection.rta.cbf import COLLISION_RADIUS
from inspection.rta.transform import SafetyFilter
from inspection.rollout import paper_reward
from inspection.task import pair_distances

F64 = torch.float64

# name: (shape after the tick axis, dtype); per tick k, at its start unless "after the tick".
RECORD_KEYS = {
    "time_space": ((), np.float64),  # s
    "time_lab": ((), np.float64),  # s
    "simulated_state": ((6,), np.float64),  # deputy, space m, m/s
    "sensed_state": ((6,), np.float64),  # motion capture converted to space, m, m/s
    "estimated_state": ((6,), np.float64),  # the state estimator's, space m, m/s (NaN without one)
    "estimate_std": ((2,), np.float64),  # its 1σ of position and velocity, space m, m/s (NaN without one)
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
    "h": ((6,), np.float64),  # the filter's K constraints at the state it saw (K = 6 for the paper's; NaN without)
    "lab_acceleration_desired": ((3,), np.float64),  # position loop output, lab m/s^2
    "lab_acceleration": ((3,), np.float64),  # after the lab RTA, lab m/s^2
    "lab_rta_intervened": ((), np.bool_),
    "lab_rta_infeasible": ((), np.bool_),
}

# A controller maps the state it is given [1, 6] (space m, m/s) and the env's raw observation with the
# same state substituted [1, 6 or 11] to a desired thrust [1, 3] N (float64).
Controller = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def experiment_config(name: int | str) -> dict:
    """``conf/experiment/<name>.yaml`` as ``+experiment=<name>`` composes it."""
    from inspection.lab import schema as lab_schema

    lab_schema.register()
    return composed_group("experiment", name, primary="lab")


def num_deputies(experiment: Mapping) -> int | None:
    """Team size M (``initial_position`` [M][3]); None for one deputy (``initial_state`` [6])."""
    start = experiment.get("initial_position")
    return None if start is None else len(start)


def filtered(experiment: Mapping) -> bool:
    """Whether the first of ``rta_settings`` runs the filter."""
    return experiment["rta_settings"][0] != "off"


def nnc_controller(policy: Callable[[torch.Tensor], torch.Tensor]) -> Controller:
    """An NNC as a ``Controller`` (observation in float32, thrust out float64 [1, 3] N)."""

    def control(state: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            action = policy(observation.to(torch.float32))
        return torch.as_tensor(action).to(F64).reshape(-1, 3)

    return control


def _save(path: Path, arrays: dict[str, np.ndarray], ticks: int, meta: dict) -> None:
    atomic_write(path, lambda file: np.savez(file, ticks=np.int64(ticks), **{k: v[:ticks] for k, v in arrays.items()},
                                             **{f"meta_{k}": np.asarray(v) for k, v in meta.items()}))


def load_recording(path: str | Path) -> dict[str, np.ndarray]:
    """A :func:`run` recording as a dict of arrays."""
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


# the filter's keywords that say which state it reads: the lab points them at the state of its loop
STATE_KEYWORDS = ("_target_", "enabled", "position_key", "velocity_key", "action_key")


def lab_env(experiment: Mapping, loop: str, lab: LabSetup, duration: float, seed: int, sun_angle_obs: str = "wrapped",
            rta_options: Mapping | None = None, estimator: EstimatorParams | None = None, num_envs: int = 1):
    """``num_envs`` runs of ``experiment`` reset at its start: (env, reset td, keys of the state the controller
    sees, scale, ticks). ``ValueError`` on a bad loop, duration or robust setting."""
    if loop not in LOOPS:
        raise ValueError(f"loop must be one of {list(LOOPS)}, got {loop!r}")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of space seconds, got {duration!r}")
    M = num_deputies(experiment)
    key = (lambda name: name) if M is None else (lambda name: (GROUP, name))  # noqa: E731
    group = None if M is None else GROUP
    scale = LabScale(experiment["position_scale"], experiment["time_scale"], lab.origin, lab.rate_hz)
    ticks = max(1, int(round(duration / scale.space_dt)))
    generator = torch.Generator().manual_seed(int(seed))
    closed, obs = loop == "closed", experiment["obs"]
    transforms = [LabLoop(scale, lab, generator, obs=obs, closed=closed, group=group)]
    if estimator is not None:
        transforms.append(StateEstimator(scale, lab.mocap, lab.quadrotor, estimator, obs=obs, closed=closed, group=group))
    options = {k: v for k, v in dict(rta_options or {}).items() if k not in STATE_KEYWORDS}
    if options.get("robust_std_key") and (estimator is None or estimator.filter_reads != "estimate"):
        raise ValueError("robust=true widens the filter's margin by the estimator's sigma: turn the estimator on "
                         "(estimator.enabled=true) with estimator.filter_reads=estimate (the smoothed estimate, the "
                         "controller's, has no honest σ)")
    if filtered(experiment):
        prefix = filter_prefix(estimator) if closed else ""
        mode = {} if M is None else {"mode": experiment["rta_settings"][0]}
        transforms.append(SafetyFilter(**{**options, **mode}, position_key=f"{prefix}position",
                                       velocity_key=f"{prefix}velocity"))
    keywords = {"illumination": bool(experiment["illumination"]), "dt": scale.space_dt, "max_steps": ticks + 1}
    sun = torch.full((num_envs, 1), float(experiment["sun_angle"]), dtype=F64)
    if M is not None:
        keywords["num_deputies"] = M
    env = make_env(obs, num_envs, env=keywords, transforms=transforms, sun_angle_obs=sun_angle_obs, seed=int(seed))
    if M is None:
        x0 = torch.tensor([experiment["initial_state"]], dtype=F64).expand(num_envs, 6)
        start = TensorDict({"position": x0[:, :3], "velocity": x0[:, 3:], "sun_angle": sun}, batch_size=[num_envs])
    else:
        deputies = {name: torch.tensor(experiment[f"initial_{name}"], dtype=F64).expand(num_envs, M, 3)
                    for name in ("position", "velocity")}
        start = TensorDict({GROUP: TensorDict(deputies, batch_size=[num_envs, M]), "sun_angle": sun},
                           batch_size=[num_envs])
    td = env.reset(start, set_state=True)
    seen = controller_prefix(estimator) if closed else ""  # the controller's (the filter reads estimated_*)
    return env, td, (key(f"{seen}position"), key(f"{seen}velocity")), scale, ticks


def run_vehicles(experiment: Mapping, controller: Controller, loop: str = "open", vehicles: int = 100,
                 lab: LabSetup | None = None, duration: float = 3000.0, seed: int = 0, sun_angle_obs: str = "wrapped",
                 rta_options: Mapping | None = None, estimator: EstimatorParams | None = None,
                 progress: Callable[[int, int], None] | None = None) -> dict[str, np.ndarray]:
    """``vehicles`` runs at once (own noise and gusts), unrecorded; returns [vehicles] arrays, distances in
    space m."""
    if not (isinstance(vehicles, int) and not isinstance(vehicles, bool) and vehicles >= 1):
        raise ValueError(f"vehicles must be an integer >= 1, got {vehicles!r}")
    lab = lab or LabSetup()
    env, td, seen_keys, scale, ticks = lab_env(experiment, loop, lab, duration, seed, sun_angle_obs, rta_options,
                                                estimator, vehicles)
    origin = torch.tensor(lab.origin, dtype=F64)
    min_distance = torch.linalg.vector_norm(td["position"], dim=-1)
    min_quadrotor = torch.linalg.vector_norm((td["quadrotor_lab"][:, :3] - origin) * scale.position_scale, dim=-1)
    variation = torch.zeros(vehicles, dtype=F64)
    interventions = torch.zeros(vehicles, dtype=torch.long)
    previous = None
    for k in range(ticks):
        u_desired = controller(torch.cat([td[key] for key in seen_keys], -1), td["observation"]).reshape(vehicles, 3)
        td["action"] = u_desired if filtered(experiment) else u_desired.to(torch.float32)
        nxt = env.step(td)["next"]
        thrust = nxt["action_applied"].to(torch.float32).to(F64) if filtered(experiment) else dynamics.clip_thrust(u_desired)
        if filtered(experiment):
            interventions += nxt["rta_intervened"][:, 0].long()
        if previous is not None:
            variation += (thrust - previous).abs().sum(-1)
        previous = thrust
        td = nxt
        min_distance = torch.minimum(min_distance, torch.linalg.vector_norm(td["position"], dim=-1))
        quad = torch.linalg.vector_norm((td["quadrotor_lab"][:, :3] - origin) * scale.position_scale, dim=-1)
        min_quadrotor = torch.minimum(min_quadrotor, quad)
        if progress is not None:
            progress(k + 1, ticks)
    return {"min_distance_m": min_distance.numpy(), "min_quadrotor_distance_m": min_quadrotor.numpy(),
            "delta_v": td["episode_delta_v"][:, 0].numpy(), "points_inspected": td["num_inspected"][:, 0].numpy(),
            "rta_interventions": interventions.numpy(), "thrust_total_variation": variation.numpy()}


def run(experiment: Mapping, controller: Controller, loop: str = "open", lab: LabSetup | None = None,
        duration: float = 3000.0, seed: int = 0, recording: str | Path | None = None, save_every: int = 500,
        progress: Callable[[int, int], None] | None = None, sun_angle_obs: str = "wrapped",
        rta_options: Mapping | None = None, estimator: EstimatorParams | None = None) -> dict[str, np.ndarray]:
    """Emulate ``experiment`` for ``duration`` space s; returns the recording (``RECORD_KEYS`` arrays over the ticks,
    ``ticks``, ``meta_*``), also written to ``recording`` if given."""
    lab = lab or LabSetup()
    env, td, seen_keys, scale, ticks = lab_env(experiment, loop, lab, duration, seed, sun_angle_obs, rta_options,
                                                estimator, 1)

    filters = [t for t in env.transform if isinstance(t, SafetyFilter)]
    constraints = len(filters[0].rta.cbfs) if filters else RECORD_KEYS["h"][0][0]
    shapes = {**RECORD_KEYS, "h": ((constraints,), np.float64)}
    arrays = {k: np.zeros((ticks, *shape), dtype=dtype) for k, (shape, dtype) in shapes.items()}
    meta = {"experiment": int(experiment["id"]), "loop": loop, "position_scale": scale.position_scale,
            "time_scale": scale.time_scale, "duration": float(duration), "seed": int(seed),
            "origin": np.asarray(lab.origin), "walls_lower": np.asarray(lab.lab_rta.lower),
            "walls_upper": np.asarray(lab.lab_rta.upper), "margin": lab.lab_rta.margin,
            "feedback": lab.feedback, "illumination": bool(experiment["illumination"]),
            "rta": filtered(experiment), "estimator": estimator is not None}
    path = None if recording is None else Path(recording)
    done = 0
    wall_start = time.perf_counter()
    try:
        for k in range(ticks):
            simulated = torch.cat([td["position"], td["velocity"]], -1)
            seen = torch.cat([td[key] for key in seen_keys], -1)
            u_desired = controller(seen, td["observation"])
            td["action"] = u_desired if filtered(experiment) else u_desired.to(torch.float32)
            nxt = env.step(td)["next"]
            if filtered(experiment):
                thrust = nxt["action_applied"].to(torch.float32).to(F64)  # what the deputy received
                h, intervened, infeasible = nxt["h"], bool(nxt["rta_intervened"][0, 0]), bool(nxt["rta_infeasible"][0, 0])
            else:
                thrust = dynamics.clip_thrust(td["action"].to(F64))
                h, intervened, infeasible = torch.full((1, constraints), math.nan, dtype=F64), False, False
            row = {
                "time_space": k * scale.space_dt, "time_lab": k * scale.lab_dt,
                "simulated_state": simulated[0], "sensed_state": torch.cat([td["measured_position"], td["measured_velocity"]], -1)[0],
                "sensed_lab": td["sensed_lab"][0], "quadrotor_lab": td["quadrotor_lab"][0],
                "estimated_state": (torch.cat([td["estimated_position"], td["estimated_velocity"]], -1)[0]
                                    if estimator is not None else np.full(6, np.nan)),
                "estimate_std": td["estimate_std"][0] if estimator is not None else np.full(2, np.nan),
                "reference_lab": nxt["lab_reference"][0], "sun_angle": float(td["sun_angle"][0, 0]),
                "thrust_desired": u_desired[0], "thrust": thrust[0],
                "delta_v": float(nxt["episode_delta_v"][0, 0]), "num_inspected": int(nxt["num_inspected"][0, 0]),
                "rta_intervened": intervened, "rta_infeasible": infeasible, "h": h[0],
                "lab_acceleration_desired": nxt["lab_acceleration_desired"][0],
                "lab_acceleration": nxt["lab_acceleration"][0],
                "lab_rta_intervened": bool(nxt["lab_rta_intervened"][0, 0]),
                "lab_rta_infeasible": bool(nxt["lab_rta_infeasible"][0, 0]),
            }
            td = nxt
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
    """Σ_k ‖s_{k+1} − s_k‖₁ of a [T, ...] signal."""
    return float(np.abs(np.diff(signal, axis=0)).sum()) if len(signal) > 1 else 0.0


def summarize(rec: Mapping[str, np.ndarray], crash_radius: float = COLLISION_RADIUS) -> dict:
    """A recording's ``summary.json`` numbers."""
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
        "min_quadrotor_distance_m": float(np.linalg.norm((quad - origin) * scale, axis=-1).min()),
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
    """Experiment 2's LQR to the origin as a ``Controller``."""
    return lambda state, observation: lqr_control(state)


# ------------------------------------------------------------------ a team in the aviary (docs/teams.md)
def collision_course_control(position: torch.Tensor, velocity: torch.Tensor, target: Sequence[int]) -> torch.Tensor:
    """position, velocity [B, M, 3] -> u_i = clip(−K (x_i − x_target(i))) [B, M, 3] N."""
    state = torch.cat([position, velocity], -1).to(F64)
    relative = state - state[:, list(target)]
    return lqr_control(relative.reshape(-1, 6)).reshape(state.shape[0], state.shape[1], 3)


def _target(experiment: Mapping, M: int) -> list[int]:
    target = experiment.get("target")
    target = [(i + 1) % M for i in range(M)] if target is None else [int(t) for t in target]
    if len(target) != M or any(t == i or not 0 <= t < M for i, t in enumerate(target)):
        raise ValueError(f"target must give each of the {M} deputies another deputy's index, got {target!r}")
    return target


def run_team(experiment: Mapping, setting: str = "off", lab: LabSetup | None = None, duration: float | None = None,
             seed: int = 0, loop: str = "open", policy_path: str | Path | None = None, progress=None,
             estimator: EstimatorParams | None = None, robust: bool = False,
             rta: Mapping | None = None) -> dict[str, np.ndarray]:
    """A team's experiment with team filter ``setting`` (LQR toward ``target[i]``, or the policy at
    ``policy_path``). Returns over K + 1 ticks ``time_space`` s, ``position`` [K+1, M, 3] space m, ``quadrotor_lab``
    [K+1, M, 6] lab m, m/s, ``num_inspected``, closest ``pair_distance``, ``chief_distance`` (space m),
    ``quadrotor_pair_distance`` (lab m); counts ``lab_rta_interventions``, ``rta_interventions`` []."""
    lab = lab or LabSetup()
    M = num_deputies(experiment)
    experiment, sun_angle_obs = {**experiment, "rta_settings": [setting]}, "wrapped"
    policy = None
    if policy_path is not None:
        from inspection.checkpoint import load_policy

        policy = load_policy(policy_path)
        if policy.num_deputies != M:
            what = "one deputy's NNC" if policy.num_deputies is None else f"a team of {policy.num_deputies} deputies"
            raise ValueError(f"{str(policy_path)!r} is {what}; the course starts {M} (give initial_position and "
                             "initial_velocity for its deputies)")
        experiment.update(obs=policy.obs, illumination=policy.composition.env["illumination"])
        sun_angle_obs = policy.sun_angle_obs
    else:
        target = _target(experiment, M)
    options = {**dict(rta or {}), "robust_std_key": "estimate_std" if robust else None}
    env, td, read, scale, ticks = lab_env(experiment, loop, lab, float(experiment["duration"] if duration is None
                                                                       else duration), seed, sun_angle_obs,
                                          options, estimator)
    keys = ("position", "quadrotor_lab")
    record = {key: [td[GROUP, key][0]] for key in keys}
    record["num_inspected"] = [td["num_inspected"][0, 0]]
    rta_interventions = 0
    for tick in range(ticks):
        if policy is None:
            td[GROUP, "action"] = collision_course_control(td[read[0]], td[read[1]], target).float()
        else:
            with torch.no_grad():
                td[GROUP, "action"] = policy(td[GROUP, "observation"])
        td = env.step(td)["next"]
        for key in keys:
            record[key].append(td[GROUP, key][0])
        record["num_inspected"].append(td["num_inspected"][0, 0])
        if setting != "off":
            rta_interventions += int(td[GROUP, "rta_intervened"].sum())
        if progress is not None:
            progress(tick + 1, ticks)
    position = torch.stack(record["position"])
    quadrotor_lab = torch.stack(record["quadrotor_lab"])
    lab_loop = next(t for t in env.transform if isinstance(t, LabLoop))
    return {
        "time_space": np.arange(ticks + 1) * scale.space_dt,
        "position": position.numpy(),
        "quadrotor_lab": quadrotor_lab.numpy(),
        "pair_distance": pair_distances(position).flatten(1).amin(-1).numpy(),
        "quadrotor_pair_distance": pair_distances(quadrotor_lab[..., :3]).flatten(1).amin(-1).numpy(),
        "lab_rta_interventions": np.int64(lab_loop.lab_rta.interventions),
        "rta_interventions": np.int64(rta_interventions),
        "chief_distance": position.norm(dim=-1).amin(-1).numpy(),
        "num_inspected": torch.stack(record["num_inspected"]).numpy(),
    }


def inside_aviary(quadrotor_lab: np.ndarray, walls: LabRTAParams = LabRTAParams()) -> bool:
    """Whether every ``quadrotor_lab`` [..., 6 or 3] lab m position is inside the walls."""
    p = np.asarray(quadrotor_lab)[..., :3]
    return bool(((p >= np.asarray(walls.lower)) & (p <= np.asarray(walls.upper))).all())


def summarize_team(runs: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, float]]:
    """Per :func:`run_team` run: closest approaches, points, interventions, ``inside_aviary``."""
    return {name: {"min_pair_distance_m": float(run["pair_distance"].min()),
                   "min_chief_distance_m": float(run["chief_distance"].min()),
                   "points_inspected": int(run["num_inspected"][-1]),
                   "min_quadrotor_pair_distance_lab_m": float(run["quadrotor_pair_distance"].min()),
                   "rta_interventions": int(run["rta_interventions"]),
                   "lab_rta_interventions": int(run["lab_rta_interventions"]),
                   "inside_aviary": inside_aviary(run["quadrotor_lab"])}
            for name, run in runs.items()}
