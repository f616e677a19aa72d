"""The one place an env is assembled: the base ``InspectionEnv``, then the transforms a config lists, in order.

A transform spec is a torchrl ``Transform`` (used as it is), a mapping with ``_target_`` (``enabled: false`` leaves it
out) or ``None`` (left out). A stored :class:`Composition` builds only registered transforms unless ``trusted``
(docs/composition.md#a-checkpoint-is-data).
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from torchrl.envs import Compose, InitTracker, Transform, TransformedEnv

from inspection.constants import GROUP
from inspection.env import InspectionEnv
from inspection.transforms import observation_norm

def transform_enabled(spec) -> bool:
    """Whether a spec stands for a transform: not None, not ``enabled: false``."""
    return spec is not None and (not isinstance(spec, Mapping) or bool(spec.get("enabled", True)))


# ------------------------------------------------- what a stored composition may build
REGISTERED_PACKAGES = ("inspection", "torchrl.envs")  # their Transform classes are what a stored spec may name
_DOTTED = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)+")
_registered: dict[str, type] = {}  # classes a program registered itself (register_transform)


class UntrustedSpec(ValueError):
    """A stored transform spec that names no registered transform, or holds code."""


def register_transform(cls: type) -> type:
    """Let stored compositions name ``cls`` (a torchrl ``Transform`` subclass) by ``module.QualifiedName``; returns
    ``cls`` (a class decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, Transform)):
        raise ValueError(f"register_transform takes a torchrl Transform subclass, got {cls!r}")
    _registered[f"{cls.__module__}.{cls.__qualname__}"] = cls
    return cls


def registered_transform(target) -> type:
    """The registered Transform class ``target`` names (:func:`register_transform`'s, or of ``REGISTERED_PACKAGES``),
    else :class:`UntrustedSpec`; only those packages' modules are imported."""
    if isinstance(target, str) and target in _registered:
        return _registered[target]
    if not (isinstance(target, str) and _DOTTED.fullmatch(target)):
        raise UntrustedSpec(f"_target_ must be a dotted class name, got {target!r}")
    module_name, _, name = target.rpartition(".")
    if any(part.startswith("_") for part in target.split(".")):  # no __main__, no private names
        raise UntrustedSpec(f"{target!r} is not a registered transform (a private or __main__ name)")
    if not any(module_name == p or module_name.startswith(p + ".") for p in REGISTERED_PACKAGES):
        raise UntrustedSpec(f"{target!r} is not a registered transform (a torchrl Transform of "
                            f"{' or '.join(REGISTERED_PACKAGES)})")
    try:
        found = getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError):
        raise UntrustedSpec(f"{target!r} names no class of {module_name!r}") from None
    if not (isinstance(found, type) and issubclass(found, Transform)):
        raise UntrustedSpec(f"{target!r} is not a registered transform (it is no torchrl Transform class)")
    return found


HYDRA_KEYS = ("_target_", "_args_", "_partial_", "_recursive_", "_convert_")


def check_plain_data(value, where: str) -> None:
    """:class:`UntrustedSpec` unless ``value`` is None, bool, int, float, str, a tensor, or lists, tuples and
    str-keyed dicts of them with no Hydra key at any depth."""
    if value is None or isinstance(value, (bool, int, float, str, torch.Tensor)):
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            check_plain_data(item, f"{where}[{i}]")
        return
    if isinstance(value, Mapping):
        for key, item in value.items():
            if not isinstance(key, str):
                raise UntrustedSpec(f"{where} has a key {key!r} that is not a string")
            if key in HYDRA_KEYS:
                raise UntrustedSpec(f"{where} holds {key}: {item!r} (a stored spec builds no nested objects)")
            check_plain_data(item, f"{where}.{key}")
        return
    raise UntrustedSpec(f"{where} holds a {type(value).__name__}, not plain data")


def check_stored(spec, slot: str = "?") -> None:
    """:class:`UntrustedSpec` naming ``slot`` unless ``spec`` is None or a registered ``_target_`` with plain-data
    options."""
    if spec is None:
        return
    if not isinstance(spec, Mapping):
        raise UntrustedSpec(f"transform slot {slot!r} holds a {type(spec).__name__}, not a spec mapping")
    try:
        registered_transform(spec.get("_target_"))
        for key, value in spec.items():
            if key in HYDRA_KEYS and key != "_target_":
                raise UntrustedSpec(f"it holds {key}: {value!r}")
            if key != "_target_":
                check_plain_data(value, f"option {key!r}")
    except UntrustedSpec as error:
        raise UntrustedSpec(f"transform slot {slot!r}: {error}") from None


def build_transform(spec, trusted: bool = True) -> Transform | None:
    """A transform from its spec, or None when switched off. ``trusted=False``: :func:`check_stored`, then
    ``cls(**options)`` without Hydra; ``True``: ``hydra.utils.instantiate``."""
    if not transform_enabled(spec):
        return None
    if isinstance(spec, Transform):
        return spec
    if not isinstance(spec, Mapping):
        raise ValueError(f"a transform spec must be a torchrl Transform, a mapping with _target_, or None; got {spec!r}")
    options = {str(k): v for k, v in dict(spec).items() if k != "enabled"}
    if "_target_" not in options:
        raise ValueError(f"a transform mapping needs _target_ (the class to build), got keys {sorted(options)}")
    if trusted:
        from hydra.utils import instantiate  # Hydra only where a config asks for it

        transform = instantiate(options, _convert_="all")
    else:
        check_stored(spec)
        cls = registered_transform(options.pop("_target_"))
        transform = cls(**options)
    if not isinstance(transform, Transform):
        raise ValueError(f"{options['_target_']} built a {type(transform).__name__}, not a torchrl Transform")
    return transform


def make_env(obs: str = "all", num_envs: int = 1, *, env: Mapping | None = None,
             transforms: Sequence | Mapping = (), sun_angle_obs: str = "wrapped", device=None,
             seed: int | None = None, trusted: bool = True) -> TransformedEnv:
    """``InspectionEnv(batch_size=[num_envs], obs, **env)`` (a ``_target_`` ignored) with ``transforms`` (specs, a
    sequence or by slot, in order) between ``InitTracker`` and the observation normalization."""
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    specs = transforms.values() if isinstance(transforms, Mapping) else transforms
    built = [build_transform(spec, trusted) for spec in specs]  # bad specs fail before the env is made
    keywords = {str(k): v for k, v in dict(env or {}).items() if k != "_target_"}
    base = InspectionEnv(batch_size=[num_envs], obs=obs, sun_angle_obs=sun_angle_obs, device=device, seed=seed,
                         **keywords)
    group = GROUP if keywords.get("num_deputies") is not None else None
    chain = [InitTracker(), *(t for t in built if t is not None), observation_norm(obs, sun_angle_obs, group)]
    return TransformedEnv(base, Compose(*chain))


# ------------------------------------------------- the composition, stored and replayed
@dataclass(frozen=True)
class Composition:
    """An env as data: the variant, the base env's keywords, the transform specs by slot in the order they act
    (docs/composition.md#stored-and-replayed). Not ``trusted`` (read from a file): every spec checked at once.
    """

    obs: str
    sun_angle_obs: str = "wrapped"
    env: Mapping = field(default_factory=dict)
    transforms: Mapping = field(default_factory=dict)
    trusted: bool = field(default=True, compare=False)  # where it came from, not what it is

    def __post_init__(self):
        if not isinstance(self.transforms, Mapping):
            raise ValueError(f"transforms must map slot names to transform specs, got {self.transforms!r}")
        object.__setattr__(self, "env", {str(k): v for k, v in dict(self.env).items() if k != "_target_"})
        object.__setattr__(self, "transforms", {str(k): v for k, v in dict(self.transforms).items()})
        if not self.trusted:
            check_plain_data(self.env, "env")
            for slot, spec in self.transforms.items():
                check_stored(spec, slot)

    @property
    def num_deputies(self) -> int | None:
        """A team's size (its env keyword), None for one deputy."""
        return self.env.get("num_deputies")

    def replace(self, env: Mapping | None = None, **transforms) -> "Composition":
        """A copy with ``env`` merged over its keywords and the given slots replaced (a new slot goes last)."""
        return Composition(self.obs, self.sun_angle_obs, {**self.env, **dict(env or {})},
                           {**self.transforms, **transforms}, self.trusted)

    def build(self, num_envs: int = 1, *, device=None, seed: int | None = None) -> TransformedEnv:
        """:func:`make_env` of this composition, ``num_envs`` envs."""
        return make_env(self.obs, num_envs, env=self.env, transforms=self.transforms,
                        sun_angle_obs=self.sun_angle_obs, device=device, seed=seed, trusted=self.trusted)

    def enabled(self, slot: str) -> bool:
        """Whether ``slot`` holds a transform that is switched on."""
        return transform_enabled(self.transforms.get(slot))

    def to_dict(self) -> dict:
        """Plain containers (``torch.load(weights_only=True)`` reads them back)."""
        return {"obs": self.obs, "sun_angle_obs": self.sun_angle_obs, "env": dict(self.env),
                "transforms": dict(self.transforms)}

    @classmethod
    def from_dict(cls, stored: Mapping, trusted: bool = False) -> "Composition":
        """:meth:`to_dict`'s, checked unless ``trusted`` (:class:`UntrustedSpec` names the first bad slot)."""
        return cls(stored["obs"], stored.get("sun_angle_obs", "wrapped"), stored.get("env", {}),
                   stored.get("transforms", {}), trusted)

