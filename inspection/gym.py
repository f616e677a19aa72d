"""A gymnasium adapter: one unbatched numpy env, ``gymnasium.make("inspection/Inspection-v0", obs="all")``.

The tasks' ids: ``inspection/WeightedInspection-v0``, ``inspection/SixDofInspection-v0``."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict

from inspection import attitude, chief, dynamics
from inspection.constants import check_choice
from inspection.env import InspectionEnv
from inspection.factory import make_env
from inspection.rollout import END_KEYS, episode_metrics
from inspection.task import AdaptiveDeltaVScale, observation_features, observation_scale, observation_size

START_SPEED_BOUND = 10.0  # m/s: starts faster than this (the env's own are <= 0.3 m/s) may leave the box
START_RATE_BOUND = 1.0  # rad/s per axis: the same for the sixdof task's body rates (its own are <= 0.01 rad/s)
STEP_INFO_KEYS = ("num_inspected", "delta_v", "episode_delta_v", "success", "crash", "out_of_bounds", "step_count")
START_KEYS = ("position", "velocity", "sun_angle", "priority", "quaternion", "angular_velocity")  # reset options
RENDER_MODES = (None, "rgb_array")  # rgb_array: a top view of the deputy and the points it has seen
RENDER_SIZE = 128  # pixels


def observation_bounds(env: InspectionEnv, start_speed: float = START_SPEED_BOUND) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) [n] float32 of the observation over any episode of ``env`` that starts within ``max_distance``
    at a speed <= ``start_speed`` m/s.

    |v̇| <= a = √3·u_max/m + 3n²·r (Coriolis turns v without changing |v|) for T = ``max_steps·dt`` s, and the last
    step ends within r = max_distance + v·dt + a·dt², solved by fixed-point passes (3n²·dt·(T + dt) << 1).
    """
    n, duration = dynamics.MEAN_MOTION, env.max_steps * env.dt
    radius = env.max_distance
    for _ in range(20):
        acceleration = math.sqrt(3.0) * dynamics.U_MAX / dynamics.MASS + 3.0 * n**2 * radius
        speed = start_speed + acceleration * duration
        radius = env.max_distance + speed * env.dt + acceleration * env.dt**2
    # θ_Sun wrapped: [-π, π); unwrapped: θ0 in [0, 2π) growing at n
    sun = (-math.pi, math.pi) if env.sun_angle_obs == "wrapped" else (0.0, 2.0 * math.pi + n * duration)
    rate = START_RATE_BOUND + attitude.TORQUE_MAX / attitude.INERTIA * duration  # ω̇ = τ/J exactly (J = J·I)
    bounds = {"position": (-radius, radius), "velocity": (-speed, speed), "num_inspected": (0.0, float(chief.NUM_POINTS)),
              "sun_angle": sun, "cluster_direction": (-1.0, 1.0), "priority": (-1.0, 1.0), "inspected_weight": (0.0, 1.0),
              "quaternion": (-1.0, 1.0), "angular_velocity": (-rate, rate)}
    low, high = [], []
    for feature in observation_features(env.obs):
        low += [bounds[feature.key][0]] * feature.size
        high += [bounds[feature.key][1]] * feature.size
    scale = observation_scale(env.obs, env.sun_angle_obs).numpy()
    return (np.asarray(low) * scale).astype(np.float32), (np.asarray(high) * scale).astype(np.float32)


class InspectionGymEnv(gymnasium.Env):
    """The inspection task for one deputy, unbatched numpy (docs/gymnasium.md).

    | | |
    |---|---|
    | observation | Box [n] float32 (6 | 11; the tasks' variants more), finite: :func:`observation_bounds` |
    | action | Box [3] float32 thrust N in [-1, 1] (the env clips it); sixdof: Box [6], then body torque N·m in ±0.001 |
    | reward | the env's; ``reward="act3"``: its Δv scale adapted by :attr:`curriculum` over this env's episodes |
    | info, every step | ``num_inspected``, ``delta_v`` (this step, m/s), ``episode_delta_v`` (m/s), ``success``, ``crash``, ``out_of_bounds``, ``step_count`` (the weighted tasks' ``inspected_weight``), ``is_success`` (= ``success``) |
    | info, the last step | also ``episode_metrics``: :func:`inspection.rollout.episode_metrics` as floats |
    | episode end | docs/gymnasium.md#episode-end-and-the-time-limit: a length other than ``max_steps`` needs ``max_episode_steps`` too |

    Keywords go to :class:`inspection.env.InspectionEnv`; ``render_mode``: None or ``"rgb_array"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **env_kwargs):
        check_choice("render_mode", render_mode, RENDER_MODES)
        self.render_mode = render_mode
        env_kwargs.pop("batch_size", None)
        obs, sun_angle_obs, seed, device = (env_kwargs.pop(k, default) for k, default in (
            ("obs", "all"), ("sun_angle_obs", "wrapped"), ("seed", None), ("device", None)))
        self._env = make_env(obs, 1, env=env_kwargs, sun_angle_obs=sun_angle_obs, seed=seed, device=device)
        base = self._env.base_env
        self.max_steps = base.max_steps  # steps: the env's own truncation
        low, high = observation_bounds(base)
        self.observation_space = gymnasium.spaces.Box(low, high, shape=(observation_size(base.obs),),
                                                      dtype=np.float32)
        box = base.action_spec.space.high[0].numpy()  # [3] N, or the sixdof task's [6]: then N·m
        self.action_space = gymnasium.spaces.Box(-box, box, dtype=np.float32)
        self._action_size = box.shape[0]
        # act3's Δv curriculum, this env's own (training keeps its own), so a third-party learner trains on the same
        # reward; None for a fixed Δv
        self.curriculum = AdaptiveDeltaVScale(base.device) if base.reward_terms.delta_v is None else None
        self._info_keys = STEP_INFO_KEYS + (("inspected_weight",) if base.task.weighted else ())
        self._td = None

    def _info(self, td, done: bool = False) -> dict:
        info = {k: td[k][0].item() for k in self._info_keys}
        info["is_success"] = info["success"]
        if done:
            keys = END_KEYS + self._info_keys[len(STEP_INFO_KEYS):]  # and the weighted task's W
            info["episode_metrics"] = {k: v.item() for k, v in episode_metrics({k: td[k][0] for k in keys}).items()}
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        start = self._start(options) if options else None
        self._td = self._env.reset(start, set_state=True) if start is not None else self._env.reset()
        return self._td["observation"][0].numpy().copy(), self._info(self._td)

    def _start(self, options: dict) -> TensorDict:
        """The start of ``reset(options=...)``; ``ValueError`` for an unknown key or a start
        :func:`observation_bounds` does not cover."""
        unknown = sorted(map(str, set(options) - set(START_KEYS)))
        if unknown:
            raise ValueError(f"reset options start a state from some of {list(START_KEYS)}, got unknown {unknown}")
        start = TensorDict({k: torch.as_tensor(np.asarray(options[k], dtype=np.float64)).reshape(1, -1)
                            for k in START_KEYS if k in options}, batch_size=[1])
        limits = (("position", self._env.base_env.max_distance, "m from the chief (max_distance)"),
                  ("velocity", START_SPEED_BOUND, "m/s"), ("angular_velocity", START_RATE_BOUND, "rad/s per axis"))
        for key, limit, unit in limits:
            if key in start.keys():
                value = start[key]
                size = value.norm() if key != "angular_velocity" else value.abs().max()
                if not bool(size <= limit):  # NaN too
                    raise ValueError(f"reset option {key} must be finite and at most {limit:g} {unit}, got "
                                     f"{value[0].tolist()}")
        return start

    def render(self) -> np.ndarray | None:
        """[RENDER_SIZE, RENDER_SIZE, 3] uint8 top view (Hill x-y, to ``max_distance``; the points magnified, green
        once inspected); None without a render mode."""
        if self.render_mode is None or self._td is None:
            return None
        size, base = RENDER_SIZE, self._env.base_env
        image = np.full((size, size, 3), 255, dtype=np.uint8)

        def pixels(xy: np.ndarray, extent: float) -> np.ndarray:
            return np.clip(((xy / extent + 1.0) * 0.5 * (size - 1)).round().astype(int), 0, size - 1)

        points = chief.inspection_points().numpy()[:, :2]
        seen = self._td["inspected"][0].numpy().astype(bool)
        for (col, row), inspected in zip(pixels(points, 4 * chief.CHIEF_RADIUS), seen):
            image[size - 1 - row, col] = (40, 170, 60) if inspected else (150, 150, 150)
        col, row = pixels(self._td["position"][0, :2].numpy(), base.max_distance)
        image[max(0, size - 2 - row):size - row, max(0, col - 1):col + 1] = (220, 30, 30)
        return image

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float32)
        if action.size != self._action_size:
            raise ValueError(f"action must have the action space's shape ({self._action_size},), got shape "
                             f"{action.shape}")
        action = torch.as_tensor(action).reshape(1, self._action_size)
        self._td["action"] = action
        out = self._env.step(self._td)["next"]
        if self.curriculum is not None:
            self.curriculum.update(out["done"], out["num_inspected"], 1)
            self._env.base_env.delta_v_scale = self.curriculum.per_env(1)
        self._td = out.exclude("reward", "done", "terminated", "truncated")
        terminated, truncated = bool(out["terminated"][0, 0]), bool(out["truncated"][0, 0])
        return (
            out["observation"][0].numpy().copy(),
            float(out["reward"][0, 0]),
            terminated,
            truncated,
            self._info(out, done=terminated or truncated),
        )
