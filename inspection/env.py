"""The batched inspection environment of one deputy or a team of M: a TensorDict-native torchrl ``EnvBase``.

One class, two layouts (a deputy's keys at the root, or under torchrl's agent group ``deputies``):
docs/teams.md#one-env.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import secrets
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from inspection import attitude, chief, dynamics
from inspection.constants import EPISODE_STEPS, GROUP, MAX_DEPUTIES, MAX_DISTANCE
from inspection.rta.cbf import COLLISION_RADIUS, constraint_costs
from inspection.rta.attitude import start_attitudes
from inspection.task import (
    OBSERVATIONS,
    ACT3_SCALE_INIT,
    SUN_ANGLE_OBS,
    TASKS,
    check_choice,
    first_seer,
    observation_features,
    observation_scale,
    pair_distances,
    reward_terms,
    sample_starts,
    step_reward,
    unit_vectors,
    task_variant,
    team_observation_size,
    teammate_features,
)

DEPUTY_RADIUS = 5.0  # m: two deputies collide when their centres are closer than twice this
START_SEPARATION = 20.0  # m: a deputy drawn closer than this to an earlier one is drawn again (ours)

# What a step reads back: a deputy's (under the group in a team), the team's (at the root), a team's extras, the
# sensor's cache (sensor on only).
DEPUTY_STATE_KEYS = ("position", "velocity", "episode_delta_v", "episode_reward")
STATE_KEYS = ("sun_angle", "inspected", "num_inspected", "cluster_centers", "step_count")
TEAM_STATE_KEYS = ("first_seen_by", "episode_delta_v", "min_chief_distance", "min_pair_distance")
SENSOR_CACHE_KEYS = ("cluster_eligible", "cluster_settled")
WEIGHTED_STATE_KEYS = ("priority", "weights", "inspected_weight")  # the weighted task's, the team's (docs/tasks.md)
ATTITUDE_STATE_KEYS = ("quaternion", "angular_velocity")  # the sixdof task's, the deputy's
START_RATE = 0.01  # rad/s: the sixdof task's start rates are U[-0.01, 0.01] per body axis
ENDS = ("done", "terminated", "truncated")
START_KEYS = ("position", "velocity", "sun_angle")  # what sample_initial_states draws, in order


def check_positive(name: str, value) -> None:
    """Raise ``ValueError`` naming ``name`` and ``value`` unless it is a positive finite number (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or not math.isfinite(value):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def check_batch_size(batch_size) -> torch.Size:
    """``B`` or ``[B]`` (an integer >= 1) as ``torch.Size([B])``; a clear error for anything else."""
    size = [batch_size] if isinstance(batch_size, int) and not isinstance(batch_size, bool) else batch_size
    if not isinstance(size, (list, tuple, torch.Size)) or len(size) != 1 or isinstance(size[0], bool) \
            or not isinstance(size[0], int) or size[0] < 1:
        raise ValueError(f"batch_size must be an integer B >= 1 or [B], got {batch_size!r}")
    return torch.Size(size)


class InspectionEnv(EnvBase):
    """Spacecraft inspection of a 99-point chief in CW dynamics, batched over ``batch_size`` [B] deputies or teams.

    | | |
    |---|---|
    | task | ``task``: "inspection" (the paper's), "weighted" (``half_weighted``) or "sixdof" (:data:`inspection.task.TASKS`, docs/tasks.md) |
    | layout | ``num_deputies=None``: one deputy, keys at [B]; ``num_deputies=M`` (1..8): a deputy's keys (†) under the group ``"deputies"`` at [B, M, ...], the team's at [B] |
    | action † | ``action`` [B, 3] thrust N, clipped to ±1 in the env (sixdof: [B, 6], then body torque N·m, ±0.001); held ``dt`` s |
    | observation † | ``observation`` [B, n] float64, the scaled features of ``OBSERVATIONS[obs]`` (docs/observations_and_reward.md#observation-vectors); a team's: n + 6(M − 1) (docs/teams.md#semantics) |
    | state | ``position`` † [B, 3] m, ``velocity`` † [B, 3] m/s, ``sun_angle`` [B, 1] rad (unwrapped), ``inspected`` [B, 99] bool, ``num_inspected`` [B, 1], ``cluster_direction`` † [B, 3], ``cluster_centers`` [B, 10, 3] m, ``step_count`` [B, 1]; sensor on: ``cluster_eligible`` [B, 99], ``cluster_settled`` [B, 1] bool (docs/chief.md#what-the-project-adds-rules-the-specification-leaves-open); weighted: ``priority`` [B, 3], ``weights`` [B, 99], ``inspected_weight`` W [B, 1]; sixdof: ``quaternion`` † [B, 4], ``angular_velocity`` † [B, 3] rad/s; a team's ``first_seen_by`` [B, 99] int64 (lowest index on a tie, −1 unseen), ``min_chief_distance``, ``min_pair_distance`` [B, 1] m so far (+inf at M = 1) |
    | per step | ``delta_v`` † [B, 1] m/s; ``episode_delta_v`` (and †; the team's the sum), ``episode_reward`` † [B, 1]; ``success``, ``crash`` (and †), ``out_of_bounds``, a team's ``deputy_collision`` [B, 1] bool; ``costs=True``: ``cost`` † [B, 6 + M − 1], ``cost_total`` (and †) [B, 1] (docs/training.md#costs) |
    | reward † | ``reward``, a name or terms (docs/observations_and_reward.md#reward); act3's Δv scale: the attribute ``delta_v_scale`` (0-dim or [B, 1] float64) |
    | start | docs/observations_and_reward.md#start-states (a team's deputies ``start_separation`` m apart); ``reset(TensorDict({"position", "velocity", "sun_angle"}))`` († under the group; optional ``priority``, ``quaternion``, ``angular_velocity``) without ``_reset`` starts exactly there |
    | end | terminated: success, ‖p‖ < ``crash_radius``, ‖p‖ > ``max_distance``, a team's ‖p_i − p_j‖ < ``collision_distance``; truncated at ``max_steps``; a team's copied under the group (docs/observations_and_reward.md#end-of-an-episode) |

    ``sensor`` (default: when the variant observes ``cluster_direction``) runs the k-means sensor; off, the direction is
    zero.
    """

    batch_locked = True
    _supports_set_state = True

    def __init__(self, batch_size: Sequence[int] | int = (1,), obs: str = "all", illumination: bool = True,
                 reward: str | None = None, crash_radius: float = COLLISION_RADIUS, max_distance: float = MAX_DISTANCE,
                 max_steps: int = EPISODE_STEPS, dt: float = 10.0, sun_angle_obs: str = "wrapped",
                 sensor: bool | None = None, device: torch.device | str | None = None, seed: int | None = None,
                 num_deputies: int | None = None, collision_distance: float = 2 * DEPUTY_RADIUS,
                 start_separation: float = START_SEPARATION, task: str = "inspection", half_weighted: bool = False,
                 costs: bool = False):
        batch_size = check_batch_size(batch_size)
        if num_deputies is not None and (isinstance(num_deputies, bool) or not isinstance(num_deputies, int)
                                         or not 1 <= num_deputies <= MAX_DEPUTIES):
            raise ValueError(f"num_deputies must be None (one deputy, flat keys) or an integer in [1, {MAX_DEPUTIES}], "
                             f"got {num_deputies!r}")
        check_choice("task", task, TASKS)
        check_choice("half_weighted", half_weighted, (True, False))
        obs = task_variant(task, obs)  # "all" of the weighted task observes p̂ and W too: "weighted_all"
        reward = TASKS[task].reward if reward is None else reward
        terms = reward_terms(reward)
        if terms.new_weight and not TASKS[task].weighted:
            raise ValueError(f"reward term new_weight pays the inspected weight, which task {task!r} has none of: "
                             f"use task=weighted or new_weight: 0")
        if terms.facing and not TASKS[task].attitude:
            raise ValueError(f"reward term facing pays pointing the camera, which task {task!r} has none of: "
                             f"use task=sixdof or facing: 0")
        check_choice("sun_angle_obs", sun_angle_obs, SUN_ANGLE_OBS)
        check_choice("illumination", illumination, (True, False))
        check_choice("costs", costs, (True, False))
        for name, value in (("crash_radius", crash_radius), ("collision_distance", collision_distance),
                            ("max_distance", max_distance), ("dt", dt)):
            check_positive(name, value)
        if not dt <= dynamics.ORBIT_PERIOD:  # past an orbit a held thrust's drift overflows float32 observations
            raise ValueError(f"dt must be at most one orbit ({dynamics.ORBIT_PERIOD:.0f} s), got {dt!r}")
        if isinstance(start_separation, bool) or not isinstance(start_separation, (int, float)) \
                or not 0 <= start_separation <= 50 or not math.isfinite(start_separation):
            raise ValueError(f"start_separation must be a number of m in [0, 50], got {start_separation!r}")
        if not max_distance > crash_radius:
            raise ValueError(f"max_distance must exceed crash_radius ({crash_radius}), got {max_distance}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        super().__init__(batch_size=batch_size, device=device or "cpu")
        self.num_deputies, self.task = num_deputies, TASKS[task]
        self.half_weighted, self.costs = bool(half_weighted), bool(costs)
        self.obs, self.illumination, self.reward_terms = obs, bool(illumination), terms
        # the reward as given, a name or its terms as plain data: what a checkpoint stores to rebuild the env
        self.reward = reward if isinstance(reward, str) else dataclasses.asdict(terms)
        self.crash_radius, self.collision_distance = float(crash_radius), float(collision_distance)
        self.max_distance, self.max_steps, self.dt = float(max_distance), max_steps, float(dt)
        self.sun_angle_obs, self.start_separation = sun_angle_obs, float(start_separation)
        wants_sensor = "cluster_direction" in OBSERVATIONS[obs]
        self.sensor = wants_sensor if sensor is None else bool(sensor)
        self.points = chief.inspection_points(device=self.device)
        self.observation_scale = observation_scale(obs, sun_angle_obs).to(self.device)
        # act3's Δv scale s: training's curriculum (inspection.task.AdaptiveDeltaVScale) sets it before each step
        self.delta_v_scale = torch.tensor(ACT3_SCALE_INIT, dtype=torch.float64, device=self.device)
        self.rng = torch.Generator(device=self.device)
        self._zeros = None  # the partial reset's template, built on first use
        # the hold at the filter's rate (SafetyFilter sets it; docs/filter.md, "Filtering inside the hold"):
        # hold_filter(state [B, (M,) 13], action [B, (M,) 6], sun_angle [B, 1], dt) -> (state after dt, Δv [B, (M,) 1]
        # m/s), the command filtered at each sub-step's state; one translational deputy's: [B, 6], [B, 3], None, dt
        self.hold_filter = None
        self._make_spec()
        self.set_seed(seed)

    def _key(self, name: str) -> str | tuple[str, str]:
        """Where a deputy's key ``name`` sits: under the group in a team, at the root for one deputy."""
        return (GROUP, name) if self.num_deputies else name

    def _make_spec(self) -> None:
        B, M, f64, dev, P = self.batch_size, self.num_deputies, torch.float64, self.device, chief.NUM_POINTS
        D = (M,) if M else ()  # a deputy's dims after the batch
        real = lambda *s: Unbounded(shape=(*B, *s), dtype=f64, device=dev)  # noqa: E731
        flag = lambda *s: Binary(n=1, shape=(*B, *s, 1), dtype=torch.bool, device=dev)  # noqa: E731
        deputy = {
            "observation": real(*D, team_observation_size(self.obs, M or 1)),
            "position": real(*D, 3),
            "velocity": real(*D, 3),
            "cluster_direction": Bounded(-1.0, 1.0, shape=(*B, *D, 3), dtype=f64, device=dev),
            **({"quaternion": Bounded(-1.0, 1.0, shape=(*B, *D, 4), dtype=f64, device=dev),
                "angular_velocity": real(*D, 3)} if self.task.attitude else {}),
            "delta_v": real(*D, 1),
            "crash": flag(*D),
            "episode_delta_v": real(*D, 1),
            "episode_reward": real(*D, 1),
        }
        if self.costs:  # the rows' violations (rta.cbf.constraint_costs): a learner's cost signal, asked for
            deputy.update(cost=real(*D, 6 + (M or 1) - 1), cost_total=real(*D, 1))
        team = {
            "sun_angle": real(1),
            "inspected": Binary(n=P, shape=(*B, P), dtype=torch.bool, device=dev),
            "num_inspected": Bounded(0, P, shape=(*B, 1), dtype=torch.int64, device=dev),
            "cluster_centers": real(chief.MAX_CLUSTERS, 3),
            "step_count": Bounded(0, self.max_steps, shape=(*B, 1), dtype=torch.int64, device=dev),
            "success": flag(),
            "crash": flag(),
            "out_of_bounds": flag(),
        }
        if self.task.weighted:
            team.update(priority=Bounded(-1.0, 1.0, shape=(*B, 3), dtype=f64, device=dev),
                        weights=Bounded(0.0, 1.0, shape=(*B, P), dtype=f64, device=dev),
                        inspected_weight=Bounded(0.0, 1.0, shape=(*B, 1), dtype=f64, device=dev))
        if self.sensor:
            team.update(cluster_eligible=Binary(n=P, shape=(*B, P), dtype=torch.bool, device=dev),
                        cluster_settled=flag())
        state = STATE_KEYS + (SENSOR_CACHE_KEYS if self.sensor else ()) + (WEIGHTED_STATE_KEYS if self.task.weighted else ())
        ends = lambda *s: {k: flag(*s) for k in ENDS}  # noqa: E731
        own = DEPUTY_STATE_KEYS + (ATTITUDE_STATE_KEYS if self.task.attitude else ())
        box = attitude.action_box(self.task.action_size, torch.float32)
        action = Bounded(-box.expand(*B, *D, -1), box.expand(*B, *D, -1), shape=(*B, *D, box.numel()),
                         dtype=torch.float32, device=dev)  # thrust N, then the sixdof task's torque N·m
        if M:
            team.update(first_seen_by=Bounded(-1, M - 1, shape=(*B, P), dtype=torch.int64, device=dev),
                        episode_delta_v=real(1), min_chief_distance=real(1), min_pair_distance=real(1),
                        deputy_collision=flag(), **({"cost_total": real(1)} if self.costs else {}))
            group = lambda specs: {GROUP: Composite(specs, shape=(*B, M), device=dev)}  # noqa: E731
            self.observation_spec = Composite(group(deputy), **team, shape=B, device=dev)
            self.state_spec = Composite({k: team[k].clone() for k in state + TEAM_STATE_KEYS},
                                        **group({k: deputy[k].clone() for k in own}), shape=B, device=dev)
            self.action_spec = Composite(group({"action": action}), shape=B, device=dev)
            self.reward_spec = Composite(group({"reward": real(M, 1)}), shape=B, device=dev)
            self.done_spec = Composite(group(ends(M)), **ends(), shape=B, device=dev)
            return
        self.observation_spec = Composite({**deputy, **team}, shape=B, device=dev)
        self.state_spec = Composite({k: self.observation_spec[k].clone() for k in own + state}, shape=B, device=dev)
        self.action_spec = action
        self.reward_spec = real(1)
        self.done_spec = Composite(ends(), shape=B, device=dev)

    # ---------------------------------------------------------------- reset
    def sample_initial_states(self, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``n`` starts: position [n, 3] m, velocity [n, 3] m/s (a team's [n, M, 3]), sun angle [n, 1] rad."""
        position, velocity, sun_angle = sample_starts(n, self.num_deputies or 1, self.start_separation, self.rng,
                                                      self.device, self.task.starts)
        if not self.num_deputies:
            position, velocity = position.squeeze(1), velocity.squeeze(1)
        return position, velocity, sun_angle

    def _initial(self, position: torch.Tensor, velocity: torch.Tensor, sun_angle: torch.Tensor,
                 priority: torch.Tensor | None = None, quaternion: torch.Tensor | None = None,
                 angular_velocity: torch.Tensor | None = None) -> dict:
        n, M = position.shape[0], self.num_deputies
        D = (M,) if M else ()
        zeros = lambda *s, dtype=torch.float64: torch.zeros(n, *s, dtype=dtype, device=self.device)  # noqa: E731
        turn = {}
        if self.task.attitude:  # drawn after the starts and p̂: a seed draws the weighted task's starts and p̂
            draw_q, draw_rate = quaternion is None, angular_velocity is None
            priority = unit_vectors(n, self.rng, self.device) if priority is None else priority
            # outside the Sun's keep-out cone (docs/filter.md, "Six degrees of freedom"), as the starts hold the CBFs
            turn["quaternion"] = start_attitudes(sun_angle, self.rng, (n, *D)) if draw_q else quaternion
            turn["angular_velocity"] = (START_RATE * (2 * torch.rand(n, *D, 3, dtype=torch.float64, generator=self.rng,
                                        device=self.device) - 1)) if draw_rate else angular_velocity
        lit = chief.lit(sun_angle, self.points) if self.illumination else None  # for the points seen and the sensor
        seen = self._seen(position, lit, turn.get("quaternion"))
        inspected = seen.any(1) if M else seen
        team = {
            "sun_angle": sun_angle,
            "inspected": inspected,
            "num_inspected": inspected.sum(-1, keepdim=True),
            "step_count": zeros(1, dtype=torch.int64),
            **{k: zeros(1, dtype=torch.bool) for k in ("crash", "out_of_bounds") + ENDS},
        }
        if self.task.weighted:  # p̂ drawn after the starts: a seed draws the same starts as the task's without p̂
            priority = unit_vectors(n, self.rng, self.device) if priority is None else priority
            weights = chief.point_weights(priority, self.points, self.half_weighted)
            inspected_weight = (weights * inspected).sum(-1, keepdim=True)  # W: the inspected points' weight
            team.update(priority=priority, weights=weights, inspected_weight=inspected_weight)
        team["success"] = team[self.task.success_key] >= self.task.success_at
        deputies = {"position": position, "velocity": velocity, "delta_v": zeros(*D, 1),
                    "episode_delta_v": zeros(*D, 1), "episode_reward": zeros(*D, 1), **turn}
        if M:
            team.update(first_seen_by=first_seer(seen, torch.full_like(inspected, -1, dtype=torch.int64)),
                        episode_delta_v=zeros(1),
                        min_chief_distance=torch.linalg.vector_norm(position, dim=-1).amin(-1, keepdim=True),
                        min_pair_distance=pair_distances(position).flatten(1).amin(-1, keepdim=True),
                        deputy_collision=zeros(1, dtype=torch.bool))
            deputies["crash"] = zeros(M, 1, dtype=torch.bool)
        fresh = torch.ones(n, dtype=torch.bool, device=self.device)
        team.update(self._sense(team, deputies, {"cluster_centers": zeros(chief.MAX_CLUSTERS, 3)}, fresh, lit))
        return self._pack(team, deputies, n)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # ``set_state``: true when the caller hands over a start state (``_resolve_set_state``), false on auto-reset
        B = self.batch_size[0]
        given = self._given_state(tensordict) if kwargs.get("set_state") else None
        mask = None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                mask = tensordict["_reset"].reshape(B)
            if self.num_deputies and (GROUP, "_reset") in tensordict.keys(include_nested=True):
                group_mask = tensordict[GROUP, "_reset"].reshape(B, -1).any(-1)
                mask = group_mask if mask is None else mask | group_mask
        if mask is None or mask.all():
            start = given if given is not None else dict(zip(START_KEYS, self.sample_initial_states(B)))
            return TensorDict(self._initial(**start), batch_size=self.batch_size, device=self.device)
        # A partial reset: new values for the flagged envs only. torchrl merges them into the running
        # batch with the same mask, so the other rows are the input's (or zeros where it has none).
        index = mask.nonzero().squeeze(-1)
        if self._zeros is None:  # zeros from the specs cost milliseconds to build: once, then cloned
            self._zeros = self.full_observation_spec.zero().update(self.full_done_spec.zero())
        out = self._zeros.clone()
        keys = out.keys(include_nested=True, leaves_only=True)
        out.update(tensordict.select(*keys, strict=False).clone())  # never write into the caller's tensors
        if index.numel():
            start = ({k: x[index] for k, x in given.items()} if given is not None
                     else dict(zip(START_KEYS, self.sample_initial_states(index.numel()))))
            for key, value in self._initial(**start).items():
                out[key][index] = value
        return out

    def _resolve_set_state(self, set_state, tensordict, select_reset_only):
        # A start state without ``_reset`` starts there (no torchrl transition warning); with ``_reset`` (a partial
        # reset, carrying the batch's last state) new starts are drawn. set_state=True/False forces either.
        if set_state is None and not select_reset_only and tensordict is not None:
            keys = tensordict.keys(include_nested=True)
            return self._key("position") in keys and "_reset" not in keys
        return super()._resolve_set_state(set_state, tensordict, select_reset_only)

    def _given_state(self, td: TensorDictBase) -> dict[str, torch.Tensor]:
        """{position, velocity, sun_angle} and any given ``priority``, ``quaternion`` (both normalised),
        ``angular_velocity``."""
        B, D = self.batch_size[0], (self.num_deputies,) if self.num_deputies else ()
        shapes = {self._key("position"): (B, *D, 3), self._key("velocity"): (B, *D, 3), "sun_angle": (B, 1)}
        needed = list(shapes)
        optional = {"priority": (B, 3)} if self.task.weighted else {}
        optional.update({self._key(k): (B, *D, size) for k, size in (("quaternion", 4), ("angular_velocity", 3))
                         if self.task.attitude})
        shapes.update({k: shape for k, shape in optional.items() if k in td.keys(include_nested=True)})
        values = {}
        for key, shape in shapes.items():
            if key not in td.keys(include_nested=True):
                raise ValueError(f"a reset to a given state needs {needed}; {key!r} is missing")
            value = td[key]
            if tuple(value.shape) != shape:
                raise ValueError(f"{key} must have shape {list(shape)}, got {list(value.shape)}")
            value = value.to(device=self.device, dtype=torch.float64)
            if not torch.isfinite(value).all():
                raise ValueError(f"{key} must be finite, got {value.tolist()}")
            if key in ("priority", self._key("quaternion")):
                norm = torch.linalg.vector_norm(value, dim=-1, keepdim=True)
                if not (norm > 0).all():
                    raise ValueError(f"{key} must be nonzero vectors (a {'direction' if key == 'priority' else 'rotation'}"
                                     f"), got {value.tolist()}")
                value = value / norm
            values[key[-1] if isinstance(key, tuple) else key] = value
        return values

    # ----------------------------------------------------------------- step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B, M = self.batch_size[0], self.num_deputies
        given = tensordict[GROUP] if M else tensordict  # the deputies' keys
        size = self.task.action_size
        action, shape = given["action"], ((B, M, size) if M else (B, size))
        if tuple(action.shape) != shape:
            units = "N, then N·m" if self.task.attitude else "N"
            raise ValueError(f"{self._key('action')} must have shape {list(shape)} ({units}), got {list(action.shape)}")
        if not torch.isfinite(action).all():
            bad = (~torch.isfinite(action)).any(-1).nonzero().squeeze(-1).tolist()
            raise ValueError(f"action must be finite; {'[team, deputy]' if M else 'envs'} {bad} got NaN or inf, the "
                             f"state was not advanced")
        thrust = dynamics.clip_thrust(action[..., :3].to(torch.float64))  # body axes for the sixdof task
        turn, hold_delta_v = {}, None
        if self.task.attitude:
            state = torch.cat([given[k] for k in ("position", "velocity") + ATTITUDE_STATE_KEYS], dim=-1)
            if self.hold_filter is None:
                state = attitude.step(state, action.to(torch.float64), self.dt)
            else:
                state, hold_delta_v = self.hold_filter(state, action.to(torch.float64), tensordict["sun_angle"], self.dt)
            turn = {"quaternion": state[..., 6:10], "angular_velocity": state[..., 10:]}
        else:
            state = torch.cat([given["position"], given["velocity"]], dim=-1)
            if self.hold_filter is None:
                state = dynamics.step(state.reshape(-1, 6), thrust.reshape(-1, 3), self.dt).reshape(state.shape)
            else:
                state, hold_delta_v = self.hold_filter(state, thrust, None, self.dt)
        position, velocity = state[..., :3], state[..., 3:6]
        sun_angle = tensordict["sun_angle"] + dynamics.MEAN_MOTION * self.dt
        lit = chief.lit(sun_angle, self.points) if self.illumination else None
        seen = self._seen(position, lit, turn.get("quaternion"))
        before = tensordict["inspected"]
        inspected = before | (seen.any(1) if M else seen)
        num_inspected = inspected.sum(-1, keepdim=True)
        step_count = tensordict["step_count"] + 1
        # Points seen at reset are paid at the first step.
        paid = torch.where(step_count == 1, torch.zeros_like(num_inspected), tensordict["num_inspected"])
        new_points = (num_inspected - paid).to(torch.float64)
        weighted = {}
        if self.task.weighted:  # W and its step's gain, paid as the points are
            weighted = {k: tensordict[k] for k in ("priority", "weights")}
            weighted["inspected_weight"] = weight = (tensordict["weights"] * inspected).sum(-1, keepdim=True)
            new_weight = weight - torch.where(step_count == 1, torch.zeros_like(weight), tensordict["inspected_weight"])
        delta_v = dynamics.delta_v(thrust, self.dt).unsqueeze(-1) if hold_delta_v is None else hold_delta_v  # [B, (M,) 1]
        distance = torch.linalg.vector_norm(position, dim=-1, keepdim=True)
        success = {"num_inspected": num_inspected, **weighted}[self.task.success_key] >= self.task.success_at
        crash, out_of_bounds = distance < self.crash_radius, distance > self.max_distance
        terms, scale, time = self.reward_terms, self.delta_v_scale, step_count * self.dt
        facing = None  # f (each deputy's): the boresight against the direction to the chief
        if self.task.attitude:
            facing = -(attitude.boresight(turn["quaternion"]) * position).sum(-1, keepdim=True) / distance.clamp_min(1e-12)
        if M:  # the team's ends, points and Δv: any deputy's, the union's, the sum; a deputy's own f
            deputy_crash, crash, out_of_bounds = crash, crash.any(1), out_of_bounds.any(1)
            pair = pair_distances(position).flatten(1).amin(-1, keepdim=True)
            collision = pair < self.collision_distance
            team_delta_v = delta_v.sum(1)
            charged = team_delta_v.unsqueeze(1) if terms.team_delta_v else delta_v
            reward = step_reward(terms, new_points.unsqueeze(1), charged, success.unsqueeze(1),
                                 (crash | collision).unsqueeze(1), scale.unsqueeze(1) if scale.dim() else scale,
                                 new_weight.unsqueeze(1) if weighted else None, out_of_bounds.unsqueeze(1),
                                 time.unsqueeze(1), facing).expand(B, M, 1)
            terminated = success | crash | collision | out_of_bounds
        else:
            reward = step_reward(terms, new_points, delta_v, success, crash, scale, new_weight if weighted else None,
                                 out_of_bounds, time, facing)
            terminated = success | crash | out_of_bounds
        truncated = step_count >= self.max_steps
        done = terminated | truncated
        team = {
            "sun_angle": sun_angle,
            "inspected": inspected,
            "num_inspected": num_inspected,
            "step_count": step_count,
            "success": success,
            "crash": crash,
            "out_of_bounds": out_of_bounds,
            "done": done,
            "terminated": terminated,
            "truncated": truncated,
            **weighted,
        }
        deputies = {
            "position": position,
            "velocity": velocity,
            "delta_v": delta_v,
            "episode_delta_v": given["episode_delta_v"] + delta_v,
            "episode_reward": given["episode_reward"] + reward,
            "reward": reward,
            **turn,
        }
        if M:
            team.update(first_seen_by=first_seer(seen & ~before.unsqueeze(1), tensordict["first_seen_by"]),
                        episode_delta_v=tensordict["episode_delta_v"] + team_delta_v,
                        min_chief_distance=torch.minimum(tensordict["min_chief_distance"], distance.amin(1)),
                        min_pair_distance=torch.minimum(tensordict["min_pair_distance"], pair),
                        deputy_collision=collision)
            deputies["crash"] = deputy_crash
        fresh = torch.zeros(B, dtype=torch.bool, device=self.device)
        team.update(self._sense(team, deputies, tensordict, fresh, lit))
        return TensorDict(self._pack(team, deputies, B), batch_size=self.batch_size, device=self.device)

    def _pack(self, team: dict, deputies: dict, n: int) -> dict:
        """A step's or reset's entries at [n]; a team's deputy keys under the group at [n, M], ends copied."""
        deputies["observation"] = self._observation(team, deputies)
        if self.costs:
            deputies["cost"], deputies["cost_total"], team["cost_total"] = constraint_costs(
                torch.cat([deputies["position"], deputies["velocity"]], -1))
        M = self.num_deputies
        if not M:
            return {**team, **deputies}
        for key in ENDS:
            deputies[key] = team[key].unsqueeze(1).expand(n, M, 1).clone()
        return {**team, GROUP: TensorDict(deputies, batch_size=[n, M], device=self.device)}

    # -------------------------------------------------------------- sensing
    def _seen(self, position: torch.Tensor, lit: torch.Tensor | None, quaternion: torch.Tensor | None = None) -> torch.Tensor:
        """[n, (M,) P] bool inspected from ``position`` [n, (M,) 3] under ``lit`` [n, P] (None: no illumination), in
        view of ``quaternion`` [n, (M,) 4] when given."""
        seen = chief.visible(position.reshape(-1, 3), self.points).reshape(*position.shape[:-1], -1)
        if quaternion is not None:
            seen = seen & attitude.in_view(position, quaternion, self.points)
        if lit is None:
            return seen
        return seen & (lit.unsqueeze(1) if self.num_deputies else lit)

    def _sense(self, team: dict, deputies: dict, previous, fresh: torch.Tensor, lit: torch.Tensor | None) -> dict:
        """The k-means sensor (docs/chief.md#the-cluster-sensor-ups), one clustering per env or team: sets each
        deputy's ``cluster_direction`` in ``deputies``; returns the cluster state keys. ``lit``: [n, P] (None: no
        illumination)."""
        centers, position, M = previous["cluster_centers"], deputies["position"], self.num_deputies
        n = centers.shape[0]
        if not self.sensor:
            deputies["cluster_direction"] = torch.zeros_like(position)
            return {"cluster_centers": torch.zeros_like(centers)}
        eligible = ~team["inspected"]
        if self.illumination:
            eligible = eligible & lit
        if self.task.weighted:  # a point of no weight is not worth a visit
            eligible = eligible & (team["weights"] > 0)
        settled = None
        if "cluster_settled" in previous.keys():
            settled = previous["cluster_settled"].reshape(n) & (previous["cluster_eligible"] == eligible).all(-1)
        centers, active, now_settled = chief.kmeans(self.points, eligible, centers.clone(), fresh, settled=settled)
        if M:
            direction = chief.nearest_cluster_direction(
                position.reshape(n * M, 3), centers.repeat_interleave(M, 0), active.repeat_interleave(M, 0)
            ).reshape(n, M, 3)
        else:
            direction = chief.nearest_cluster_direction(position, centers, active)
        deputies["cluster_direction"] = direction
        return {"cluster_centers": centers, "cluster_eligible": eligible, "cluster_settled": now_settled.unsqueeze(-1)}

    def _observation(self, team: dict, deputies: dict) -> torch.Tensor:
        M = self.num_deputies
        parts = []
        for feature in observation_features(self.obs):
            if feature.key in deputies:
                value = deputies[feature.key]
            else:  # the team's, the same for each of its deputies
                value = team[feature.key].unsqueeze(1).expand(-1, M, -1) if M else team[feature.key]
            value = value.to(torch.float64)
            if feature.key == "sun_angle" and self.sun_angle_obs == "wrapped":
                value = torch.remainder(value + math.pi, 2 * math.pi) - math.pi
            parts.append(value)
        own = torch.cat(parts, dim=-1) * self.observation_scale
        return torch.cat([own, teammate_features(deputies["position"], deputies["velocity"])], dim=-1) if M else own

    def _set_seed(self, seed: int | None) -> None:
        # without a seed, one from the OS: torch.seed() would reseed torch's global generator as a side effect
        if seed is not None and not (isinstance(seed, numbers.Integral) and 0 <= seed < 2**64):
            raise ValueError(f"seed must be an integer in [0, 2**64), got {seed!r}")
        self.rng.manual_seed(int(seed) if seed is not None else secrets.randbits(31))
