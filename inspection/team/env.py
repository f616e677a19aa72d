"""The team env: M deputies inspect one chief together, batched over [B] teams (docs/teams.md).

It runs on the single env's pure functions (``inspection.dynamics``, ``inspection.chief``, the start sampler
and the observation features of ``inspection.env``) and follows torchrl's multi-agent conventions: the
deputies are an agent group, ``deputies``, a sub-tensordict of batch size [B, M] that holds each deputy's
``observation``, ``action``, ``reward`` and ``done``; the team's state (the Sun, the inspected points, the
sensor) and the team's ``done`` sit beside it at batch size [B]. With M = 1 every number equals
``InspectionEnv``'s, bit for bit (tests/test_team_env.py).
"""

from __future__ import annotations

import math
import secrets
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import Compose, DoubleToFloat, EnvBase

from inspection import chief, dynamics
from inspection.constants import EPISODE_STEPS, MAX_DISTANCE
from inspection.env import (
    OBSERVATIONS,
    POSITION_SCALE,
    REWARDS,
    SUN_ANGLE_OBS,
    VELOCITY_SCALE,
    AdaptiveDeltaVScale,
    check_batch_size,
    check_choice,
    check_positive,
    observation_features,
    observation_scale,
    observation_size,
    sample_deputy_starts,
    uniform,
)
from inspection.constants import MAX_DEPUTIES
from inspection.rta.cbf import COLLISION_RADIUS

GROUP = "deputies"  # the agent group's key
DEPUTY_RADIUS = 5.0  # m: two deputies collide when their centres are closer than twice this
START_SEPARATION = 20.0  # m: a deputy drawn closer than this to an earlier one is drawn again (ours)

# the team's state that a step reads back (besides the group's position and velocity)
TEAM_STATE_KEYS = ("sun_angle", "inspected", "first_seen_by", "num_inspected", "cluster_centers", "step_count",
                   "episode_delta_v", "min_chief_distance", "min_pair_distance")
DEPUTY_STATE_KEYS = ("position", "velocity", "episode_delta_v", "episode_reward")
SENSOR_CACHE_KEYS = ("cluster_eligible", "cluster_settled")


def team_observation_size(obs: str, num_deputies: int) -> int:
    """The length of deputy i's observation: its own variant ``obs`` vector, then 6 per teammate."""
    return observation_size(obs) + 6 * (num_deputies - 1)


def pair_distances(position: torch.Tensor) -> torch.Tensor:
    """‖p_i − p_j‖ [B, M, M] m for positions [B, M, 3]; +inf on the diagonal (a deputy is no teammate of itself)."""
    M = position.shape[-2]
    distance = torch.linalg.vector_norm(position.unsqueeze(-2) - position.unsqueeze(-3), dim=-1)
    return distance.masked_fill(torch.eye(M, dtype=torch.bool, device=position.device), math.inf)


def first_seer(seen: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
    """[B, P] int64: the lowest index of the deputies that see each point in ``seen`` [B, M, P], ``before`` [B, P]
    where none does. A loop over the M <= 8 deputies: a reduction over the deputy axis (argmax, amin) is 10-50x
    slower on CPU than M selections."""
    first = before
    for i in reversed(range(seen.shape[1])):
        first = torch.where(seen[:, i], i, first)
    return first


def teammate_features(position: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
    """Per deputy i, its teammates sorted by distance to i (nearest first), each as (p_j − p_i)/100 and
    (v_j − v_i)/0.5: [B, M, 6 (M − 1)] from position, velocity [B, M, 3]. Ties keep the lower index first."""
    B, M, _ = position.shape
    if M == 1:
        return position.new_zeros(B, 1, 0)
    order = pair_distances(position).argsort(dim=-1, stable=True)[..., : M - 1]  # [B, M, M-1]
    rel_p = position.unsqueeze(-3) - position.unsqueeze(-2)  # [B, i, j, 3] = p_j - p_i
    rel_v = velocity.unsqueeze(-3) - velocity.unsqueeze(-2)
    index = order.unsqueeze(-1).expand(B, M, M - 1, 3)
    near_p = rel_p.gather(2, index) / POSITION_SCALE
    near_v = rel_v.gather(2, index) / VELOCITY_SCALE
    return torch.cat([near_p, near_v], dim=-1).flatten(-2)


class TeamInspectionEnv(EnvBase):
    """M deputies inspecting one 99-point chief in CW dynamics, batched over ``batch_size`` [B] teams.

    | | |
    |---|---|
    | action | ``("deputies", "action")`` [B, M, 3] thrust, N, clipped to [-1, 1] per deputy; held for ``dt`` s |
    | observation | ``("deputies", "observation")`` [B, M, n + 6(M−1)] float64: deputy i's own vector of variant ``obs`` (its position and velocity; for "all" the team's n_p, θ_Sun and the direction to the cluster of the team's uninspected lit points nearest to i), then for each teammate, nearest first, (p_j − p_i)/100 and (v_j − v_i)/0.5 |
    | deputy state | ``("deputies", k)``: ``position`` [B, M, 3] m, ``velocity`` [B, M, 3] m/s, ``cluster_direction`` [B, M, 3], per step ``delta_v`` [B, M, 1] m/s and ``crash`` [B, M, 1], so far ``episode_delta_v`` and ``episode_reward`` [B, M, 1] |
    | team state | ``sun_angle`` [B, 1] rad, ``inspected`` [B, 99] (shared: any deputy's sight counts), ``first_seen_by`` [B, 99] int64 (the deputy that saw a point first, lowest index on a tie, −1 not yet), ``num_inspected`` [B, 1], ``cluster_centers`` [B, 10, 3], ``step_count`` [B, 1], ``episode_delta_v`` [B, 1] (sum over deputies), ``min_chief_distance`` and ``min_pair_distance`` [B, 1] m over the episode so far (+inf for M = 1), per step ``success``, ``crash``, ``deputy_collision``, ``out_of_bounds`` [B, 1] |
    | reward | ``("deputies", "reward")`` [B, M, 1]. "paper": 0.1·(new team points) − 0.1·Σ_i Δv_i, the same for every deputy; "act3": 0.01·(new team points) + 1 on success − 1 on any crash or deputy collision, − s·Δv_i for deputy i, s adaptive |
    | start | every deputy from the single env's distribution; a deputy within 20 m of an earlier one is drawn again; θ0 ~ U[0, 2π). A reset tensordict with ``("deputies", "position")``, ``("deputies", "velocity")`` and ``sun_angle`` (no ``_reset``) starts there |
    | end | one for the team: terminated on success (all 99), any deputy's crash (‖p_i‖ < ``crash_radius``), a deputy collision (‖p_i − p_j‖ < ``collision_distance``) or any deputy out of bounds; truncated at ``max_steps``. ``done``, ``terminated``, ``truncated`` [B, 1] and the same under the group [B, M, 1] |
    """

    batch_locked = True
    _supports_set_state = True

    def __init__(
        self,
        batch_size: Sequence[int] | int = (1,),
        num_deputies: int = 2,
        obs: str = "all",
        illumination: bool = True,
        reward: str = "paper",
        crash_radius: float = COLLISION_RADIUS,
        collision_distance: float = 2 * DEPUTY_RADIUS,
        max_distance: float = MAX_DISTANCE,
        max_steps: int = EPISODE_STEPS,
        dt: float = 10.0,
        sun_angle_obs: str = "wrapped",
        start_separation: float = START_SEPARATION,
        sensor: bool | None = None,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ):
        batch_size = check_batch_size(batch_size)
        if isinstance(num_deputies, bool) or not isinstance(num_deputies, int) or not 1 <= num_deputies <= MAX_DEPUTIES:
            raise ValueError(f"num_deputies must be an integer in [1, {MAX_DEPUTIES}], got {num_deputies!r}")
        check_choice("obs", obs, OBSERVATIONS)
        check_choice("reward", reward, REWARDS)
        check_choice("sun_angle_obs", sun_angle_obs, SUN_ANGLE_OBS)
        check_choice("illumination", illumination, (True, False))
        for name, value in (("crash_radius", crash_radius), ("collision_distance", collision_distance),
                            ("max_distance", max_distance), ("dt", dt)):
            check_positive(name, value)
        if isinstance(start_separation, bool) or not isinstance(start_separation, (int, float)) \
                or not 0 <= start_separation <= 50 or not math.isfinite(start_separation):
            raise ValueError(f"start_separation must be a number of m in [0, 50], got {start_separation!r}")
        if not max_distance > crash_radius:
            raise ValueError(f"max_distance must exceed crash_radius ({crash_radius}), got {max_distance}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        super().__init__(batch_size=batch_size, device=device or "cpu")
        self.num_deputies = num_deputies
        self.obs, self.illumination, self.reward_mode = obs, bool(illumination), reward
        self.crash_radius, self.collision_distance = float(crash_radius), float(collision_distance)
        self.max_distance, self.max_steps, self.dt = float(max_distance), max_steps, float(dt)
        self.sun_angle_obs, self.start_separation = sun_angle_obs, float(start_separation)
        wants_sensor = "cluster_direction" in OBSERVATIONS[obs]
        self.sensor = wants_sensor if sensor is None else bool(sensor)
        self.points = chief.inspection_points(device=self.device)
        self.observation_scale = observation_scale(obs, sun_angle_obs).to(self.device)
        self.act3_scale = AdaptiveDeltaVScale(self.device)
        self.rng = torch.Generator(device=self.device)
        self._zeros = None
        self._make_spec()
        self.set_seed(seed)

    @property
    def delta_v_scale(self) -> torch.Tensor:
        """The act3 reward's adaptive Δv scale s (0-dim)."""
        return self.act3_scale.scale

    def _make_spec(self) -> None:
        B, M, f64, dev = self.batch_size, self.num_deputies, torch.float64, self.device
        team = lambda *s, **k: Unbounded(shape=(*B, *s), dtype=k.get("dtype", f64), device=dev)  # noqa: E731
        each = lambda *s: Unbounded(shape=(*B, M, *s), dtype=f64, device=dev)  # noqa: E731
        flag = lambda *s: Binary(n=1, shape=(*B, *s, 1), dtype=torch.bool, device=dev)  # noqa: E731
        P = chief.NUM_POINTS
        deputies = Composite(
            observation=each(team_observation_size(self.obs, M)),
            position=each(3),
            velocity=each(3),
            cluster_direction=Bounded(-1.0, 1.0, shape=(*B, M, 3), dtype=f64, device=dev),
            delta_v=each(1),
            crash=flag(M),
            episode_delta_v=each(1),
            episode_reward=each(1),
            shape=(*B, M),
            device=dev,
        )
        self.observation_spec = Composite(
            {GROUP: deputies},
            sun_angle=team(1),
            inspected=Binary(n=P, shape=(*B, P), dtype=torch.bool, device=dev),
            first_seen_by=Bounded(-1, M - 1, shape=(*B, P), dtype=torch.int64, device=dev),
            num_inspected=Bounded(0, P, shape=(*B, 1), dtype=torch.int64, device=dev),
            cluster_centers=team(chief.MAX_CLUSTERS, 3),
            step_count=Bounded(0, self.max_steps, shape=(*B, 1), dtype=torch.int64, device=dev),
            episode_delta_v=team(1),
            min_chief_distance=team(1),
            min_pair_distance=team(1),
            success=flag(),
            crash=flag(),
            deputy_collision=flag(),
            out_of_bounds=flag(),
            shape=B,
            device=dev,
        )
        if self.sensor:
            self.observation_spec["cluster_eligible"] = Binary(n=P, shape=(*B, P), dtype=torch.bool, device=dev)
            self.observation_spec["cluster_settled"] = flag()
        team_keys = TEAM_STATE_KEYS + (SENSOR_CACHE_KEYS if self.sensor else ())
        self.state_spec = Composite(
            {k: self.observation_spec[k].clone() for k in team_keys},
            **{GROUP: Composite({k: deputies[k].clone() for k in DEPUTY_STATE_KEYS}, shape=(*B, M), device=dev)},
            shape=B,
            device=dev,
        )
        action = Bounded(-dynamics.U_MAX, dynamics.U_MAX, shape=(*B, M, 3), dtype=torch.float32, device=dev)
        self.action_spec = Composite({GROUP: Composite(action=action, shape=(*B, M), device=dev)}, shape=B, device=dev)
        self.reward_spec = Composite({GROUP: Composite(reward=each(1), shape=(*B, M), device=dev)}, shape=B, device=dev)
        ends = lambda *s: dict(done=flag(*s), terminated=flag(*s), truncated=flag(*s))  # noqa: E731
        self.done_spec = Composite(
            {GROUP: Composite(**ends(M), shape=(*B, M), device=dev)}, **ends(), shape=B, device=dev
        )

    # ---------------------------------------------------------------- reset
    def sample_initial_states(self, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``n`` team starts: position, velocity [n, M, 3] and sun angle [n, 1]. Deputy k is drawn from the single
        env's distribution, again while it is within ``start_separation`` of deputy 0..k−1 (so M = 1 draws
        exactly what ``InspectionEnv`` draws)."""
        M = self.num_deputies
        position = torch.empty(n, M, 3, dtype=torch.float64, device=self.device)
        velocity = torch.empty_like(position)
        for k in range(M):
            earlier = position[:, :k]

            def too_close(index, p, v, earlier=earlier):
                if earlier.shape[1] == 0:
                    return torch.zeros(index.shape[0], dtype=torch.bool, device=self.device)
                gap = torch.linalg.vector_norm(earlier[index] - p.unsqueeze(1), dim=-1)
                return (gap < self.start_separation).any(-1)

            position[:, k], velocity[:, k] = sample_deputy_starts(n, self.rng, self.device, reject=too_close)
        return position, velocity, uniform(0.0, 2 * math.pi, (n, 1), self.rng, self.device)

    def _initial(self, position: torch.Tensor, velocity: torch.Tensor, sun_angle: torch.Tensor) -> TensorDict:
        n, M = position.shape[0], self.num_deputies
        zeros = lambda *s, dtype=torch.float64: torch.zeros(n, *s, dtype=dtype, device=self.device)  # noqa: E731
        seen = self._seen(position, chief.lit(sun_angle, self.points) if self.illumination else None)
        inspected = seen.any(1)
        distance = torch.linalg.vector_norm(position, dim=-1)  # [n, M]
        team = {
            "sun_angle": sun_angle,
            "inspected": inspected,
            "first_seen_by": first_seer(seen, torch.full_like(inspected, -1, dtype=torch.int64)),
            "num_inspected": inspected.sum(-1, keepdim=True),
            "step_count": zeros(1, dtype=torch.int64),
            "episode_delta_v": zeros(1),
            "min_chief_distance": distance.amin(-1, keepdim=True),
            "min_pair_distance": pair_distances(position).flatten(1).amin(-1, keepdim=True),
            "success": inspected.all(-1, keepdim=True),
            "crash": zeros(1, dtype=torch.bool),
            "deputy_collision": zeros(1, dtype=torch.bool),
            "out_of_bounds": zeros(1, dtype=torch.bool),
            **self._ends(zeros(1, dtype=torch.bool), zeros(1, dtype=torch.bool)),
        }
        deputies = {
            "position": position,
            "velocity": velocity,
            "delta_v": zeros(M, 1),
            "crash": zeros(M, 1, dtype=torch.bool),
            "episode_delta_v": zeros(M, 1),
            "episode_reward": zeros(M, 1),
        }
        fresh = torch.ones(n, dtype=torch.bool, device=self.device)
        team.update(self._sense(team, deputies, {"cluster_centers": zeros(chief.MAX_CLUSTERS, 3)}, fresh))
        return self._pack(team, deputies, n)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.batch_size[0]
        given = self._given_state(tensordict) if kwargs.get("set_state") else None
        mask = None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                mask = tensordict["_reset"].reshape(B)
            if (GROUP, "_reset") in tensordict.keys(include_nested=True):
                group_mask = tensordict[GROUP, "_reset"].reshape(B, -1).any(-1)
                mask = group_mask if mask is None else mask | group_mask
        if mask is None or mask.all():
            start = given if given is not None else self.sample_initial_states(B)
            return self._initial(*start)
        index = mask.nonzero().squeeze(-1)
        if self._zeros is None:
            self._zeros = self.full_observation_spec.zero().update(self.full_done_spec.zero())
        out = self._zeros.clone()
        keys = [k for k in out.keys(include_nested=True, leaves_only=True)]
        out.update(tensordict.select(*keys, strict=False).clone())  # never write into the caller's tensors
        if index.numel():
            start = [x[index] for x in given] if given is not None else self.sample_initial_states(index.numel())
            fresh = self._initial(*start)
            for key in keys:
                out[key][index] = fresh[key]
        return out

    def _resolve_set_state(self, set_state, tensordict, select_reset_only):
        if set_state is None and not select_reset_only and tensordict is not None:
            keys = tensordict.keys(include_nested=True)
            return (GROUP, "position") in keys and "_reset" not in keys
        return super()._resolve_set_state(set_state, tensordict, select_reset_only)

    def _given_state(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        B, M = self.batch_size[0], self.num_deputies
        shapes = {(GROUP, "position"): (B, M, 3), (GROUP, "velocity"): (B, M, 3), "sun_angle": (B, 1)}
        values = []
        for key, shape in shapes.items():
            if key not in td.keys(include_nested=True):
                raise ValueError(f"a reset to a given state needs {list(shapes)}; {key!r} is missing")
            value = td[key]
            if tuple(value.shape) != shape:
                raise ValueError(f"{key} must have shape {list(shape)}, got {list(value.shape)}")
            value = value.to(device=self.device, dtype=torch.float64)
            if not torch.isfinite(value).all():
                raise ValueError(f"{key} must be finite, got {value.tolist()}")
            values.append(value)
        return tuple(values)

    # ----------------------------------------------------------------- step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B, M = self.batch_size[0], self.num_deputies
        action = tensordict[GROUP, "action"]
        if tuple(action.shape) != (B, M, 3):
            raise ValueError(f"('deputies', 'action') must have shape {[B, M, 3]} (N), got {list(action.shape)}")
        if not torch.isfinite(action).all():
            bad = (~torch.isfinite(action)).any(-1).nonzero().tolist()
            raise ValueError(f"action must be finite; [team, deputy] {bad} got NaN or inf, the state was not advanced")
        group = tensordict[GROUP]
        thrust = dynamics.clip_thrust(action.to(torch.float64))
        state = torch.cat([group["position"], group["velocity"]], dim=-1).reshape(B * M, 6)
        state = dynamics.step(state, thrust.reshape(B * M, 3), self.dt).reshape(B, M, 6)
        position, velocity = state[..., :3], state[..., 3:]
        sun_angle = tensordict["sun_angle"] + dynamics.MEAN_MOTION * self.dt
        lit = chief.lit(sun_angle, self.points) if self.illumination else None
        seen = self._seen(position, lit)  # [B, M, P]
        before = tensordict["inspected"]
        newly = seen & ~before.unsqueeze(1)
        inspected = before | seen.any(1)
        first = first_seer(newly, tensordict["first_seen_by"])
        num_inspected = inspected.sum(-1, keepdim=True)
        step_count = tensordict["step_count"] + 1
        # points seen at reset are paid at the first step
        paid = torch.where(step_count == 1, torch.zeros_like(num_inspected), tensordict["num_inspected"])
        new_points = (num_inspected - paid).to(torch.float64)  # [B, 1]
        delta_v = dynamics.delta_v(thrust, self.dt).unsqueeze(-1)  # [B, M, 1]
        team_delta_v = delta_v.sum(1)  # [B, 1]
        distance = torch.linalg.vector_norm(position, dim=-1)  # [B, M]
        pair = pair_distances(position).flatten(1).amin(-1, keepdim=True)  # [B, 1]
        deputy_crash = (distance < self.crash_radius).unsqueeze(-1)
        success = num_inspected >= chief.NUM_POINTS
        crash = deputy_crash.any(1)
        collision = pair < self.collision_distance
        out_of_bounds = (distance > self.max_distance).any(-1, keepdim=True)
        terminated = success | crash | collision | out_of_bounds
        truncated = step_count >= self.max_steps
        if self.reward_mode == "paper":
            reward = (0.1 * new_points - 0.1 * team_delta_v).unsqueeze(1).expand(B, M, 1)
        else:
            shared = 0.01 * new_points + success.double() - (crash | collision).double()
            reward = shared.unsqueeze(1) - self.delta_v_scale * delta_v
            self.act3_scale.update(terminated | truncated, num_inspected, B)
        team = {
            "sun_angle": sun_angle,
            "inspected": inspected,
            "first_seen_by": first,
            "num_inspected": num_inspected,
            "step_count": step_count,
            "episode_delta_v": tensordict["episode_delta_v"] + team_delta_v,
            "min_chief_distance": torch.minimum(tensordict["min_chief_distance"], distance.amin(-1, keepdim=True)),
            "min_pair_distance": torch.minimum(tensordict["min_pair_distance"], pair),
            "success": success,
            "crash": crash,
            "deputy_collision": collision,
            "out_of_bounds": out_of_bounds,
            **self._ends(terminated, truncated),
        }
        deputies = {
            "position": position,
            "velocity": velocity,
            "delta_v": delta_v,
            "crash": deputy_crash,
            "episode_delta_v": group["episode_delta_v"] + delta_v,
            "episode_reward": group["episode_reward"] + reward,
            "reward": reward,
        }
        fresh = torch.zeros(B, dtype=torch.bool, device=self.device)
        team.update(self._sense(team, deputies, tensordict, fresh, lit))
        return self._pack(team, deputies, B)

    def _ends(self, terminated: torch.Tensor, truncated: torch.Tensor) -> dict:
        return {"done": terminated | truncated, "terminated": terminated, "truncated": truncated}

    def _pack(self, team: dict, deputies: dict, n: int) -> TensorDict:
        """The step's or reset's tensordict: the team's keys at [n], the group's at [n, M] (its ends copy the team's)."""
        M = self.num_deputies
        for key in ("done", "terminated", "truncated"):
            deputies[key] = team[key].unsqueeze(1).expand(n, M, 1).clone()
        deputies["observation"] = self._observation(team, deputies)
        group = TensorDict(deputies, batch_size=[n, M], device=self.device)
        return TensorDict({**team, GROUP: group}, batch_size=[n], device=self.device)

    # -------------------------------------------------------------- sensing
    def _seen(self, position: torch.Tensor, lit: torch.Tensor | None) -> torch.Tensor:
        """[n, M, P] bool: the points each deputy inspects from ``position`` [n, M, 3] under ``lit`` [n, P] (or None)."""
        n, M, _ = position.shape
        seen = chief.visible(position.reshape(n * M, 3), self.points).reshape(n, M, -1)
        return seen & lit.unsqueeze(1) if lit is not None else seen

    def _sense(self, team: dict, deputies: dict, previous, fresh: torch.Tensor, lit: torch.Tensor | None = None) -> dict:
        """The k-means sensor over the team's uninspected (and lit) points, one clustering per team; each deputy's
        ``cluster_direction`` points to the centre nearest to it. ``previous`` as in ``InspectionEnv._sense``."""
        centers = previous["cluster_centers"]
        n, M = centers.shape[0], self.num_deputies
        position = deputies["position"]
        if not self.sensor:
            deputies["cluster_direction"] = torch.zeros_like(position)
            return {"cluster_centers": torch.zeros_like(centers)}
        eligible = ~team["inspected"]
        if self.illumination:
            eligible = eligible & (lit if lit is not None else chief.lit(team["sun_angle"], self.points))
        settled = None
        if "cluster_settled" in previous.keys():
            settled = previous["cluster_settled"].reshape(n) & (previous["cluster_eligible"] == eligible).all(-1)
        centers, active, now_settled = chief.kmeans(self.points, eligible, centers.clone(), fresh, settled=settled)
        direction = chief.nearest_cluster_direction(
            position.reshape(n * M, 3), centers.repeat_interleave(M, 0), active.repeat_interleave(M, 0)
        )
        deputies["cluster_direction"] = direction.reshape(n, M, 3)
        return {"cluster_centers": centers, "cluster_eligible": eligible, "cluster_settled": now_settled.unsqueeze(-1)}

    def _observation(self, team: dict, deputies: dict) -> torch.Tensor:
        n, M = deputies["position"].shape[:2]
        parts = []
        for feature in observation_features(self.obs):
            value = deputies[feature.key] if feature.key in deputies else team[feature.key].unsqueeze(1).expand(n, M, -1)
            value = value.to(torch.float64)
            if feature.key == "sun_angle" and self.sun_angle_obs == "wrapped":
                value = torch.remainder(value + math.pi, 2 * math.pi) - math.pi
            parts.append(value)
        own = torch.cat(parts, dim=-1) * self.observation_scale
        return torch.cat([own, teammate_features(deputies["position"], deputies["velocity"])], dim=-1)

    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(int(seed) if seed is not None else secrets.randbits(31))


def team_observation_norm() -> Compose:
    """The team policy's float32 door: each deputy's ``observation`` and ``reward`` cast to float32 (the state stays
    float64), as :func:`inspection.transforms.observation_norm` does for one deputy."""
    return Compose(DoubleToFloat(in_keys=[(GROUP, "observation"), (GROUP, "reward")]))
