"""The policy's float32 door (docs/observations_and_reward.md); ``observation_scale`` re-exported from
:mod:`inspection.task`. The filter's transform: :mod:`inspection.rta.transform`; the lab noise:
:mod:`inspection.lab.noise`."""

from __future__ import annotations

from torchrl.envs import Compose, DoubleToFloat

from inspection.task import OBS_VARIANTS, SUN_ANGLE_OBS, check_choice, observation_scale  # noqa: F401 (re-export)


def observation_norm(obs: str = "all", sun_angle_obs: str = "wrapped", group: str | None = None) -> Compose:
    """The policy's door: the env's (already normalized, float64) ``observation`` and ``reward`` (a team's: under its
    agent ``group``) cast to float32; the state keys stay float64. ``obs``, ``sun_angle_obs``: checked."""
    check_choice("obs", obs, OBS_VARIANTS)
    check_choice("sun_angle_obs", sun_angle_obs, SUN_ANGLE_OBS)
    keys = ["observation", "reward"]
    return Compose(DoubleToFloat(in_keys=[(group, k) for k in keys] if group else keys))
