"""A gymnasium adapter: one unbatched numpy env, ``gymnasium.make("inspection/Inspection-v0", obs="all")``."""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from inspection.env import InspectionEnv, observation_size
from inspection.transforms import observation_norm


class InspectionGymEnv(gymnasium.Env):
    """The inspection task for one deputy, with the SPEC §4 normalized float32 observation.

    Keyword arguments go to :class:`inspection.env.InspectionEnv`. ``info`` carries ``num_inspected``,
    ``delta_v`` (this step), ``episode_delta_v``, ``success``, ``crash`` and ``out_of_bounds``.
    """

    metadata = {"render_modes": []}

    def __init__(self, **env_kwargs):
        env_kwargs.setdefault("obs", "all")
        env_kwargs.pop("batch_size", None)
        self._env = TransformedEnv(
            InspectionEnv(batch_size=[1], **env_kwargs),
            observation_norm(env_kwargs["obs"], env_kwargs.get("sun_angle_obs", "wrapped")),
        )
        size = observation_size(env_kwargs["obs"])
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self._td = None

    def _info(self, td) -> dict:
        keys = ("num_inspected", "delta_v", "episode_delta_v", "success", "crash", "out_of_bounds")
        return {k: td[k][0].item() for k in keys}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        start = None
        if options and "position" in options:
            start = TensorDict(
                {k: torch.as_tensor(options[k], dtype=torch.float64).reshape(1, -1) for k in ("position", "velocity", "sun_angle")},
                batch_size=[1],
            )
        self._td = self._env.reset(start)
        return self._td["observation"][0].numpy().copy(), self._info(self._td)

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        action = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(1, 3)
        self._td["action"] = action
        out = self._env.step(self._td)["next"]
        self._td = out.exclude("reward", "done", "terminated", "truncated")
        return (
            out["observation"][0].numpy().copy(),
            float(out["reward"][0, 0]),
            bool(out["terminated"][0, 0]),
            bool(out["truncated"][0, 0]),
            self._info(out),
        )
