"""The policy's float32 door, :func:`observation_norm` (docs/observations_and_reward.md).

``observation_scale`` is re-exported from :mod:`inspection.task`."""

from __future__ import annotations

from torchrl.envs import Compose, DoubleToFloat

from inspection.task import OBSERVATIONS, SUN_ANGLE_OBS, check_choice, observation_scale  # noqa: F401 (re-export)


def observation_norm(obs: str = "all", sun_angle_obs: str = "wrapped", group: str | None = None) -> Compose:
    """The env's (scaled, float64) ``observation`` and ``reward`` (under ``group`` in a team) cast to float32; the
    state keys stay float64."""
    check_choice("obs", obs, OBSERVATIONS)
    check_choice("sun_angle_obs", sun_angle_obs, SUN_ANGLE_OBS)
    keys = ["observation", "reward"]
    return Compose(DoubleToFloat(in_keys=[(group, k) for k in keys] if group else keys))
