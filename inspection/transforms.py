"""Composable torchrl transforms of the inspection env: the policy's float32 door (docs/observations_and_reward.md).

The safety filter lives in :mod:`inspection.rta.transform` and the lab noise in :mod:`inspection.lab.noise`;
``observation_scale`` (the docs/observations_and_reward.md factors) lives in :mod:`inspection.task` and is re-exported here.
"""

from __future__ import annotations

from torchrl.envs import Compose, DoubleToFloat

from inspection.task import OBS_VARIANTS, SUN_ANGLE_OBS, check_choice, observation_scale  # noqa: F401 (re-export)


def observation_norm(obs: str = "all", sun_angle_obs: str = "wrapped", group: str | None = None) -> Compose:
    """The policy's door: ``observation`` and ``reward`` (a team's: under its agent ``group``) cast to float32; the
    state keys stay float64.

    The env itself emits docs/observations_and_reward.md's normalized observation (float64), so that its ``observation`` is
    the one docs/observations_and_reward.md defines; ``obs`` and ``sun_angle_obs`` are checked against the same choices.
    """
    check_choice("obs", obs, OBS_VARIANTS)
    check_choice("sun_angle_obs", sun_angle_obs, SUN_ANGLE_OBS)
    keys = ["observation", "reward"]
    return Compose(DoubleToFloat(in_keys=[(group, k) for k in keys] if group else keys))
