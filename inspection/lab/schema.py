"""Typed config of the lab's entry point (``conf/lab.yaml``), as :mod:`inspection.schema` types the others.

The parameter dataclasses are the constants' one definition: :func:`mirror` derives each schema.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from omegaconf import MISSING, OmegaConf

from inspection.task import OBSERVATIONS
from inspection.lab.estimator import EstimatorParams
from inspection.lab.setup import LabSetup
from inspection.rta.robust import ROBUST_SIGMAS
from inspection.rta.transform import SETTINGS as RTA_SETTINGS
from inspection.runs import path_safe
from inspection.schema import MAX_DURATION, ProgressSchema, RTASchema, choices, number, one_of, some_of
from inspection.schema import register as schema_register

EXPERIMENTS = (1, 2, 3, 4, 5, 6)
LOOPS = ("open", "closed")
CONTROLLERS = ("nnc", "lqr")
Loop = choices("Loop", LOOPS, module=__name__)
LoopSetting = choices("LoopSetting", (*LOOPS, "paper"), module=__name__)  # paper: the loops the paper ran
Controller = choices("Controller", CONTROLLERS, module=__name__)


def mirror(params: type, extra: tuple = ()) -> type:
    """A config schema of dataclass ``params`` (nested ones mirrored, tuples as lists; ``extra``: more
    ``(name, type, field)``)."""
    hints = typing.get_type_hints(params)
    entries = []
    for f in dataclasses.fields(params):
        hint = hints[f.name]
        if type(None) in typing.get_args(hint):  # ``float | None``, which OmegaConf reads only as Optional[float]
            hint = Optional[next(a for a in typing.get_args(hint) if a is not type(None))]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(hint):
            nested = mirror(hint)
            entries.append((f.name, nested, field(default_factory=nested)))
        elif typing.get_origin(hint) is tuple:
            entries.append((f.name, List[float], field(default_factory=lambda d=default: list(d))))
        else:
            entries.append((f.name, hint, field(default=default)))
    schema = dataclasses.make_dataclass(f"{params.__name__}Schema", [*extra, *entries])
    # importable under its own name, so that pickle and cloudpickle send it by reference: by value (the default
    # for a class no module holds), its fields' MISSING sentinels come back as other objects, which OmegaConf
    # takes for defaults, and the lab's sweeps fail in their joblib or Slurm workers
    schema.__module__, schema.__qualname__ = __name__, schema.__name__
    globals()[schema.__name__] = schema
    return schema


LabSchema = mirror(LabSetup)  # conf/lab/*.yaml
EstimatorSchema = mirror(EstimatorParams, extra=(("enabled", bool, field(default=False)),))


def _built(build, key: str | None) -> list[str]:
    """``[message]`` of ``build()``'s own check, prefixed with the config ``key`` unless None; ``[]`` if it passes."""
    try:
        build()
    except (TypeError, ValueError) as error:
        return [str(error) if key is None else f"{key}: {error}"]
    return []


def _lab_problems(node, prefix: str) -> list[str]:
    """The lab group's values through its dataclasses, problems named by key."""
    lab = OmegaConf.to_container(node.lab, resolve=True)
    hints = typing.get_type_hints(LabSetup)
    parts = {f.name: hints[f.name] for f in dataclasses.fields(LabSetup) if dataclasses.is_dataclass(hints[f.name])}
    problems = [p for name, params in parts.items()
                for p in _built(lambda: params(**{k: tuple(v) if isinstance(v, list) else v for k, v in lab[name].items()}),
                                f"{prefix}lab.{name}")]
    return problems or _built(lambda: LabSetup.from_config(lab), None)


@dataclass
class ExperimentSchema:
    """conf/experiment/<name>.yaml: a paper experiment (``id`` 1..6, one deputy at ``initial_state``) or
    a team's (``id`` its name, M deputies at ``initial_position``, ``initial_velocity``)."""

    id: Any = MISSING  # 1..6, or a team experiment's name
    controller: Controller = MISSING  # a team: lqr (each toward its target) | nnc (the team policy at ``policy``)
    policy: Optional[str] = None
    obs: str = one_of(OBSERVATIONS)
    rta_settings: List[str] = some_of(RTA_SETTINGS)  # the run's filter, then "off": the comparison without it
    illumination: bool = MISSING
    position_scale: float = number(gt=0)  # S_p, space m per lab m
    time_scale: float = number(gt=0)  # S_t, space s per lab s
    paper_loops: List[Loop] = field(default_factory=lambda: ["open"])
    initial_state: Optional[List[float]] = None  # m, m/s (Hill's frame): one deputy
    initial_position: Optional[List[List[float]]] = None  # [M][3] space m: a team
    initial_velocity: Optional[List[List[float]]] = None  # [M][3] space m/s
    target: Any = None  # a team's LQRs: deputy i flies toward target[i] (null: i + 1 mod M)
    sun_angle: float = number()  # rad
    duration: float = number(gt=0, le=MAX_DURATION)  # space s

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        settings = list(node.rta_settings)
        if node.initial_position is None:
            if node.initial_state is None or node.id not in EXPERIMENTS:
                return [f"{prefix}id must be one of {list(EXPERIMENTS)} with an initial_state (one deputy), or a team's "
                        f"name with initial_position and initial_velocity, got {node.id!r}"]
            return [] if settings in (["off"], ["on"], ["on", "off"]) else [
                f"{prefix}rta_settings must be [off], [on] or [on, off] (the filter, then also without it), got {settings}"]
        start = [node.initial_position, node.initial_velocity or []]
        if node.initial_state is not None or len(start[0]) != len(start[1]) or any(len(row) != 3 for row in [*start[0], *start[1]]):
            return [f"{prefix}initial_position and {prefix}initial_velocity must both be [M][3] (and no initial_state), "
                    f"got {OmegaConf.to_container(node.initial_position)} and {OmegaConf.to_container(node.initial_velocity)}"]
        return []


@dataclass
class LabConfig(ProgressSchema):
    """conf/lab.yaml (``python -m inspection.lab +experiment=<name>``)."""

    lab: LabSchema = MISSING
    rta: RTASchema = MISSING
    experiment: Optional[ExperimentSchema] = None  # +experiment=<name> (required: inspection.lab says so)
    loop: LoopSetting = LoopSetting.open
    duration: Optional[float] = number(None, gt=0, le=MAX_DURATION)  # null: the experiment's
    seed: int = number(0, ge=0)
    save_every: int = number(500, ge=1)
    figures: bool = True
    num_threads: int = number(1, ge=1)
    estimator: EstimatorSchema = field(default_factory=EstimatorSchema)
    robust: bool = False
    policies: Dict[str, str] = field(default_factory=dict)
    selected: Optional[str] = None
    policy_path: Optional[str] = None
    trust: bool = False
    results: str = MISSING  # a team's numbers and figure: a bare name into the run's folder, or a path

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        estimator = OmegaConf.to_container(node.estimator, resolve=True)
        estimator.pop("enabled")
        problems = _lab_problems(node, prefix) + _built(lambda: EstimatorParams(**estimator), f"{prefix}estimator")
        if node.robust and not node.estimator.enabled:
            problems.append("robust=true widens the filter's margin by the estimator's sigma: add estimator.enabled=true"
                            " (or give fixed bounds: rta.robust_position_margin=<m> rta.robust_velocity_margin=<m/s>)")
        if node.robust and not node.rta.robust_sigmas > 0:
            problems.append(f"rta.robust_sigmas must be > 0 with robust=true (the margin in multiples of each "
                            f"deputy's estimate sigma), got {node.rta.robust_sigmas!r}")
        if node.robust and node.estimator.enabled and node.estimator.filter_reads != "estimate":
            problems.append("robust=true is a multiple of the filter's estimate's sigma: with estimator.filter_reads="
                            f"{node.estimator.filter_reads} the filter reads the controller's estimate, which has no "
                            "honest sigma; use estimator.filter_reads=estimate")
        if node.experiment is not None and node.experiment.initial_position is not None and node.loop == "paper":
            problems.append("loop=paper is the paper's experiments' (1..6): a team flies loop=open or loop=closed")
        return problems


def state_suffix(estimator: bool, robust: bool, sigmas: float = ROBUST_SIGMAS) -> str:
    """A team's results-name suffix: ``""``, ``"_estimator"``, ``"_robust"`` or ``"_robust_<s>sigma"``."""
    if robust:
        return "_robust" if float(sigmas) == ROBUST_SIGMAS else f"_robust_{path_safe(f'{float(sigmas):g}')}sigma"
    return "_estimator" if estimator else ""


def register() -> None:
    """Store the lab's schemas in Hydra's ConfigStore; register :func:`state_suffix`."""
    schema_register({"lab_config": LabConfig})
    OmegaConf.register_new_resolver("inspection.lab.state_suffix", state_suffix, replace=True)
