"""The team in the lab (docs/teams.md "The team in the lab"): M quadrotors in one aviary, each flying its deputy.

The lab of one deputy (docs/lab.md) is the env at the lab tick plus ``LabLoop``; the team's lab is the same with
the team env: ``InspectionEnv(num_deputies=M)`` at dt = S_t/50 s, then ``LabLoop(group="deputies")`` (one quadrotor, one lab
RTA and one motion-capture track per deputy, batched [B, M]), then, if the run has one, ``SafetyFilter`` on
the simulated team state (the open loop: the controller and the filter see the simulation).

What the team adds in the aviary: the quadrotors must also keep off each other. ``TeamLabRTA`` is the lab RTA of
one vehicle (the walls and the acceleration box, ``lab_rta.lab_rta_filter``) with, first, a separation barrier
per pair, built like the wall rows on the double integrator p'' = a: with Δp = p_i − p_j, d = ‖Δp‖, n = Δp/d,
ḋ = n·Δv and the minimum lab distance d_sep,

    h_ij = √(2 a_b (d − d_sep)) + ḋ        ("the pair can still stop before d_sep braking at a_b"),
    ḣ_ij = a_b ḋ / √(2 a_b (d − d_sep)) + (‖Δv‖² − ḋ²)/d + n·(a_i − a_j) ≥ −α h_ij,

(−√(2 a_b |d − d_sep|) below d_sep, as the walls' negative branch). The team's commands are projected onto all
the pair rows and every vehicle's wall bounds at once: one QP over the 3M accelerations, min Σ_i ‖a_i − a_des,i‖²
(``_team_projection``, the batched dual active-set method ``inspection.rta.qp.solve_qp_active_set``, certified by
its KKT conditions), so a vehicle pinned at a wall leaves a row to its partner. Where that QP has no certified
answer, each vehicle takes half of each row, the other half being its partner's,
n·a_i ≥ ½ (−α h_ij − a_b ḋ/√(2 a_b |d − d_sep|) − (‖Δv‖² − ḋ²)/d), and its command is projected onto its half-spaces
and its wall bounds at once (one exact 3-variable QP, ``inspection.rta.qp.solve_qp_exact``); where that has no
solution either, onto the half-spaces one pair after another, and the wall filter clips it: the walls have the
last word. (The sequential order alone, the first version, let a wall undo a pair row: two quadrotors pinned at
the walls came within 1 mm, ``tests/test_lab_team.py::test_at_a_wall_the_pair_rows_and_the_walls_hold_together``.)

Our choice of d_sep (``conf/lab_team.yaml``, ``separation.distance``): 0.12 lab m by default. The space filter
keeps the deputies R = 10 m apart, R/S_p = 0.154 lab m at S_p = 65; d_sep sits below it by a tracking budget of
≈ 3 cm (the quadrotors follow their references within ≈ 1 cm, docs/lab.md), so it is silent while the team
filter holds its 10 m and catches the vehicles when the filter is off (the LQRs alone collide in space, the
quadrotors then stop short of each other instead of following them). It is a lab limit, not the space one:
its interventions are counted like the wall RTA's.

The collision course (``conf/team_experiment/collision_course.yaml``): deputy i flies experiment 2's LQR toward
deputy ``target[i]``'s current state, u_i = clip(−K (x_i − x_target(i))) (i -> i + 1 mod M by default), so the
LQRs alone drive the team into each other. ``run_collision_course`` runs it with the team filter off,
decentralized and centralized, and records per tick the simulated pair distances (space m) and the quadrotors'
(lab m); ``figure`` draws the pair distance over time with the 10 m line and the trajectories.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv

from inspection.controllers import lqr_control
from inspection.env import GROUP, InspectionEnv
from inspection.lab.estimator import EstimatorParams, StateEstimator, controller_prefix, filter_prefix
from inspection.lab.frames import LabScale
from inspection.lab.lab_rta import LabRTAParams, SeparationParams, acceleration_bounds, lab_rta_filter
from inspection.lab.loop import LabLoop
from inspection.lab.setup import LabSetup
from inspection.rta.cbf import COLLISION_RADIUS
from inspection.rta.team import MODES
from inspection.rta.transform import SafetyFilter
from inspection.task import pair_distances
from inspection.transforms import observation_norm

F64 = torch.float64
log = logging.getLogger(__name__)
_MIN_DISTANCE = 1e-9  # m


def separation_barriers(position: torch.Tensor, velocity: torch.Tensor,
                        params: SeparationParams = SeparationParams()) -> torch.Tensor:
    """h_ij [..., M, M] m/s for quadrotors at position, velocity [..., M, 3] (lab m, m/s); +inf on the diagonal."""
    return _pair_rows(position, velocity, params)[0]


def _pair_rows(position, velocity, params):
    """(h [..., M, M], n [..., M, M, 3] unit Δp = p_i − p_j, bound [..., M, M]: n·a_i ≥ bound for each j)."""
    M = position.shape[-2]
    dp = position.unsqueeze(-2) - position.unsqueeze(-3)  # [..., i, j, 3] = p_i - p_j
    dv = velocity.unsqueeze(-2) - velocity.unsqueeze(-3)
    d = dp.norm(dim=-1).clamp_min(_MIN_DISTANCE)
    n = dp / d.unsqueeze(-1)
    d_dot = (n * dv).sum(-1)
    gap = d - params.distance
    root = torch.sign(gap) * torch.sqrt(2.0 * params.braking_acceleration * gap.abs())
    h = root + d_dot
    slope = params.braking_acceleration * d_dot / torch.sqrt(2.0 * params.braking_acceleration
                                                              * gap.abs().clamp_min(_MIN_DISTANCE))
    curvature = ((dv * dv).sum(-1) - d_dot**2) / d
    bound = 0.5 * (-params.alpha * h - slope - curvature)
    eye = torch.eye(M, dtype=torch.bool, device=position.device)
    return h.masked_fill(eye, math.inf), n, bound.masked_fill(eye, -math.inf)


def team_lab_rta_filter(position: torch.Tensor, velocity: torch.Tensor, acceleration: torch.Tensor,
                        walls: LabRTAParams = LabRTAParams(),
                        separation: SeparationParams = SeparationParams()) -> dict[str, torch.Tensor]:
    """The lab RTA of M quadrotors at position, velocity [..., M, 3] on their commands [..., M, 3] (lab m/s²):
    the pair separation rows, then the walls (module doc). Returns ``acceleration`` [..., M, 3], ``intervened``
    and ``infeasible`` [..., M] bool, ``h`` [..., M, 6] (the walls') and ``h_pair`` [..., M, M]."""
    position, velocity = position.to(F64), velocity.to(F64)
    desired = acceleration.to(F64)
    h_pair, n, bound = _pair_rows(position, velocity, separation)
    command = desired
    for j in range(position.shape[-2]):
        normal, need = n[..., j, :], bound[..., j]  # vehicle i's row for its pair with j (i = j: no row)
        shortfall = (need - (normal * command).sum(-1)).clamp_min(0.0)
        command = command + shortfall.unsqueeze(-1) * normal
    out = lab_rta_filter(position, velocity, command, walls)  # the sequential projection, then the walls
    joint, solved = _joint_projection(position, velocity, desired, n, bound, walls)
    out["acceleration"] = torch.where(solved.unsqueeze(-1), joint, out["acceleration"])
    if position.shape[-2] > 1:
        team, solved = _team_projection(position, velocity, desired, n, bound, walls)
        out["acceleration"] = torch.where(solved[..., None, None], team, out["acceleration"])
    out["intervened"] = (out["acceleration"] - desired).norm(dim=-1) > walls.intervention_tol
    out["h_pair"] = h_pair
    return out


def _joint_projection(position, velocity, desired, n, bound, walls):
    """Each vehicle's command projected onto its pair rows and the walls' bounds at once (one 3-variable QP per
    vehicle, ``inspection.rta.qp.solve_qp_exact``): ``(acceleration [..., M, 3], solved [..., M])``, solved where
    the walls' axes are feasible and the QP is. Elsewhere the walls have the last word (the caller's fallback)."""
    from inspection.rta.qp import solve_qp_exact

    bounds = acceleration_bounds(position, velocity, walls)
    bottom, top = bounds["bottom"], bounds["top"]
    M = position.shape[-2]
    eye = torch.eye(M, dtype=torch.bool, device=position.device)
    G = torch.where(eye.unsqueeze(-1), 0.0, -n)  # n·a_i >= bound  <=>  -n·a_i <= -bound; no row for i = j
    b = torch.where(eye, 1.0, -bound)
    shape = desired.shape
    u, feasible, _ = solve_qp_exact(G.reshape(-1, M, 3), b.reshape(-1, M), desired.reshape(-1, 3),
                                    bottom.reshape(-1, 3), top.reshape(-1, 3))
    solved = feasible.reshape(shape[:-1]) & (bottom <= top).all(-1) & torch.isfinite(u).all(-1).reshape(shape[:-1])
    return u.reshape(shape), solved


def _team_projection(position, velocity, desired, n, bound, walls):
    """All the vehicles' commands projected at once: min sum_i ||a_i - a_des,i||^2 over the team's 3M accelerations
    s.t. every pair's whole row n_ij.(a_i - a_j) >= 2 bound_ij (the two halves added) and each vehicle's wall
    bounds, by the batched dual active-set method (``inspection.rta.qp.solve_qp_active_set``), certified by its KKT
    conditions: ``(acceleration [..., M, 3], solved [...])``. A vehicle pinned at a wall that cannot take its half
    of a row leaves it to its partner here; where the team QP has no certified answer, the per-vehicle QPs and the
    walls' last word stand (the caller's fallback)."""
    from inspection.rta.qp import solve_qp_active_set

    bounds = acceleration_bounds(position, velocity, walls)
    M = position.shape[-2]
    lead = position.shape[:-2]
    first, second = torch.triu_indices(M, M, 1, device=position.device)
    eye = torch.eye(M, dtype=position.dtype, device=position.device)
    normal = n[..., first, second, :]  # [..., P, 3]: n_ij = (p_i - p_j)/d
    # -n.(a_i - a_j) <= -2 bound_ij, on the team's controls [a_0, ..., a_{M-1}]
    C = -((eye[first] - eye[second])[..., :, None] * normal[..., None, :]).reshape(*lead, first.numel(), 3 * M)
    d = -2.0 * bound[..., first, second]
    flat = lambda t, *s: t.reshape(-1, *s)  # noqa: E731
    u, certified, _, _ = solve_qp_active_set(flat(C, first.numel(), 3 * M), flat(d, first.numel()),
                                             flat(desired, 3 * M), flat(bounds["bottom"], 3 * M),
                                             flat(bounds["top"], 3 * M))
    solved = certified & (flat(bounds["bottom"], 3 * M) <= flat(bounds["top"], 3 * M)).all(-1) & torch.isfinite(u).all(-1)
    return u.reshape(desired.shape), solved.reshape(lead)


class TeamLabRTA:
    """``team_lab_rta_filter`` with running counts, the drop-in ``lab_rta`` of ``LabLoop`` (as ``LabRTA``)."""

    def __init__(self, walls: LabRTAParams = LabRTAParams(), separation: SeparationParams = SeparationParams()):
        self.params, self.separation = walls, separation
        self.interventions = 0
        self.infeasible = 0

    def __call__(self, position, velocity, acceleration) -> dict[str, torch.Tensor]:
        out = team_lab_rta_filter(position, velocity, acceleration, self.params, self.separation)
        self.interventions += int(out["intervened"].sum())
        self.infeasible += int(out["infeasible"].sum())
        return out


LOOPS = ("open", "closed")
# the filter's keywords the lab sets itself (the state of its loop, the mode of the run); the rest come from the rta group
LAB_SETS = ("_target_", "enabled", "position_key", "velocity_key", "action_key", "robust_std_key", "mode")


def team_lab_env(num_deputies: int, scale: LabScale, lab: LabSetup, generator: torch.Generator, ticks: int,
                 team_filter: str = "off", separation: SeparationParams = SeparationParams(), batch_size: int = 1,
                 illumination: bool = False, seed: int = 0, loop: str = "open", obs: str = "none",
                 sun_angle_obs: str = "wrapped", estimator: EstimatorParams | None = None,
                 robust: bool = False, rta: Mapping | None = None) -> TransformedEnv:
    """The team's lab for ``batch_size`` teams of ``num_deputies``: the team env at the lab tick (observation
    ``obs``), ``LabLoop`` per deputy (with ``TeamLabRTA``), with ``estimator`` the lab's Kalman estimator per
    vehicle (``StateEstimator(group=...)``), then the team filter (``team_filter``: off or a mode of ``MODES``) on the
    simulated state (``loop="open"``) or on each deputy's state as the lab measures it (``"closed"``: the single
    deputy's closed loop, docs/lab.md: the raw motion capture, or with the estimator its estimate; the
    observation then holds the measured state too, the estimator's smoothed one), then the team policy's float32
    door. ``rta``: ``SafetyFilter``'s other keywords (the rta group's; the lab sets the state keys and the mode).
    ``robust``: the filter's margin is ``rta``'s ``robust_sigmas`` (3) times each deputy's estimate σ (needs the
    estimator reading ``estimate``)."""
    if team_filter not in ("off", *MODES):
        raise ValueError(f"team_filter must be one of {['off', *MODES]}, got {team_filter!r}")
    if loop not in LOOPS:
        raise ValueError(f"loop must be one of {list(LOOPS)}, got {loop!r}")
    if robust and (estimator is None or estimator.filter_reads != "estimate"):
        raise ValueError("robust=true widens the team filter's margin by the estimator's sigma: turn "
                         "the estimator on (estimator.enabled=true) with estimator.filter_reads=estimate")
    closed = loop == "closed"
    base = InspectionEnv(batch_size=batch_size, num_deputies=num_deputies, obs=obs, sun_angle_obs=sun_angle_obs,
                         illumination=illumination, dt=scale.space_dt, max_steps=ticks + 1, seed=seed)
    transforms = [LabLoop(scale, lab, generator, obs=obs, closed=closed, group=GROUP,
                          lab_rta=TeamLabRTA(lab.lab_rta, separation))]
    if estimator is not None:
        transforms.append(StateEstimator(scale, lab.mocap, lab.quadrotor, estimator, obs=obs, closed=closed,
                                         group=GROUP))
    if team_filter != "off":
        prefix = filter_prefix(estimator) if closed else ""
        options = {k: v for k, v in dict(rta or {}).items() if k not in LAB_SETS}
        transforms.append(SafetyFilter(**options, mode=team_filter, position_key=f"{prefix}position",
                                       velocity_key=f"{prefix}velocity",
                                       robust_std_key="estimate_std" if robust else None))
    transforms.append(observation_norm(group=GROUP))
    return TransformedEnv(base, Compose(*transforms))


def collision_course_control(position: torch.Tensor, velocity: torch.Tensor, target: Sequence[int]) -> torch.Tensor:
    """u_i = clip(−K (x_i − x_target(i))) [B, M, 3] N for position, velocity [B, M, 3]: each deputy's LQR toward
    its target's current state (experiment 2's LQR, ``inspection.controllers``)."""
    state = torch.cat([position, velocity], -1).to(F64)
    relative = state - state[:, list(target)]
    return lqr_control(relative.reshape(-1, 6)).reshape(state.shape[0], state.shape[1], 3)


def _target(course: Mapping, M: int) -> list[int]:
    target = course.get("target")
    target = [(i + 1) % M for i in range(M)] if target is None else [int(t) for t in target]
    if len(target) != M or any(t == i or not 0 <= t < M for i, t in enumerate(target)):
        raise ValueError(f"target must give each of the {M} deputies another deputy's index, got {target!r}")
    return target


def run_collision_course(course: Mapping, team_filter: str = "off", lab: LabSetup | None = None,
                         duration: float | None = None, seed: int = 0, loop: str = "open",
                         policy_path: str | None = None, progress=None, estimator: EstimatorParams | None = None,
                         robust: bool = False, rta: Mapping | None = None) -> dict[str, np.ndarray]:
    """One collision course (``course``: ``position_scale``, ``time_scale``, ``initial_position`` and
    ``initial_velocity`` [M][3] space m, m/s, ``sun_angle`` rad, ``duration`` space s, optional ``target``) in the
    open loop (the LQRs and the filter read the simulated state) or the closed loop (both read the measured one),
    with the team filter ``team_filter``. Returns arrays over the K + 1 ticks (the reset and each tick):
    ``time_space`` [K+1] s, ``position`` [K+1, M, 3] space m (simulated), ``quadrotor_lab`` [K+1, M, 6] lab m, m/s,
    ``pair_distance`` [K+1] the closest simulated pair, space m, ``quadrotor_pair_distance`` [K+1] the closest
    quadrotors, lab m, ``lab_rta_interventions`` [] and ``rta_interventions`` [] (ticks × deputies),
    ``chief_distance`` [K+1] the deputy closest to the chief, space m, and ``num_inspected`` [K+1] the team's points.

    ``policy_path``: a trained team (``inspection.train team=M``'s run folder or checkpoint) flies instead of the
    LQRs: its deterministic policy acts at every lab tick on its own observation of the team (the env it trained
    in: obs, Sun-angle encoding, illumination on), measured in the closed loop; ``course["target"]`` is then
    unused. Its team size must be the course's. ``progress(done, total)`` is called after every tick.
    ``estimator``, ``robust``, ``rta``: the closed loop's Kalman estimate, the filter's robust margin and its
    keywords (``team_lab_env``);
    the LQRs then read the smoothed estimate, as the single lab's controllers do."""
    lab = lab or LabSetup()
    duration = float(course["duration"] if duration is None else duration)
    scale = LabScale(course["position_scale"], course["time_scale"], lab.origin, lab.rate_hz)
    ticks = max(1, int(round(duration / scale.space_dt)))
    position = torch.tensor(course["initial_position"], dtype=F64).unsqueeze(0)
    velocity = torch.tensor(course["initial_velocity"], dtype=F64).unsqueeze(0)
    M = position.shape[1]
    policy, keywords = (None, {"obs": "none", "sun_angle_obs": "wrapped", "illumination": False})
    if policy_path is not None:
        from inspection.team.checkpoint import load_team_policy  # the top floor reads the team's checkpoints

        policy, keywords = load_team_policy(policy_path)
        if keywords["num_deputies"] != M:
            raise ValueError(f"{str(policy_path)!r} is a team of {keywords['num_deputies']} deputies; the course "
                             f"starts {M} (give initial_position and initial_velocity for {keywords['num_deputies']})")
    else:
        target = _target(course, M)
    generator = torch.Generator().manual_seed(int(seed))
    env = team_lab_env(M, scale, lab, generator, ticks, team_filter, SeparationParams(**dict(course.get("separation")
                                                                                            or {})), seed=int(seed),
                       loop=loop, obs=keywords["obs"], sun_angle_obs=keywords["sun_angle_obs"],
                       illumination=keywords["illumination"], estimator=estimator, robust=robust,
                       rta=rta)
    seen = controller_prefix(estimator) if loop == "closed" else ""
    read = (f"{seen}position", f"{seen}velocity")
    td = env.reset(TensorDict({GROUP: TensorDict({"position": position, "velocity": velocity}, batch_size=[1, M]),
                               "sun_angle": torch.full((1, 1), float(course["sun_angle"]), dtype=F64)},
                              batch_size=[1]), set_state=True)
    keys = ("position", "quadrotor_lab")
    record = {key: [td[GROUP, key][0]] for key in keys}
    record["num_inspected"] = [td["num_inspected"][0, 0]]
    rta_interventions = 0
    for tick in range(ticks):
        if progress is not None:
            progress(tick, ticks)
        if policy is None:
            td[GROUP, "action"] = collision_course_control(td[GROUP, read[0]], td[GROUP, read[1]], target).float()
        else:
            with torch.no_grad():
                td = policy(td)
        td = env.step(td)["next"]
        for key in keys:
            record[key].append(td[GROUP, key][0])
        record["num_inspected"].append(td["num_inspected"][0, 0])
        if team_filter != "off":
            rta_interventions += int(td[GROUP, "rta_intervened"].sum())
    position = torch.stack(record["position"])
    quadrotor_lab = torch.stack(record["quadrotor_lab"])
    return {
        "time_space": np.arange(ticks + 1) * scale.space_dt,
        "position": position.numpy(),
        "quadrotor_lab": quadrotor_lab.numpy(),
        "pair_distance": pair_distances(position).flatten(1).amin(-1).numpy(),
        "quadrotor_pair_distance": pair_distances(quadrotor_lab[..., :3]).flatten(1).amin(-1).numpy(),
        "lab_rta_interventions": np.int64(env.transform[0].lab_rta.interventions),
        "rta_interventions": np.int64(rta_interventions),
        "chief_distance": position.norm(dim=-1).amin(-1).numpy(),
        "num_inspected": torch.stack(record["num_inspected"]).numpy(),
    }


def inside_aviary(quadrotor_lab: np.ndarray, walls: LabRTAParams = LabRTAParams()) -> bool:
    """Every quadrotor position ``quadrotor_lab`` [..., 6 or 3] lab m inside the aviary's walls."""
    p = np.asarray(quadrotor_lab)[..., :3]
    return bool(((p >= np.asarray(walls.lower)) & (p <= np.asarray(walls.upper))).all())


def figure(runs: Mapping[str, Mapping[str, np.ndarray]], collision_radius: float = COLLISION_RADIUS,
           points: bool = False):
    """The paper-style figure of a course: the closest pair's distance over time per run (the
    ``collision_radius`` line dashed), with ``points`` the team's points inspected over time, and each run's
    trajectories in Hill's y-z plane, where the course runs (space m; o start, x end, * the chief)."""
    from matplotlib.figure import Figure  # the top floor's plotting, scoped: no import-time backend

    panels = 1 + int(points)
    fig = Figure(figsize=(4.0 * (panels + len(runs)), 3.6))
    axes = fig.subplots(1, panels + len(runs))
    for name, run in runs.items():
        axes[0].plot(run["time_space"], run["pair_distance"], label=f"filter {name}")
        if points:
            axes[1].plot(run["time_space"], run["num_inspected"], label=f"filter {name}")
    axes[0].axhline(collision_radius, color="k", ls="--", lw=1, label=f"{collision_radius:g} m")
    axes[0].set(xlabel="time (space s)", ylabel="closest pair distance (m)", ylim=(0, None))
    axes[0].legend(fontsize=8)
    if points:
        axes[1].set(xlabel="time (space s)", ylabel="points inspected by the team", ylim=(0, 100))
        axes[1].legend(fontsize=8)
    for ax, (name, run) in zip(axes[panels:], runs.items()):
        p = run["position"]
        for i in range(p.shape[1]):
            line, = ax.plot(p[:, i, 1], p[:, i, 2], lw=1, label=f"deputy {i}")
            ax.plot(p[0, i, 1], p[0, i, 2], "o", color=line.get_color(), ms=4)
            ax.plot(p[-1, i, 1], p[-1, i, 2], "x", color=line.get_color(), ms=5)
        ax.plot(0, 0, "k*", ms=8)
        ax.set(title=f"filter {name}", xlabel="y along-track (m)", ylabel="z cross-track (m)", aspect="equal")
    axes[panels].legend(fontsize=8)
    fig.tight_layout()
    return fig


def summarize(runs: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, float]]:
    """Per run: the minimum pair distance (space m, simulated), the quadrotors' (lab m), the team filter's and the
    lab RTA's interventions (ticks × deputies), and whether every quadrotor stayed inside the aviary."""
    return {name: {"min_pair_distance_m": float(run["pair_distance"].min()),
                   "min_chief_distance_m": float(run["chief_distance"].min()),
                   "points_inspected": int(run["num_inspected"][-1]),
                   "min_quadrotor_pair_distance_lab_m": float(run["quadrotor_pair_distance"].min()),
                   "rta_interventions": int(run["rta_interventions"]),
                   "lab_rta_interventions": int(run["lab_rta_interventions"]),
                   "inside_aviary": inside_aviary(run["quadrotor_lab"])}
            for name, run in runs.items()}


def results_base(results: str) -> Path:
    """Where ``results=`` writes: a bare name into the run's folder (Hydra's output dir; the working directory
    outside Hydra), a path with a folder in it where it says: the tracked ``results/`` only when asked for."""
    if Path(results).parent != Path("."):
        return Path(results)
    from hydra.core.hydra_config import HydraConfig

    return (Path(HydraConfig.get().runtime.output_dir) if HydraConfig.initialized() else Path.cwd()) / results


def main(cfg) -> dict:
    """``python -m inspection.lab.team +team_experiment=collision_course``: the course with each of ``cfg.rta_settings``,
    the numbers into ``<cfg.results>.json`` (``inspection.results.write_results``) and the figure beside them."""
    from omegaconf import OmegaConf

    from inspection import plots, schema
    from inspection import runs as run_folders
    from inspection.lab.schema import LabTeamConfig
    from inspection.results import write_results
    from inspection.rta.transform import resolved_settings

    with run_folders.discarded_on_failure():  # a bad config leaves no run folder behind
        if cfg.get("team_experiment") is None:
            raise ValueError("choose a course: +team_experiment=collision_course (conf/team_experiment/<name>.yaml)")
        cfg = schema.checked(cfg, LabTeamConfig)
        torch.set_num_threads(int(cfg.num_threads))
        course = OmegaConf.to_container(cfg.team_experiment, resolve=True)
        rta = OmegaConf.to_container(cfg.rta, resolve=True)
        filters = resolved_settings([s for s in cfg.rta_settings if rta["enabled"] or s == "off"], rta["mode"])
        lab = LabSetup.from_config(OmegaConf.to_container(cfg.lab, resolve=True))
        estimator = OmegaConf.to_container(cfg.estimator, resolve=True)
        estimator = EstimatorParams(**estimator) if estimator.pop("enabled") else None
    policy = course.get("policy")
    if policy is not None and not Path(policy).exists():  # a name: one of the shipped policies (package data)
        from inspection import POLICIES_DIR

        policy = str(POLICIES_DIR / policy)
    from inspection.progress import Progress

    runs = {}
    for name in filters:
        shown = Progress(1, f"{course['name']} {cfg.loop} loop, filter {name}", unit="tick", setting=cfg.progress,
                         every=cfg.progress_every, logger=log)

        def progress(done: int, total: int) -> None:
            shown.set_total(total)
            shown.update(done - shown.done)

        runs[name] = run_collision_course(course, name, lab, cfg.duration, int(cfg.seed), cfg.loop, policy, progress,
                                          estimator, bool(cfg.robust), rta)
        shown.update(shown.total - shown.done)
        shown.close()
        log.info("filter %s: %s", name, summarize({name: runs[name]})[name])
    summary = summarize(runs)
    data = {"course": course, "collision_radius_m": COLLISION_RADIUS,
            "separation_lab_m": SeparationParams(**dict(course.get("separation") or {})).distance,
            "duration_space_s": float(runs[filters[0]]["time_space"][-1]), "seed": int(cfg.seed), "loop": cfg.loop,
            "estimator": None if estimator is None else dataclasses.asdict(estimator), "robust": bool(cfg.robust),
            "robust_sigmas": float(cfg.rta.robust_sigmas) if cfg.robust else None, "runs": summary}
    base = results_base(cfg.results)
    path = write_results(f"{base}.json", data)
    if cfg.figures:
        plots.save(figure(runs, points=policy is not None), base)
    print(f"wrote {path}" + (" and its figure (PNG + PDF)" if cfg.figures else ""))
    return summary


if __name__ == "__main__":
    import hydra

    from inspection import runs as run_folders

    from inspection.lab import schema as lab_schema

    lab_schema.register()
    run_folders.register_resolvers()  # before @hydra.main composes conf/lab_team.yaml
    run_folders.cli(hydra.main(version_base="1.3", config_path="../conf", config_name="lab_team")(
        run_folders.one_line_errors(main)))
