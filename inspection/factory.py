"""The one place an env is assembled: the base ``InspectionEnv``, then the transforms a config lists, in order.

Every entry point (train, evaluate, the lab's NNC envs) builds its env here::

    base = InspectionEnv(batch_size=[num_envs], obs=..., **env)
    TransformedEnv(base, Compose(InitTracker(), *transforms, observation_norm(obs)))

``transforms`` is a sequence of transform specs, each one of
- a torchrl ``Transform`` instance (used as it is);
- a mapping with ``_target_`` (a Hydra config node or a plain dict), built with ``hydra.utils.instantiate``;
  ``enabled: false`` in it leaves the transform out, so a config group can switch a transform off and
  keep its options beside it (``conf/rta/off.yaml``, ``conf/lab_noise/off.yaml``);
- ``None`` (left out).

In the configs, ``transforms: ["${lab_noise}", "${rta}"]`` lists the groups in the order they act on a step:
the lab's measurement noise first (so the filter and the policy see the measured state), then the safety
filter on the action path. The observation normalization (the policy's float32 door) always comes last.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torchrl.envs import Compose, InitTracker, Transform, TransformedEnv

from inspection.env import InspectionEnv
from inspection.transforms import observation_norm


def transform_enabled(spec) -> bool:
    """Whether a transform spec (see the module doc) stands for a transform: not None, not ``enabled: false``."""
    if spec is None:
        return False
    if isinstance(spec, Mapping):
        return bool(spec.get("enabled", True))
    return True


def build_transform(spec) -> Transform | None:
    """A transform from its spec (see the module doc), or None when it is switched off."""
    if not transform_enabled(spec):
        return None
    if isinstance(spec, Transform):
        return spec
    if not isinstance(spec, Mapping):
        raise ValueError(f"a transform spec must be a torchrl Transform, a mapping with _target_, or None; got {spec!r}")
    options = {str(k): v for k, v in dict(spec).items() if k != "enabled"}
    if "_target_" not in options:
        raise ValueError(f"a transform mapping needs _target_ (the class to build), got keys {sorted(options)}")
    from hydra.utils import instantiate  # Hydra only where a config asks for it

    transform = instantiate(options, _convert_="all")
    if not isinstance(transform, Transform):
        raise ValueError(f"{options['_target_']} built a {type(transform).__name__}, not a torchrl Transform")
    return transform


def make_env(
    obs: str = "all",
    num_envs: int = 1,
    *,
    env: Mapping | None = None,
    transforms: Sequence = (),
    sun_angle_obs: str = "wrapped",
    device=None,
    seed: int | None = None,
) -> TransformedEnv:
    """``InspectionEnv(batch_size=[num_envs], obs, **env)`` with ``transforms`` (specs, in order) between the
    ``InitTracker`` and the observation normalization.

    Args:
        obs: the observation variant ("none" | "all").
        env: ``InspectionEnv`` keywords (reward, illumination, crash_radius, max_distance, max_steps, dt); a
            ``_target_`` key, if any, is ignored (the base env is always ``InspectionEnv``).
        transforms: transform specs (see the module doc), e.g. a ``LabNoise`` then a ``SafetyFilter``.
    """
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    built = [build_transform(spec) for spec in transforms]  # bad specs fail before the env is made
    keywords = {str(k): v for k, v in dict(env or {}).items() if k != "_target_"}
    base = InspectionEnv(batch_size=[num_envs], obs=obs, sun_angle_obs=sun_angle_obs, device=device, seed=seed,
                         **keywords)
    chain = [InitTracker(), *(t for t in built if t is not None), observation_norm(obs, sun_angle_obs)]
    return TransformedEnv(base, Compose(*chain))


# ------------------------------------------------- a policy's env from its training settings
SAFETY_FILTER_TARGET = "inspection.rta.transform.SafetyFilter"
LAB_NOISE_TARGET = "inspection.lab.noise.LabNoise"


def transform_options(setting: bool | Mapping | None) -> dict | None:
    """The keywords of a transform setting, ``None`` when it is off: ``None``/``False`` (off), ``True`` (the
    defaults) or a config group node (``_target_`` and ``enabled`` dropped; ``enabled: false`` is off)."""
    if setting is None or setting is False:
        return None
    if setting is True:
        return {}
    options = {k: v for k, v in dict(setting).items() if k != "_target_"}
    return options if options.pop("enabled", True) else None


def noise_spec(setting: bool | Mapping | None) -> dict | None:
    """The transform spec of a lab_noise setting (see :func:`transform_options`), ``None`` when it is off: its
    own ``_target_`` (``LabNoise``, ``LabInTheLoop``) kept, ``LabNoise`` when it names none (older checkpoints)."""
    options = transform_options(setting)
    if options is None:
        return None
    target = setting.get("_target_", LAB_NOISE_TARGET) if isinstance(setting, Mapping) else LAB_NOISE_TARGET
    return {"_target_": target, **options}


def policy_env(obs: str = "all", num_envs: int = 1, *, env: Mapping | None = None, rta: bool | Mapping | None = None,
             sun_angle_obs: str = "wrapped", device=None, seed: int | None = None,
             lab_noise: bool | Mapping | None = None) -> TransformedEnv:
    """``InspectionEnv(batch_size=[num_envs], obs, **env)`` with the transforms the policy needs.

    Args:
        obs: "none" | "all".
        env: ``InspectionEnv`` keywords (reward, illumination, crash_radius, max_distance, max_steps, dt).
        rta: ``None``/``False`` (off), ``True`` (the filter's defaults) or the rta config group
            (``enabled`` plus ``SafetyFilter`` keywords). The filter acts on the action the base env
            receives; the rollout keeps the policy's own action (the right one for PPO log-probs).
        lab_noise: ``None``/``False`` (off), ``True`` or the lab_noise config group (its ``_target_``, ``LabNoise``
            when it names none, and that transform's keywords):
            the policy and the filter see the state the lab's closed loop would measure. With it on, a
            filter left at the default ``position``/``velocity`` keys reads ``measured_position`` /
            ``measured_velocity`` instead, as the lab's RTA does.
    """
    transforms = []
    noise = noise_spec(lab_noise)
    if noise is not None:
        transforms.append(noise)
    options = transform_options(rta)
    if options is not None:
        if noise is not None:
            for name in ("position", "velocity"):
                if options.get(f"{name}_key", name) == name:
                    options[f"{name}_key"] = f"measured_{name}"
        transforms.append({"_target_": SAFETY_FILTER_TARGET, **options})
    return make_env(obs, num_envs, env=env, transforms=transforms, sun_angle_obs=sun_angle_obs, device=device,
                    seed=seed)
