"""The one place an env is assembled: the base ``InspectionEnv``, then the transforms a config lists, in order.

Every entry point (train, evaluate, the lab) builds its env here::

    base = InspectionEnv(batch_size=[num_envs], obs=..., **env)
    TransformedEnv(base, Compose(InitTracker(), *transforms, observation_norm(obs)))

``transforms`` is a sequence of transform specs, each one of
- a torchrl ``Transform`` instance (used as it is);
- a mapping with ``_target_`` (a Hydra config node or a plain dict), built with ``hydra.utils.instantiate``;
  ``enabled: false`` in it leaves the transform out, so a config group can switch a transform off and
  keep its options beside it (``conf/rta/off.yaml``, ``conf/lab_noise/off.yaml``);
- ``None`` (left out).

In the configs, ``transforms: {lab_noise: ${lab_noise}, rta: ${rta}}`` names the slots in the order they act:
the lab's measurement noise first (so the filter and the policy see the measured state), then the safety
filter on the action path. The observation normalization (the policy's float32 door) always comes last.
A :class:`Composition` is that recipe as data: train stores it in the checkpoint, evaluate replays it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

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
    transforms: Sequence | Mapping = (),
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
        transforms: transform specs (see the module doc), e.g. a ``LabNoise`` then a ``SafetyFilter``, in a
            sequence or by slot name (a mapping, in order).
    """
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    specs = transforms.values() if isinstance(transforms, Mapping) else transforms
    built = [build_transform(spec) for spec in specs]  # bad specs fail before the env is made
    keywords = {str(k): v for k, v in dict(env or {}).items() if k != "_target_"}
    base = InspectionEnv(batch_size=[num_envs], obs=obs, sun_angle_obs=sun_angle_obs, device=device, seed=seed,
                         **keywords)
    chain = [InitTracker(), *(t for t in built if t is not None), observation_norm(obs, sun_angle_obs)]
    return TransformedEnv(base, Compose(*chain))


# ------------------------------------------------- the composition, stored and replayed
@dataclass(frozen=True)
class Composition:
    """What an env is, as data: the observation variant, the base env's keywords and the transform specs by
    slot, in the order they act. Train stores it in every checkpoint (:meth:`to_dict`); evaluate rebuilds the
    run's env from it (:meth:`replace` swaps one slot, e.g. the filter, and keeps every other transform).

    ``transforms`` maps a slot name (the config's ``transforms`` keys: ``lab_noise``, ``rta``, or any a user
    adds) to a transform spec of the module doc.
    """

    obs: str
    sun_angle_obs: str = "wrapped"
    env: Mapping = field(default_factory=dict)
    transforms: Mapping = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.transforms, Mapping):
            raise ValueError(f"transforms must map slot names to transform specs, got {self.transforms!r}")
        object.__setattr__(self, "env", {str(k): v for k, v in dict(self.env).items() if k != "_target_"})
        object.__setattr__(self, "transforms", {str(k): v for k, v in dict(self.transforms).items()})

    def replace(self, env: Mapping | None = None, **transforms) -> "Composition":
        """The same composition with ``env`` keywords merged over its own and the given slots replaced (a slot
        it lacks is added after the others: last on the action path, before the observation normalization)."""
        return Composition(self.obs, self.sun_angle_obs, {**self.env, **dict(env or {})},
                           {**self.transforms, **transforms})

    def build(self, num_envs: int = 1, *, device=None, seed: int | None = None) -> TransformedEnv:
        """The env: :func:`make_env` of this composition for ``num_envs`` parallel envs."""
        return make_env(self.obs, num_envs, env=self.env, transforms=self.transforms,
                        sun_angle_obs=self.sun_angle_obs, device=device, seed=seed)

    def enabled(self, slot: str) -> bool:
        """Whether ``slot`` holds a transform that is switched on."""
        return transform_enabled(self.transforms.get(slot))

    def to_dict(self) -> dict:
        """Plain containers (what a checkpoint holds; ``torch.load(weights_only=True)`` reads them back)."""
        return {"obs": self.obs, "sun_angle_obs": self.sun_angle_obs, "env": dict(self.env),
                "transforms": dict(self.transforms)}

    @classmethod
    def from_dict(cls, stored: Mapping) -> "Composition":
        return cls(stored["obs"], stored.get("sun_angle_obs", "wrapped"), stored.get("env", {}),
                   stored.get("transforms", {}))
