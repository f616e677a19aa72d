"""The one place an env is assembled: the base ``InspectionEnv``, then the transforms a config lists, in order.

Every entry point builds its env here (:func:`make_env`), one deputy's or a team's (``num_deputies`` among the
env keywords). A transform spec is one of: a torchrl ``Transform`` (used as it is); a mapping with ``_target_``,
built with ``hydra.utils.instantiate`` (``enabled: false`` leaves it out); ``None`` (left out). A
:class:`Composition` is the recipe as data; a stored one builds only registered transforms
(:func:`registered_transform`) unless ``trusted`` (docs/composition.md).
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
    """Whether a transform spec (see the module doc) stands for a transform: not None, not ``enabled: false``."""
    if spec is None:
        return False
    if isinstance(spec, Mapping):
        return bool(spec.get("enabled", True))
    return True


# ------------------------------------------------- what a stored composition may build
REGISTERED_PACKAGES = ("inspection", "torchrl.envs")  # their Transform classes are what a stored spec may name
_DOTTED = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)+")
_registered: dict[str, type] = {}  # classes a program registered itself (register_transform)


class UntrustedSpec(ValueError):
    """A stored transform spec that names something other than a registered transform, or holds code."""


def register_transform(cls: type) -> type:
    """Let stored compositions name ``cls`` (a torchrl ``Transform`` subclass of the caller's own), by its
    ``module.QualifiedName``; returns ``cls`` (usable as a class decorator). A program that registers a class
    vouches for it; a file never can."""
    if not (isinstance(cls, type) and issubclass(cls, Transform)):
        raise ValueError(f"register_transform takes a torchrl Transform subclass, got {cls!r}")
    _registered[f"{cls.__module__}.{cls.__qualname__}"] = cls
    return cls


def registered_transform(target) -> type:
    """The Transform class a stored ``_target_`` names, when it is registered: a class of the caller's
    (:func:`register_transform`) or a ``Transform`` subclass defined in a module of ``REGISTERED_PACKAGES``.
    Raises :class:`UntrustedSpec` naming ``target`` otherwise; only those packages' modules are imported."""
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
    """Raise :class:`UntrustedSpec` when ``value`` holds anything but data: a Hydra key (``_target_``, ...) at
    any depth, or an object other than None, bool, int, float, str, a tensor, a list/tuple or a str-keyed dict."""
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
    """Raise :class:`UntrustedSpec` (naming ``slot`` and what it holds) unless ``spec`` is None or a mapping of a
    registered ``_target_`` and plain-data options: what :func:`build_transform` builds with ``trusted=False``."""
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
    """A transform from its spec (see the module doc), or None when it is switched off.

    ``trusted=False`` (a spec read from a file): only what :func:`check_stored` passes, built as
    ``cls(**options)`` without Hydra; ``True`` (the user's own config): ``hydra.utils.instantiate``."""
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
    """``InspectionEnv(batch_size=[num_envs], obs, **env)`` (``env``: its keywords, a team's ``num_deputies`` among
    them; a ``_target_`` is ignored) with ``transforms`` (specs, in a sequence or by slot name, in order) between the
    ``InitTracker`` and the observation normalization; ``trusted=False``: see :func:`build_transform`."""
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
    """What an env is, as data: the observation variant, the base env's keywords and the transform specs by slot,
    in the order they act (docs/composition.md#stored-and-replayed). ``trusted`` is False for one read from a
    file (:meth:`from_dict`): every spec is then checked (:func:`check_stored`) and built without Hydra.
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
        """The same composition with ``env`` keywords merged over its own and the given slots replaced (a slot
        it lacks is added after the others: last on the action path, before the observation normalization)."""
        return Composition(self.obs, self.sun_angle_obs, {**self.env, **dict(env or {})},
                           {**self.transforms, **transforms}, self.trusted)

    def build(self, num_envs: int = 1, *, device=None, seed: int | None = None) -> TransformedEnv:
        """The env: :func:`make_env` of this composition for ``num_envs`` parallel envs."""
        return make_env(self.obs, num_envs, env=self.env, transforms=self.transforms,
                        sun_angle_obs=self.sun_angle_obs, device=device, seed=seed, trusted=self.trusted)

    def enabled(self, slot: str) -> bool:
        """Whether ``slot`` holds a transform that is switched on."""
        return transform_enabled(self.transforms.get(slot))

    def to_dict(self) -> dict:
        """Plain containers (what a checkpoint holds; ``torch.load(weights_only=True)`` reads them back)."""
        return {"obs": self.obs, "sun_angle_obs": self.sun_angle_obs, "env": dict(self.env),
                "transforms": dict(self.transforms)}

    @classmethod
    def from_dict(cls, stored: Mapping, trusted: bool = False) -> "Composition":
        """A stored composition (:meth:`to_dict`'s), checked unless ``trusted``: :class:`UntrustedSpec` names
        the first slot that is not a registered transform of plain options."""
        return cls(stored["obs"], stored.get("sun_angle_obs", "wrapped"), stored.get("env", {}),
                   stored.get("transforms", {}), trusted)


def filter_refused(task: str) -> str | None:
    """Why a deputy of ``task`` cannot have the RTA on, None where it can: :class:`Composition`'s own rule, so the
    evaluation and the report follow it when a task gains its filter."""
    try:
        Composition("all", env={"task": task}, transforms={"rta": {"_target_": "inspection.rta.transform.SafetyFilter"}})
    except ValueError as error:
        return str(error)
    return None
