"""The batched inspection environment: a TensorDict-native torchrl ``EnvBase``."""

from __future__ import annotations

import dataclasses
import math
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from inspection import chief, dynamics
from inspection.constants import EPISODE_STEPS, MAX_DISTANCE
from inspection.rta.cbf import COLLISION_RADIUS, barrier_values


SUN_ANGLE_OBS = ("wrapped", "unwrapped")
STATE_KEYS = ("position", "velocity", "sun_angle", "inspected", "num_inspected", "cluster_centers", "step_count",
              "episode_delta_v", "episode_reward")
SENSOR_CACHE_KEYS = ("cluster_eligible", "cluster_settled")  # state of the sensor's cache, only with the sensor on

# docs/observations_and_reward.md, option "act3": adaptive delta-v penalty scale.
ACT3_SCALE_INIT, ACT3_SCALE_MIN, ACT3_SCALE_MAX = 1e-3, 1e-3, 0.1
ACT3_SCALE_STEP, ACT3_SCALE_PERIOD = 5e-5, 1500


def check_choice(name: str, value, allowed: Sequence) -> None:
    """Raise ``ValueError`` naming ``name``, ``value`` and the ``allowed`` ones unless ``value`` is one of them."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


def check_positive(name: str, value) -> None:
    """Raise ``ValueError`` naming ``name`` and ``value`` unless it is a positive finite number (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or not math.isfinite(value):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def check_batch_size(batch_size) -> torch.Size:
    """``B`` or ``[B]`` (an integer >= 1) as ``torch.Size([B])``; a clear error for anything else."""
    given = batch_size
    if isinstance(batch_size, int) and not isinstance(batch_size, bool):
        batch_size = [batch_size]
    if (
        not isinstance(batch_size, (list, tuple, torch.Size))
        or len(batch_size) != 1
        or isinstance(batch_size[0], bool)
        or not isinstance(batch_size[0], int)
        or batch_size[0] < 1
    ):
        raise ValueError(f"batch_size must be an integer B >= 1 or [B], got {given!r}")
    return torch.Size(batch_size)


POSITION_SCALE = 100.0  # m: the paper assumes the task happens within 100 m
VELOCITY_SCALE = 0.5  # m/s: "each velocity value is multiplied by 2"
POINTS_SCALE = 100.0


@dataclass(frozen=True)
class Feature:
    """One block of the observation vector: the state key it reads, its size and its factor (the factor of
    ``sun_angle`` depends on ``sun_angle_obs``: 1/π wrapped, 1 unwrapped)."""

    key: str
    size: int
    scale: float


FEATURES = {
    "position": Feature("position", 3, 1 / POSITION_SCALE),
    "velocity": Feature("velocity", 3, 1 / VELOCITY_SCALE),
    "num_inspected": Feature("num_inspected", 1, 1 / POINTS_SCALE),
    "sun_angle": Feature("sun_angle", 1, 1 / math.pi),
    "cluster_direction": Feature("cluster_direction", 3, 1.0),  # needs the k-means sensor
}
# The observation variants as data: a variant is the features it concatenates, in order. Adding one is an
# entry here and a conf/obs/<name>.yaml (variant: <name>); everything else reads sizes and scales from here.
OBSERVATIONS: dict[str, tuple[str, ...]] = {
    "none": ("position", "velocity"),
    "all": ("position", "velocity", "num_inspected", "sun_angle", "cluster_direction"),
}
OBS_VARIANTS = OBSERVATIONS  # the allowed names (a live view: a variant added to OBSERVATIONS is allowed too)


def observation_features(obs: str) -> tuple[Feature, ...]:
    check_choice("obs", obs, OBSERVATIONS)
    return tuple(FEATURES[name] for name in OBSERVATIONS[obs])


def observation_entries(obs: str) -> dict[str, tuple[slice, float]]:
    """Where each feature of variant ``obs`` sits in its observation vector, and its factor: {key: (slice, scale)}."""
    entries, start = {}, 0
    for feature in observation_features(obs):
        entries[feature.key] = (slice(start, start + feature.size), feature.scale)
        start += feature.size
    return entries


def observation_scale(obs: str = "all", sun_angle_obs: str = "wrapped") -> torch.Tensor:
    """Per-entry factors [n] from the physical observation (m, m/s, count, rad, unit vector) to the
    docs/observations_and_reward.md one: 1/100 for positions, 2 for velocities, 1/100 for n_p, 1/π for a wrapped θ_Sun."""
    check_choice("sun_angle_obs", sun_angle_obs, SUN_ANGLE_OBS)
    scale = []
    for f in observation_features(obs):
        factor = 1.0 if (f.key == "sun_angle" and sun_angle_obs == "unwrapped") else f.scale
        scale += [factor] * f.size
    return torch.tensor(scale, dtype=torch.float64)


def observation_size(obs: str) -> int:
    """Length of the observation vector of variant ``obs`` (6 for "none", 11 for "all")."""
    return sum(f.size for f in observation_features(obs))


@dataclass(frozen=True)
class RewardTerms:
    """The reward as named terms (docs/observations_and_reward.md); per step::

        new_point · (new points) + success · [all inspected] − crash · [crash] − delta_v · Δv

    ``delta_v`` None: the act3 reward's adaptive scale s (:class:`AdaptiveDeltaVScale`) instead of a constant."""

    new_point: float
    delta_v: float | None
    success: float = 0.0
    crash: float = 0.0

    def __post_init__(self):
        for name in ("new_point", "success", "crash") + (("delta_v",) if self.delta_v is not None else ()):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"reward term {name} must be a finite number, got {value!r}")


# The named rewards (``reward="paper"``); a mapping of RewardTerms' fields gives any other.
REWARDS: dict[str, RewardTerms] = {
    "paper": RewardTerms(new_point=0.1, delta_v=0.1),  # 0.1 per new point − 0.1 per m/s: a return is 0.1·n_p − 0.1·ΔV
    "act3": RewardTerms(new_point=0.01, delta_v=None, success=1.0, crash=1.0),  # the reference's training reward
}


def reward_terms(reward) -> RewardTerms:
    """A reward given by name (a key of :data:`REWARDS`), as a mapping of :class:`RewardTerms` fields
    (``{new_point: 0.2, delta_v: 0.1}``), or as terms."""
    if isinstance(reward, RewardTerms):
        return reward
    if isinstance(reward, str):
        check_choice("reward", reward, REWARDS)
        return REWARDS[reward]
    if isinstance(reward, Mapping):
        fields = [f.name for f in dataclasses.fields(RewardTerms)]
        unknown = sorted(set(reward) - set(fields))
        if unknown or not {"new_point", "delta_v"} <= set(reward):
            raise ValueError(f"reward terms are {fields} (new_point and delta_v required), got {dict(reward)!r}")
        return RewardTerms(**reward)
    raise ValueError(f"reward must be one of {list(REWARDS)} or a mapping of reward terms, got {reward!r}")


def step_reward(terms: RewardTerms, new_points: torch.Tensor, delta_v: torch.Tensor, success: torch.Tensor,
                crash: torch.Tensor, delta_v_scale: torch.Tensor) -> torch.Tensor:
    """One step's reward [..., 1] from the step's new points, Δv (m/s), success and crash flags [..., 1]."""
    reward = terms.new_point * new_points
    if terms.success:
        reward = reward + terms.success * success.double()
    if terms.crash:
        reward = reward - terms.crash * crash.double()
    return reward - (delta_v_scale if terms.delta_v is None else terms.delta_v) * delta_v


class AdaptiveDeltaVScale:
    """The act3 reward's adaptive Δv penalty scale s (docs/observations_and_reward.md): starts at 0.001, stays in
    [0.001, 0.1]; every 1500 env steps, s += 5e-5 if the mean inspected fraction of the episodes finished since
    the last update is >= 0.9, s -= 5e-5 if it is <= 0.8. Its state: ``scale``, the finished episodes' sums and
    the env-step count.

    ``groups=G``: G scales in one env of G equal blocks of envs (a population's members,
    ``inspection.population``), each adapted on its own block's episodes and env steps as a separate run's env
    adapts its own; ``scale`` is then [G] and :meth:`per_env` spreads it over the envs."""

    def __init__(self, device=None, groups: int | None = None):
        shape = () if groups is None else (groups,)
        self.groups = groups
        self.scale = torch.full(shape, ACT3_SCALE_INIT, dtype=torch.float64, device=device)
        self._fraction_sum = torch.zeros(shape, dtype=torch.float64, device=device)
        self._count = torch.zeros(shape, dtype=torch.float64, device=device)
        self.env_steps = 0

    def per_env(self, num_envs: int) -> torch.Tensor:
        """The scale the reward of ``num_envs`` envs reads: 0-dim, or with groups [num_envs, 1] (group g's over its
        block of num_envs / G envs)."""
        if self.groups is None:
            return self.scale
        return self.scale.repeat_interleave(num_envs // self.groups).unsqueeze(-1)

    def update(self, done: torch.Tensor, num_inspected: torch.Tensor, steps: int) -> None:
        """After ``steps`` env steps that ended the episodes flagged in ``done`` [B, 1] with ``num_inspected`` [B, 1]."""
        fraction = num_inspected.to(torch.float64) / chief.NUM_POINTS
        if self.groups is None:
            self._fraction_sum += (fraction * done).sum()
            self._count += done.sum()
        else:  # each group its own block of envs, and so steps / G env steps
            self._fraction_sum += (fraction * done).reshape(self.groups, -1).sum(-1)
            self._count += done.reshape(self.groups, -1).sum(-1)
            steps //= self.groups
        before, self.env_steps = self.env_steps, self.env_steps + steps
        if self.env_steps // ACT3_SCALE_PERIOD == before // ACT3_SCALE_PERIOD:
            return
        mean = self._fraction_sum / self._count.clamp_min(1.0)
        any_finished = self._count > 0
        change = torch.where(mean >= 0.9, ACT3_SCALE_STEP, torch.where(mean <= 0.8, -ACT3_SCALE_STEP, 0.0))
        self.scale.copy_((self.scale + change * any_finished).clamp(ACT3_SCALE_MIN, ACT3_SCALE_MAX))
        self._fraction_sum.zero_()
        self._count.zero_()

    def state_dict(self, group: int | None = None) -> dict:
        """Everything the next update depends on (a checkpoint holds it: a resumed run adapts as the run would);
        ``group``: that group's alone, as a separate run's env would hold it."""
        pick = (lambda t: t.clone()) if group is None else (lambda t: t[group].clone())
        return {"delta_v_scale": pick(self.scale), "fraction_sum": pick(self._fraction_sum),
                "count": pick(self._count), "env_steps": self.env_steps}

    def load_state_dict(self, state: dict) -> None:
        """In place (the env's reward reads ``scale``); a state holding only ``delta_v_scale`` keeps the rest."""
        self.scale.copy_(state["delta_v_scale"])
        if "fraction_sum" in state:
            self._fraction_sum.copy_(state["fraction_sum"])
            self._count.copy_(state["count"])
            self.env_steps = int(state["env_steps"])


def uniform(low: float, high: float, shape, generator: torch.Generator, device) -> torch.Tensor:
    """float64 draws from U[low, high) of ``shape`` with ``generator``."""
    return low + (high - low) * torch.rand(shape, dtype=torch.float64, generator=generator, device=device)


def sample_deputy_starts(
    n: int, generator: torch.Generator, device, reject=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` start states of docs/observations_and_reward.md: position [n, 3] m, velocity [n, 3] m/s.

    Radius ~ U[50, 100] m and speed ~ U[0, 0.3] m/s, each with a direction uniform in azimuth and elevation
    angle; a state where one of the six CBFs is negative is drawn again. ``reject(index [m], position [m, 3],
    velocity [m, 3]) -> [m] bool`` adds a rule of the caller's (the team's spacing): rows it flags are drawn again.
    """

    def direction(m: int) -> torch.Tensor:
        azimuth = uniform(0.0, 2 * math.pi, (m, 1), generator, device)
        elevation = uniform(-math.pi / 2, math.pi / 2, (m, 1), generator, device)
        return torch.cat([elevation.cos() * azimuth.cos(), elevation.cos() * azimuth.sin(), elevation.sin()], dim=-1)

    position = torch.empty(n, 3, dtype=torch.float64, device=device)
    velocity = torch.empty_like(position)
    todo = torch.arange(n, device=device)
    while todo.numel():
        m = todo.numel()
        position[todo] = uniform(50.0, 100.0, (m, 1), generator, device) * direction(m)
        velocity[todo] = uniform(0.0, 0.3, (m, 1), generator, device) * direction(m)
        again = (barrier_values(torch.cat([position[todo], velocity[todo]], dim=-1)) < 0).any(-1)
        if reject is not None:
            again = again | reject(todo, position[todo], velocity[todo])
        todo = todo[again]
    return position, velocity


class InspectionEnv(EnvBase):
    """Spacecraft inspection of a 99-point chief in CW dynamics, batched over ``batch_size`` [B].

    | | |
    |---|---|
    | action | ``action`` [B, 3] thrust, N, clipped to [-1, 1] inside the env; held for ``dt`` s |
    | observation | ``observation`` [B, n] float64 (6 for "none", 11 for "all": the features of ``OBSERVATIONS``), docs/observations_and_reward.md: [x, y, z]/100, [vx, vy, vz]/0.5 and, for ``obs="all"``, n_p/100, θ_Sun (wrapped to [-π, π) and /π, or unwrapped rad), the unit vector to the nearest uninspected cluster. :func:`inspection.transforms.observation_norm` casts it to float32 for the policy |
    | state keys | ``position`` [B, 3] m, ``velocity`` [B, 3] m/s, ``sun_angle`` [B, 1] rad (unwrapped, grows at n), ``inspected`` [B, 99] bool, ``num_inspected`` [B, 1], ``cluster_direction`` [B, 3], ``cluster_centers`` [B, 10, 3] m (the sensor's warm start), with the sensor on ``cluster_eligible`` [B, 99] bool and ``cluster_settled`` [B, 1] bool (the points those centres cluster, and whether they are an exact Lloyd fixed point of them: the sensor then skips its pass), ``step_count`` [B, 1] |
    | per step | ``delta_v`` [B, 1] m/s of this step, ``success``, ``crash``, ``out_of_bounds`` [B, 1] bool, ``episode_delta_v`` and ``episode_reward`` [B, 1] so far |
    | reward | named terms (:class:`RewardTerms`, :func:`step_reward`): "paper": 0.1·(new points) − 0.1·Δv, so a return is 0.1·n_p − 0.1·ΔV (points seen at reset are paid at the first step); "act3": 0.01·(new points) + 1 on success − 1 on crash − s·Δv, s adaptive (docs/observations_and_reward.md); or a mapping of the terms |
    | start | r ~ U[50, 100] m, speed ~ U[0, 0.3] m/s, directions uniform in azimuth and elevation angle, θ0 ~ U[0, 2π); resampled while any of the six CBFs of docs/filter.md is negative. ``reset(TensorDict({"position", "velocity", "sun_angle"}))`` without ``_reset`` starts exactly at the given state |
    | end | terminated: all 99 inspected (success), ‖p‖ < ``crash_radius`` (crash), ‖p‖ > ``max_distance`` (out of bounds); truncated: ``max_steps`` steps |

    The k-means cluster sensor runs when ``sensor`` is true (default: only for variants that observe ``cluster_direction``, where the
    policy sees it); otherwise ``cluster_direction`` stays zero.
    """

    batch_locked = True
    _supports_set_state = True

    def __init__(
        self,
        batch_size: Sequence[int] | int = (1,),
        obs: str = "all",
        illumination: bool = True,
        reward: str = "paper",
        crash_radius: float = COLLISION_RADIUS,
        max_distance: float = MAX_DISTANCE,
        max_steps: int = EPISODE_STEPS,
        dt: float = 10.0,
        sun_angle_obs: str = "wrapped",
        sensor: bool | None = None,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ):
        batch_size = check_batch_size(batch_size)
        check_choice("obs", obs, OBS_VARIANTS)
        terms = reward_terms(reward)
        check_choice("sun_angle_obs", sun_angle_obs, SUN_ANGLE_OBS)
        check_choice("illumination", illumination, (True, False))
        for name, value in (("crash_radius", crash_radius), ("max_distance", max_distance), ("dt", dt)):
            check_positive(name, value)
        if not max_distance > crash_radius:
            raise ValueError(f"max_distance must exceed crash_radius ({crash_radius}), got {max_distance}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        super().__init__(batch_size=batch_size, device=device or "cpu")
        self.obs, self.illumination, self.reward_terms = obs, bool(illumination), terms
        self.crash_radius, self.max_distance = float(crash_radius), float(max_distance)
        self.max_steps, self.dt, self.sun_angle_obs = max_steps, float(dt), sun_angle_obs
        wants_sensor = "cluster_direction" in OBSERVATIONS[obs]
        self.sensor = wants_sensor if sensor is None else bool(sensor)
        self.points = chief.inspection_points(device=self.device)
        self.observation_scale = observation_scale(obs, sun_angle_obs).to(self.device)
        # the adaptive Δv scale (act3's; inert with a constant delta_v term) and the episodes since its last update
        self.act3_scale = AdaptiveDeltaVScale(self.device)
        self.rng = torch.Generator(device=self.device)
        self._zeros = None  # the partial reset's template, built on first use
        self._make_spec()
        self.set_seed(seed)

    def _make_spec(self) -> None:
        B, f64 = self.batch_size, torch.float64
        flag = lambda: Binary(n=1, shape=(*B, 1), dtype=torch.bool, device=self.device)  # noqa: E731
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*B, observation_size(self.obs)), dtype=f64),
            position=Unbounded(shape=(*B, 3), dtype=f64),
            velocity=Unbounded(shape=(*B, 3), dtype=f64),
            sun_angle=Unbounded(shape=(*B, 1), dtype=f64),
            inspected=Binary(n=chief.NUM_POINTS, shape=(*B, chief.NUM_POINTS), dtype=torch.bool),
            num_inspected=Bounded(0, chief.NUM_POINTS, shape=(*B, 1), dtype=torch.int64),
            cluster_direction=Bounded(-1.0, 1.0, shape=(*B, 3), dtype=f64),
            cluster_centers=Unbounded(shape=(*B, chief.MAX_CLUSTERS, 3), dtype=f64),
            step_count=Bounded(0, self.max_steps, shape=(*B, 1), dtype=torch.int64),
            delta_v=Unbounded(shape=(*B, 1), dtype=f64),
            episode_delta_v=Unbounded(shape=(*B, 1), dtype=f64),
            episode_reward=Unbounded(shape=(*B, 1), dtype=f64),
            success=flag(),
            crash=flag(),
            out_of_bounds=flag(),
            shape=B,
            device=self.device,
        )
        if self.sensor:
            self.observation_spec["cluster_eligible"] = Binary(
                n=chief.NUM_POINTS, shape=(*B, chief.NUM_POINTS), dtype=torch.bool, device=self.device
            )
            self.observation_spec["cluster_settled"] = flag()
        # What a step reads back: declared as state so that resets and transforms pass it through.
        keys = STATE_KEYS + (SENSOR_CACHE_KEYS if self.sensor else ())
        self.state_spec = Composite({k: self.observation_spec[k].clone() for k in keys}, shape=B, device=self.device)
        self.action_spec = Bounded(-dynamics.U_MAX, dynamics.U_MAX, shape=(*B, 3), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(*B, 1), dtype=f64, device=self.device)
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=B, device=self.device)

    # ---------------------------------------------------------------- reset
    def sample_initial_states(self, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``n`` docs/observations_and_reward.md start states: position [n, 3] m, velocity [n, 3] m/s, sun angle [n, 1] rad."""
        position, velocity = sample_deputy_starts(n, self.rng, self.device)
        return position, velocity, uniform(0.0, 2 * math.pi, (n, 1), self.rng, self.device)

    def _initial(self, position: torch.Tensor, velocity: torch.Tensor, sun_angle: torch.Tensor) -> dict:
        n = position.shape[0]
        zeros = lambda *s, dtype=torch.float64: torch.zeros(n, *s, dtype=dtype, device=self.device)  # noqa: E731
        inspected = chief.inspectable(position, sun_angle, self.points, self.illumination)
        state = {
            "position": position,
            "velocity": velocity,
            "sun_angle": sun_angle,
            "inspected": inspected,
            "num_inspected": inspected.sum(-1, keepdim=True),
            "step_count": zeros(1, dtype=torch.int64),
            "delta_v": zeros(1),
            "episode_delta_v": zeros(1),
            "episode_reward": zeros(1),
            "success": inspected.all(-1, keepdim=True),
            "crash": zeros(1, dtype=torch.bool),
            "out_of_bounds": zeros(1, dtype=torch.bool),
            "done": zeros(1, dtype=torch.bool),
            "terminated": zeros(1, dtype=torch.bool),
            "truncated": zeros(1, dtype=torch.bool),
        }
        fresh = torch.ones(n, dtype=torch.bool, device=self.device)
        centers = zeros(chief.MAX_CLUSTERS, 3)
        state.update(self._sense(state, {"cluster_centers": centers}, fresh))
        state["observation"] = self._observation(state)
        return state

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # torchrl resolves ``set_state``: true when the caller hands over a start state (see
        # ``_resolve_set_state``), false on the collectors' auto-reset path.
        B = self.batch_size[0]
        given = self._given_state(tensordict) if kwargs.get("set_state") else None
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(B)
        if mask is None or mask.all():
            start = given if given is not None else self.sample_initial_states(B)
            return TensorDict(self._initial(*start), batch_size=self.batch_size, device=self.device)
        # A partial reset: new values for the flagged envs only. torchrl merges them into the running
        # batch with the same mask, so the other rows are the input's (or zeros where it has none).
        index = mask.nonzero().squeeze(-1)
        if self._zeros is None:  # zeros from the specs cost milliseconds to build: once, then cloned
            self._zeros = self.full_observation_spec.zero().update(self.full_done_spec.zero())
        out = self._zeros.clone()
        out.update(tensordict.select(*out.keys(), strict=False).clone())  # never write into the caller's tensors
        if index.numel():
            start = [x[index] for x in given] if given is not None else self.sample_initial_states(index.numel())
            for key, value in self._initial(*start).items():
                out[key][index] = value
        return out

    def _resolve_set_state(self, set_state, tensordict, select_reset_only):
        # Our documented API: a reset tensordict with a start state and no ``_reset`` starts there,
        # without torchrl's transition warning; one with ``_reset`` (a partial reset of a running
        # batch, which carries its last state) draws new starts. set_state=True/False forces either.
        if set_state is None and not select_reset_only and tensordict is not None:
            keys = tensordict.keys()
            return "position" in keys and "_reset" not in keys
        return super()._resolve_set_state(set_state, tensordict, select_reset_only)

    def _given_state(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        B = self.batch_size[0]
        shapes = {"position": (B, 3), "velocity": (B, 3), "sun_angle": (B, 1)}
        values = []
        for key, shape in shapes.items():
            if key not in td.keys():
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
        action = tensordict["action"]
        if tuple(action.shape) != (*self.batch_size, 3):
            raise ValueError(f"action must have shape {[*self.batch_size, 3]} (N), got {list(action.shape)}")
        if not torch.isfinite(action).all():
            bad = (~torch.isfinite(action)).any(-1).nonzero().squeeze(-1).tolist()
            raise ValueError(f"action must be finite; envs {bad} got NaN or inf, the state was not advanced")
        thrust = dynamics.clip_thrust(action.to(torch.float64))
        state = torch.cat([tensordict["position"], tensordict["velocity"]], dim=-1)
        state = dynamics.step(state, thrust, self.dt)
        position, velocity = state[..., :3], state[..., 3:]
        sun_angle = tensordict["sun_angle"] + dynamics.MEAN_MOTION * self.dt
        lit = chief.lit(sun_angle, self.points) if self.illumination else None
        seen = chief.visible(position, self.points)
        inspected = tensordict["inspected"] | (seen & lit if lit is not None else seen)
        num_inspected = inspected.sum(-1, keepdim=True)
        step_count = tensordict["step_count"] + 1
        # Points seen at reset are paid at the first step.
        paid = torch.where(step_count == 1, torch.zeros_like(num_inspected), tensordict["num_inspected"])
        new_points = (num_inspected - paid).to(torch.float64)
        delta_v = dynamics.delta_v(thrust, self.dt).unsqueeze(-1)
        distance = position.norm(dim=-1, keepdim=True)
        success = num_inspected >= chief.NUM_POINTS
        crash = distance < self.crash_radius
        out_of_bounds = distance > self.max_distance
        terminated = success | crash | out_of_bounds
        truncated = step_count >= self.max_steps
        done = terminated | truncated
        reward = step_reward(self.reward_terms, new_points, delta_v, success, crash, self.delta_v_scale)
        if self.reward_terms.delta_v is None:
            self.act3_scale.update(done, num_inspected, self.batch_size[0])
        out = {
            "position": position,
            "velocity": velocity,
            "sun_angle": sun_angle,
            "inspected": inspected,
            "num_inspected": num_inspected,
            "step_count": step_count,
            "delta_v": delta_v,
            "episode_delta_v": tensordict["episode_delta_v"] + delta_v,
            "episode_reward": tensordict["episode_reward"] + reward,
            "success": success,
            "crash": crash,
            "out_of_bounds": out_of_bounds,
            "reward": reward,
            "done": done,
            "terminated": terminated,
            "truncated": truncated,
        }
        fresh = torch.zeros(self.batch_size, dtype=torch.bool, device=self.device)
        out.update(self._sense(out, tensordict, fresh, lit))
        out["observation"] = self._observation(out)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    @property
    def delta_v_scale(self) -> torch.Tensor:
        """The act3 reward's adaptive Δv scale s (a 0-dim tensor, or [B, 1] with groups; ``act3_scale`` holds its
        whole state)."""
        return self.act3_scale.per_env(self.batch_size[0])

    # -------------------------------------------------------------- sensing
    def _sense(self, state: dict, previous, fresh: torch.Tensor, lit: torch.Tensor | None = None) -> dict:
        """The k-means cluster sensor over uninspected (and, with illumination, lit) points.

        ``previous`` holds the last step's ``cluster_centers`` and, except at reset, ``cluster_eligible`` and
        ``cluster_settled``: an env whose eligible set has not changed since a call that left its centres an
        exact fixed point keeps them without a Lloyd pass (the pass would return them unchanged). ``lit``:
        the lighting of the points at ``state``'s Sun angle when the caller has it.
        """
        centers = previous["cluster_centers"]
        B = centers.shape[0]
        if not self.sensor:
            return {"cluster_centers": torch.zeros_like(centers), "cluster_direction": torch.zeros_like(state["position"])}
        eligible = ~state["inspected"]
        if self.illumination:
            eligible = eligible & (lit if lit is not None else chief.lit(state["sun_angle"], self.points))
        settled = None
        if "cluster_settled" in previous.keys():
            settled = previous["cluster_settled"].reshape(B) & (previous["cluster_eligible"] == eligible).all(-1)
        centers, active, now_settled = chief.kmeans(self.points, eligible, centers.clone(), fresh, settled=settled)
        direction = chief.nearest_cluster_direction(state["position"], centers, active)
        return {
            "cluster_centers": centers,
            "cluster_direction": direction,
            "cluster_eligible": eligible,
            "cluster_settled": now_settled.unsqueeze(-1),
        }

    def _observation(self, state: dict) -> torch.Tensor:
        parts = []
        for feature in observation_features(self.obs):
            value = state[feature.key].to(torch.float64)
            if feature.key == "sun_angle" and self.sun_angle_obs == "wrapped":
                value = torch.remainder(value + math.pi, 2 * math.pi) - math.pi
            parts.append(value)
        return torch.cat(parts, dim=-1) * self.observation_scale

    def _set_seed(self, seed: int | None) -> None:
        # without a seed, one from the OS: torch.seed() would reseed torch's global generator as a side effect
        self.rng.manual_seed(int(seed) if seed is not None else secrets.randbits(31))
