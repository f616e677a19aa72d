"""A PettingZoo parallel adapter for the team env: one team, numpy in and out (docs/teams.md).

A step takes a dict of actions and returns PettingZoo's five dicts; all agents end together (``agents`` is then
empty, as PettingZoo's parallel API asks).
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from pettingzoo import ParallelEnv

from inspection.constants import GROUP
from inspection.factory import make_env
from inspection.gym import observation_bounds

TEAM_INFO_KEYS = ("num_inspected", "episode_delta_v", "success", "crash", "deputy_collision", "out_of_bounds",
                  "min_pair_distance", "step_count")


class InspectionParallelEnv(ParallelEnv):
    """The team task for PettingZoo clients.

    | | |
    |---|---|
    | agents | ``deputy_0`` … ``deputy_{M-1}`` |
    | observation | Box float32: its ``("deputies", "observation")`` row, in ``observation_bounds`` (teammates: ×2) |
    | action | Box [3] float32, thrust in [-1, 1] N (the env clips it); sixdof: Box [6], then torque in ±0.001 N·m |
    | reward | each deputy's (``reward="paper"``: the team's) |
    | info | the team's :data:`TEAM_INFO_KEYS` (a weighted task's ``inspected_weight`` too); each deputy's ``delta_v`` |

    Keyword arguments go to :class:`inspection.env.InspectionEnv` (batch size 1).
    """

    metadata = {"name": "inspection_team_v0", "render_modes": []}

    def __init__(self, num_deputies: int = 2, **env_kwargs):
        env_kwargs.pop("batch_size", None)
        obs, sun_angle_obs, seed, device = (env_kwargs.pop(k, default) for k, default in (
            ("obs", "all"), ("sun_angle_obs", "wrapped"), ("seed", None), ("device", None)))
        self._env = make_env(obs, 1, env={"num_deputies": num_deputies, **env_kwargs}, sun_angle_obs=sun_angle_obs,
                             seed=seed, device=device)
        base = self._env.base_env
        self.possible_agents = [f"deputy_{i}" for i in range(num_deputies)]
        self.agents: list[str] = []
        low, high = observation_bounds(base)
        # a teammate block is a difference of two deputies' positions and velocities: twice the single bounds
        # (in the scaled units: the position and velocity entries of the own block, doubled)
        reach = 2.0 * np.abs(np.concatenate([high[:3], high[3:6]]))
        low = np.concatenate([low, np.tile(-reach, num_deputies - 1)]).astype(np.float32)
        high = np.concatenate([high, np.tile(reach, num_deputies - 1)]).astype(np.float32)
        self._observation_space = gymnasium.spaces.Box(low, high, dtype=np.float32)
        box = base.action_spec[GROUP, "action"].space.high[0, 0].numpy()  # [3] N, or the sixdof task's [6]: then N·m
        self._action_space = gymnasium.spaces.Box(-box, box, dtype=np.float32)
        self._info_keys = TEAM_INFO_KEYS + (("inspected_weight",) if base.task.weighted else ())
        self._td = None

    # PettingZoo asks for the same space object every call: the one made in __init__
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._observation_space

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._action_space

    def _observations(self, td) -> dict:
        o = td[GROUP, "observation"][0].numpy()
        return {agent: o[i].copy() for i, agent in enumerate(self.possible_agents)}

    def _infos(self, td) -> dict:
        team = {k: td[k][0].item() for k in self._info_keys}
        delta_v = td[GROUP, "delta_v"][0, :, 0].tolist()
        return {agent: {**team, "delta_v": delta_v[i]} for i, agent in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None):  # options: PettingZoo's, none are read
        if seed is not None:
            self._env.set_seed(seed)
        self._td = self._env.reset()
        self.agents = list(self.possible_agents)
        return self._observations(self._td), self._infos(self._td)

    def step(self, actions: dict):
        if self._td is None or not self.agents:
            raise RuntimeError("call reset() before step() (and again after the episode ends)")
        missing = [a for a in self.possible_agents if a not in actions]
        unknown = sorted(map(str, set(actions) - set(self.possible_agents)))
        if missing or unknown:
            raise ValueError(f"actions must hold one action per agent of {self.possible_agents}; missing {missing}, "
                             f"unknown {unknown}")
        size = self._action_space.shape[0]
        action = [np.asarray(actions[a], dtype=np.float32) for a in self.possible_agents]
        wrong = {a: u.shape for a, u in zip(self.possible_agents, action) if u.size != size}
        if wrong:
            raise ValueError(f"each action must have the action space's shape ({size},), got {wrong}")
        action = np.stack([u.reshape(size) for u in action])
        self._td[GROUP, "action"] = torch.from_numpy(action).unsqueeze(0)
        out = self._env.step(self._td)["next"]
        self._td = out
        terminated, truncated = bool(out["terminated"][0, 0]), bool(out["truncated"][0, 0])
        rewards = out[GROUP, "reward"][0, :, 0].tolist()
        result = (
            self._observations(out),
            {a: float(rewards[i]) for i, a in enumerate(self.possible_agents)},
            {a: terminated for a in self.possible_agents},
            {a: truncated for a in self.possible_agents},
            self._infos(out),
        )
        if terminated or truncated:
            self.agents = []
        return result
