"""Composable torchrl transforms of the inspection env: observation normalization (SPEC §4).

The safety filter lives in :mod:`inspection.rta.transform` and the lab noise in :mod:`inspection.lab.noise`;
both are re-exported here so that one import gives every transform.
"""

from __future__ import annotations

import math

import torch
from torchrl.envs import Compose, DoubleToFloat, ObservationNorm

from inspection.env import OBS_VARIANTS, SUN_ANGLE_OBS, _check_choice

POSITION_SCALE = 100.0  # m: the paper assumes the task happens within 100 m
VELOCITY_SCALE = 0.5  # m/s: "each velocity value is multiplied by 2"
POINTS_SCALE = 100.0


def observation_scale(obs: str = "all", sun_angle_obs: str = "wrapped") -> torch.Tensor:
    """Per-entry factors [6 or 11] that turn the env's raw observation into the SPEC §4 one."""
    _check_choice("obs", obs, OBS_VARIANTS)
    _check_choice("sun_angle_obs", sun_angle_obs, SUN_ANGLE_OBS)
    scale = [1 / POSITION_SCALE] * 3 + [1 / VELOCITY_SCALE] * 3
    if obs == "all":
        scale += [1 / POINTS_SCALE, 1 / math.pi if sun_angle_obs == "wrapped" else 1.0, 1.0, 1.0, 1.0]
    return torch.tensor(scale, dtype=torch.float64)


def observation_norm(obs: str = "all", sun_angle_obs: str = "wrapped") -> Compose:
    """SPEC §4 scaling of ``observation`` and a float32 cast of it and of ``reward``, for the policy's door.

    The base env's state keys stay float64.
    """
    scale = observation_scale(obs, sun_angle_obs)
    return Compose(
        ObservationNorm(loc=torch.zeros_like(scale), scale=scale, in_keys=["observation"], standard_normal=False),
        DoubleToFloat(in_keys=["observation", "reward"]),
    )
