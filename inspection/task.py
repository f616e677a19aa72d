"""The inspection tasks as data: tasks, observation features, reward terms, act3's adaptive Δv scale and starts.

Pure batched functions that :class:`inspection.env.InspectionEnv` composes (docs/tasks.md,
docs/observations_and_reward.md)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch

from inspection import attitude, chief
from inspection.constants import check_choice  # also imported from here by other modules
from inspection.rta.cbf import barrier_values

SUN_ANGLE_OBS = ("wrapped", "unwrapped")

# docs/observations_and_reward.md, option "act3": adaptive delta-v penalty scale.
ACT3_SCALE_INIT, ACT3_SCALE_MIN, ACT3_SCALE_MAX = 1e-3, 1e-3, 0.1
ACT3_SCALE_STEP, ACT3_SCALE_PERIOD = 5e-5, 1500


POSITION_SCALE = 100.0  # m: the paper assumes the task happens within 100 m
VELOCITY_SCALE = 0.5  # m/s: "each velocity value is multiplied by 2"
POINTS_SCALE = 100.0


@dataclass(frozen=True)
class Feature:
    """One block of the observation vector: state key, size, factor (``sun_angle``'s: 1/π wrapped, 1 unwrapped)."""

    key: str
    size: int
    scale: float


FEATURES = {
    "position": Feature("position", 3, 1 / POSITION_SCALE),
    "velocity": Feature("velocity", 3, 1 / VELOCITY_SCALE),
    "num_inspected": Feature("num_inspected", 1, 1 / POINTS_SCALE),
    "sun_angle": Feature("sun_angle", 1, 1 / math.pi),
    "cluster_direction": Feature("cluster_direction", 3, 1.0),  # needs the k-means sensor
    "priority": Feature("priority", 3, 1.0),  # the weighted task's p̂, a unit vector
    "inspected_weight": Feature("inspected_weight", 1, 1.0),  # the weighted task's W in [0, 1]
    # the sixdof task's: ω over the rate limit (1 at 2°/s), q a unit quaternion as it is
    "angular_velocity": Feature("angular_velocity", 3, 1 / attitude.RATE_MAX),
    "quaternion": Feature("quaternion", 4, 1.0),
}


@dataclass(frozen=True)
class Task:
    """What differs between the tasks (docs/tasks.md): features observed after the variant's, the default reward
    (a key of :data:`REWARDS`), success (``success_key`` >= ``success_at``), start directions (:func:`sample_starts`),
    weighted points, an attitude."""

    features: tuple[str, ...] = ()
    reward: str = "paper"
    success_key: str = "num_inspected"
    success_at: float = chief.NUM_POINTS
    starts: str = "angles"
    weighted: bool = False
    attitude: bool = False

    @property
    def action_size(self) -> int:
        """3 (thrust N), or 6 with an attitude (then torque N·m)."""
        return 6 if self.attitude else 3


WEIGHTED_SUCCESS = 0.95  # W at which the weighted task succeeds
# A new task: one entry here and a conf/env/<name>.yaml (task: <name>).
TASKS: dict[str, Task] = {
    "inspection": Task(),  # the paper's: every point counts the same, success at all 99
    "weighted": Task(features=("priority", "inspected_weight"), reward="weighted", success_key="inspected_weight",
                     success_at=WEIGHTED_SUCCESS, starts="sphere", weighted=True),
    "sixdof": Task(features=("angular_velocity", "quaternion", "priority", "inspected_weight"), reward="sixdof",
                   success_key="inspected_weight", success_at=WEIGHTED_SUCCESS, starts="sphere", weighted=True,
                   attitude=True),
}
START_DIRECTIONS = ("angles", "sphere")

# A variant is the features it concatenates, in order (docs/observations_and_reward.md#variants-are-data).
OBSERVATIONS: dict[str, tuple[str, ...]] = {
    "none": ("position", "velocity"),
    "all": ("position", "velocity", "num_inspected", "sun_angle", "cluster_direction"),
}
# A task that observes more has its own variants ``<task>_<variant>``: the variant's features, then the task's.
OBSERVATIONS.update({f"{name}_{variant}": features + task.features for name, task in TASKS.items() if task.features
                     for variant, features in list(OBSERVATIONS.items())})
OBS_VARIANTS = OBSERVATIONS  # the allowed names (a live view: a variant added to OBSERVATIONS is allowed too)


def variant_task(obs: str) -> str:
    """The task of variant ``obs``: ``weighted_all`` -> ``weighted``, ``all`` -> ``inspection``."""
    return next((name for name, task in TASKS.items() if task.features and obs.startswith(f"{name}_")), "inspection")


def task_variant(task: str, obs: str) -> str:
    """Variant ``obs`` as ``task`` observes it (``("weighted", "all")`` -> ``weighted_all``; the task's own names
    stay); ``ValueError`` for an unknown task or another task's variant."""
    check_choice("task", task, TASKS)
    name = obs if not TASKS[task].features or variant_task(obs) == task else f"{task}_{obs}"
    if variant_task(name) != task:
        raise ValueError(f"obs {obs!r} is the {variant_task(name)!r} task's variant, not the {task!r} task's")
    if name not in OBSERVATIONS:  # named as a user names it: none, all
        plain = [v for v in OBSERVATIONS if variant_task(v) == "inspection"]
        check_choice("obs", obs, [v for v in plain if not TASKS[task].features or f"{task}_{v}" in OBSERVATIONS])
    return name


def action_size(obs: str) -> int:
    """The action length of variant ``obs``'s task: 3, or 6 for ``sixdof_*``."""
    check_choice("obs", obs, OBSERVATIONS)
    return TASKS[variant_task(obs)].action_size


def observation_features(obs: str) -> tuple[Feature, ...]:
    check_choice("obs", obs, OBSERVATIONS)
    return tuple(FEATURES[name] for name in OBSERVATIONS[obs])


def observation_entries(obs: str) -> dict[str, tuple[slice, float]]:
    """{key: (slice, scale)}: each feature's place in variant ``obs``'s vector, and its factor."""
    entries, start = {}, 0
    for feature in observation_features(obs):
        entries[feature.key] = (slice(start, start + feature.size), feature.scale)
        start += feature.size
    return entries


def observation_scale(obs: str, sun_angle_obs: str) -> torch.Tensor:
    """Per-entry factors [n] float64 from the raw features (m, m/s, count, rad, unit vector) to the observation
    (docs/observations_and_reward.md#observation-vectors)."""
    check_choice("sun_angle_obs", sun_angle_obs, SUN_ANGLE_OBS)
    scale = []
    for f in observation_features(obs):
        factor = 1.0 if (f.key == "sun_angle" and sun_angle_obs == "unwrapped") else f.scale
        scale += [factor] * f.size
    return torch.tensor(scale, dtype=torch.float64)


def observation_size(obs: str) -> int:
    """Length of the observation vector of variant ``obs`` (6 for "none", 11 for "all")."""
    return sum(f.size for f in observation_features(obs))


def team_observation_size(obs: str, num_deputies: int) -> int:
    """Deputy i's observation length: its variant ``obs`` vector, then 6 per teammate."""
    return observation_size(obs) + 6 * (num_deputies - 1)


def pair_distances(position: torch.Tensor) -> torch.Tensor:
    """‖p_i − p_j‖ [B, M, M] m for positions [B, M, 3]; +inf on the diagonal."""
    M = position.shape[-2]
    distance = torch.linalg.vector_norm(position.unsqueeze(-2) - position.unsqueeze(-3), dim=-1)
    return distance.masked_fill(torch.eye(M, dtype=torch.bool, device=position.device), math.inf)


def first_seer(seen: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
    """[B, P] int64: the lowest index of the deputies that see each point in ``seen`` [B, M, P], ``before`` [B, P]
    where none does (a loop over M: faster on CPU than a reduction over the deputy axis)."""
    first = before
    for i in reversed(range(seen.shape[1])):
        first = torch.where(seen[:, i], i, first)
    return first


def teammate_features(position: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
    """[B, M, 6 (M − 1)] from position, velocity [B, M, 3]: per deputy i its teammates nearest first (ties: lower
    index first), each (p_j − p_i)/100, (v_j − v_i)/0.5."""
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


@dataclass(frozen=True)
class RewardTerms:
    """The reward as named terms (docs/observations_and_reward.md#reward-terms-our-addition); per step, deputy i::

        new_point · (new points) + new_weight · (W_t − W_{t−1}) + success · [success] − crash · [crash] − delta_v · Δv
        − out_of_bounds · [out of bounds] + live · [t ≤ live_until] + facing · exp(−(f − 1)² / facing_width)

    ``delta_v`` None: act3's adaptive s (:class:`AdaptiveDeltaVScale`). t: s after the step; f: the cosine between
    boresight and the direction to the chief. ``team_delta_v``: a deputy pays the team's Σ_j Δv_j, or its own
    (docs/teams.md#semantics)."""

    new_point: float
    delta_v: float | None
    success: float = 0.0
    crash: float = 0.0
    team_delta_v: bool = True
    new_weight: float = 0.0
    out_of_bounds: float = 0.0
    live: float = 0.0
    live_until: float = 3000.0  # s
    facing: float = 0.0
    facing_width: float = 0.15

    def __post_init__(self):
        for name in ("new_point", "new_weight", "success", "crash", "out_of_bounds", "live", "live_until", "facing",
                     "facing_width") + (("delta_v",) if self.delta_v is not None else ()):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"reward term {name} must be a finite number, got {value!r}")
        if not isinstance(self.team_delta_v, bool):
            raise ValueError(f"reward term team_delta_v must be true or false, got {self.team_delta_v!r}")
        if not self.facing_width > 0:
            raise ValueError(f"reward term facing_width must be > 0, got {self.facing_width!r}")


# The named rewards (``reward="paper"``); a mapping of RewardTerms' fields gives any other.
REWARDS: dict[str, RewardTerms] = {
    # a return is 0.1·n_p − 0.1·ΔV; in a team one reward, for every deputy
    "paper": RewardTerms(new_point=0.1, delta_v=0.1, team_delta_v=True),
    # the reference's training reward; in a team each deputy pays its own Δv
    "act3": RewardTerms(new_point=0.01, delta_v=None, success=1.0, crash=1.0, team_delta_v=False),
    # the reference's weighted and 6-DOF rewards (docs/tasks.md)
    "weighted": RewardTerms(new_point=0.0, new_weight=1.0, delta_v=1e-3, success=1.0, crash=1.0, team_delta_v=False),
    "sixdof": RewardTerms(new_point=0.0, new_weight=1.0, delta_v=5e-3, success=1.0, crash=1.0, team_delta_v=False,
                          out_of_bounds=1.0, live=1e-3, live_until=3000.0, facing=5e-4, facing_width=0.15),
}


def reward_terms(reward) -> RewardTerms:
    """The terms of a reward given by name (a key of :data:`REWARDS`), as a mapping of fields, or as terms."""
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
                crash: torch.Tensor, delta_v_scale: torch.Tensor, new_weight: torch.Tensor | None = None,
                out_of_bounds: torch.Tensor | None = None, time: torch.Tensor | None = None,
                facing: torch.Tensor | None = None) -> torch.Tensor:
    """One step's reward [..., 1] float64 from [..., 1] new points, Δv m/s, flags, W_t − W_{t−1}, time s and f
    (broadcast: a team's [B, 1, 1] points and flags with its deputies' [B, M, 1] Δv)."""
    reward = terms.new_point * new_points
    if terms.out_of_bounds:
        reward = reward - terms.out_of_bounds * out_of_bounds.double()
    if terms.live:
        reward = reward + terms.live * (time <= terms.live_until).double()
    if terms.facing:
        reward = reward + terms.facing * torch.exp(-((facing - 1.0) ** 2) / terms.facing_width)
    if terms.new_weight:
        reward = reward + terms.new_weight * new_weight
    if terms.success:
        reward = reward + terms.success * success.double()
    if terms.crash:
        reward = reward - terms.crash * crash.double()
    return reward - (delta_v_scale if terms.delta_v is None else terms.delta_v) * delta_v


class AdaptiveDeltaVScale:
    """The act3 reward's Δv curriculum s, the trainer's state.

    Rule: docs/observations_and_reward.md#act3-option-the-references-training-reward. ``groups=G``: [G] ``scale``,
    one per equal block of envs (a population's members), each adapted as a separate run's."""

    def __init__(self, device=None, groups: int | None = None):
        shape = () if groups is None else (groups,)
        self.groups = groups
        self.scale = torch.full(shape, ACT3_SCALE_INIT, dtype=torch.float64, device=device)
        self._fraction_sum = torch.zeros(shape, dtype=torch.float64, device=device)
        self._count = torch.zeros(shape, dtype=torch.float64, device=device)
        self.env_steps = 0

    def per_env(self, num_envs: int) -> torch.Tensor:
        """The env's ``delta_v_scale``: 0-dim, or with groups [num_envs, 1] (group g's over its block)."""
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
        """Everything the next update depends on (a resumed run adapts as the run would); ``group``: that group's
        alone, as a separate run's."""
        pick = (lambda t: t.clone()) if group is None else (lambda t: t[group].clone())
        return {"delta_v_scale": pick(self.scale), "fraction_sum": pick(self._fraction_sum),
                "count": pick(self._count), "env_steps": self.env_steps}

    def load_state_dict(self, state: dict) -> None:
        """In place; a state of ``delta_v_scale`` alone keeps the rest."""
        self.scale.copy_(state["delta_v_scale"])
        if "fraction_sum" in state:
            self._fraction_sum.copy_(state["fraction_sum"])
            self._count.copy_(state["count"])
            self.env_steps = int(state["env_steps"])


def uniform(low: float, high: float, shape, generator: torch.Generator, device) -> torch.Tensor:
    """float64 draws from U[low, high) of ``shape`` with ``generator``."""
    return low + (high - low) * torch.rand(shape, dtype=torch.float64, generator=generator, device=device)


def unit_vectors(n: int, generator: torch.Generator, device) -> torch.Tensor:
    """[n, 3] float64 unit vectors uniform on the sphere (normalised standard normals)."""
    x = torch.randn(n, 3, dtype=torch.float64, generator=generator, device=device)
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(1e-300)


def sample_starts(n: int, num_deputies: int, separation: float, generator: torch.Generator,
                  device, starts: str = "angles") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``n`` starts (docs/observations_and_reward.md#start-states) of ``num_deputies`` M: position [n, M, 3] m,
    velocity [n, M, 3] m/s, sun angle [n, 1] rad.

    Directions uniform in azimuth and elevation (``starts="angles"``) or on the sphere (``"sphere"``); deputy k is
    also redrawn within ``separation`` m of deputies 0..k−1. Drawn deputy by deputy, so deputy 0 draws the same
    whatever M."""

    check_choice("starts", starts, START_DIRECTIONS)

    def direction(m: int) -> torch.Tensor:
        if starts == "sphere":
            return unit_vectors(m, generator, device)
        azimuth = uniform(0.0, 2 * math.pi, (m, 1), generator, device)
        elevation = uniform(-math.pi / 2, math.pi / 2, (m, 1), generator, device)
        return torch.cat([elevation.cos() * azimuth.cos(), elevation.cos() * azimuth.sin(), elevation.sin()], dim=-1)

    position = torch.empty(n, num_deputies, 3, dtype=torch.float64, device=device)
    velocity = torch.empty_like(position)
    for k in range(num_deputies):
        todo = torch.arange(n, device=device)
        while todo.numel():
            m = todo.numel()
            position[todo, k] = p = uniform(50.0, 100.0, (m, 1), generator, device) * direction(m)
            velocity[todo, k] = v = uniform(0.0, 0.3, (m, 1), generator, device) * direction(m)
            again = (barrier_values(torch.cat([p, v], dim=-1)) < 0).any(-1)
            if k:
                gap = torch.linalg.vector_norm(position[todo, :k] - p.unsqueeze(1), dim=-1)
                again = again | (gap < separation).any(-1)
            todo = todo[again]
    return position, velocity, uniform(0.0, 2 * math.pi, (n, 1), generator, device)
