"""Typed configs: one schema per config group and per entry point, checked when the config is composed.

Two layers of checks, both before any work:

1. **Types and choices**, by Hydra while it composes (structured configs; enums from the code's tuples).
2. **Ranges and relations**, by :func:`checked` right after: a field's range in its metadata (:func:`number`), a
   schema's ``relations``; :class:`ConfigError` in one line (``ppo.lr must be > 0 and <= 1, got -1.0``). Enums come
   back as plain strings, so a checkpoint stores plain containers.

:func:`register` stores the schemas in Hydra's ConfigStore (the lab's: :mod:`inspection.lab.schema`).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import operator
import typing
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, List, Optional

from omegaconf import MISSING, DictConfig, OmegaConf

from inspection.constants import (EVALUATION_SEED, LEARN_WAYS, MAX_DEPUTIES, OFF_POLICY_LEARNERS, PENALTY_KINDS,
                                  STUDY_WAYS, TEAM_ALGORITHMS, TEAM_POLICIES)
from inspection.dynamics import ORBIT_PERIOD
from inspection.task import OBSERVATIONS, SUN_ANGLE_OBS, TASKS, reward_terms
from inspection.rta.filter import MAX_DISCRETE_ITERS, SOLVERS
from inspection.rta.hold import MAX_SUBSTEPS, divides
from inspection.rta.team import MODES
from inspection.rta.transform import NO_CENTRALIZED_ATTITUDE, NO_TEAM_HOLD, SETTINGS as RTA_SETTINGS
from inspection.runs import register_resolvers


class ConfigError(ValueError):
    """A config value out of range (one line: the key, the value, what is allowed)."""


MAX_BATCH = 2**20  # envs or episodes in one batch: beyond, the k-means sensor alone needs more memory than a machine has
MAX_DURATION = 1e6  # space s of one lab run (185 orbits; 5e6 ticks at S_t = 10): beyond, a recording outgrows memory
# env steps of one budget: 11.6 days at 10^6 steps/s, beyond any device's rate (docs/training.md): a typo, not a run
MAX_STEPS = 10**12


def choices(name: str, allowed, module: str = __name__) -> type[Enum]:
    """A str enum of ``allowed``, ``module``'s ``name`` (cloudpickle sends it by reference)."""
    from enum import StrEnum

    return StrEnum(name, {str(option): str(option) for option in allowed}, module=module)


SunAngleObs = choices("SunAngleObs", SUN_ANGLE_OBS)
Solver = choices("Solver", SOLVERS)
ValueClipStyle = choices("ValueClipStyle", ("rllib", "ppo2"))
TeamPolicy = choices("TeamPolicy", TEAM_POLICIES)
TeamAlgorithm = choices("TeamAlgorithm", TEAM_ALGORITHMS)


def number(default: Any = MISSING, *, ge: float | None = None, gt: float | None = None, le: float | None = None,
           lt: float | None = None):
    """A numeric field with its range for :func:`checked` (``None`` passes)."""
    return field(default=default, metadata={"ge": ge, "gt": gt, "le": le, "lt": lt})


def steps(default: Any = MISSING):
    """A budget of env steps, 1 to :data:`MAX_STEPS`, ``1e6`` allowed (typed ``Any``); an int once :func:`checked`."""
    return field(default=default, metadata={"ge": 1, "le": MAX_STEPS, "integral": True})


def one_of(allowed, default: Any = MISSING):
    """A field of choices an enum cannot hold (mixed types, a live table)."""
    return field(default=default, metadata={"one_of": allowed})


def some_of(allowed, default: Any = MISSING, may_be_empty: bool = False):
    """A list of distinct choices of ``allowed``, at least one unless ``may_be_empty``."""
    value = {"default_factory": lambda: list(default)} if isinstance(default, (list, tuple)) else {"default": default}
    return field(**value, metadata={"some_of": allowed, "may_be_empty": may_be_empty})


def _spelled(allowed) -> str:
    """Choices as a config spells them: ``auto, true, false``."""
    return ", ".join(str(o).lower() if isinstance(o, bool) else str(o) for o in allowed)


def _range_error(key: str, value, meta: dict) -> str | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return f"{key} must be a finite number, got {value!r}"
    tests = {"ge": (">=", operator.ge), "gt": (">", operator.gt), "le": ("<=", operator.le), "lt": ("<", operator.lt)}
    bounds = [(sign, meta[name], test) for name, (sign, test) in tests.items() if meta.get(name) is not None]
    if all(test(value, bound) for _, bound, test in bounds):
        return None
    def shown(bound) -> str:  # a bound as its config spelling would read
        if bound == 2**31:
            return "2**31"
        if isinstance(bound, int) and bound >= 10**6 and str(bound).rstrip("0") == "1":
            return f"1e{len(str(bound)) - 1}"
        return f"{bound:g}" if isinstance(bound, float) else str(bound)

    return f"{key} must be {' and '.join(f'{sign} {shown(bound)}' for sign, bound, _ in bounds)}, got {value!r}"


@functools.cache
def _hints(schema: type) -> dict:
    """A schema's field types, resolved, ``Optional[X]`` as ``X``."""
    resolved = {}
    for name, hint in typing.get_type_hints(schema).items():
        inner = [a for a in typing.get_args(hint) if a is not type(None)]
        resolved[name] = inner[0] if typing.get_origin(hint) is typing.Union and len(inner) == 1 else hint
    return resolved


def _schema_of(schema: type, f: dataclasses.Field) -> type | None:
    """The dataclass a field of ``schema`` holds (maybe Optional), else None."""
    hint = _hints(schema)[f.name]
    return hint if isinstance(hint, type) and dataclasses.is_dataclass(hint) else None


def _unknown(key: str, name: str, known: list[str]) -> str:
    close = difflib.get_close_matches(name, known, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"{key} is not a setting here{hint}; the settings are [{', '.join(known)}]"


def _integral_error(key: str, value) -> str | None:
    fractional = isinstance(value, float) and math.isfinite(value) and not value.is_integer()
    if fractional or (value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)))):
        return f"{key} must be a whole number of steps, got {value!r}"
    return None


def _problems(node, schema: type, prefix: str, integral: dict | None = None) -> list[str]:
    """``<key> must be ..., got ...`` lines for what ``node`` breaks, unknown keys first; fills ``integral``
    {key: int} for :func:`steps` floats."""
    known = [f.name for f in dataclasses.fields(schema)]
    problems = [_unknown(f"{prefix}{key}", key, known) for key in (node.keys() if OmegaConf.is_dict(node) else ())
                if key not in known and not (key == "hydra" and not prefix)]  # Hydra's own node, when composed with it
    integral = {} if integral is None else integral
    for f in dataclasses.fields(schema):
        key, value = f"{prefix}{f.name}", node.get(f.name)
        inner = _schema_of(schema, f)
        if inner is not None:
            problems += [] if value is None else _problems(value, inner, f"{key}.", integral)
        elif f.metadata.get("integral") and _integral_error(key, value):
            problems.append(_integral_error(key, value))
        elif {"ge", "gt", "le", "lt"} & f.metadata.keys():
            error = _range_error(key, value, f.metadata)
            if error:
                problems.append(error)
            elif f.metadata.get("integral") and isinstance(value, float):
                integral[key] = int(value)
        elif "one_of" in f.metadata and value not in f.metadata["one_of"]:
            problems.append(f"{key} must be one of [{_spelled(f.metadata['one_of'])}], got {value!r}")
        elif "some_of" in f.metadata:
            listed = list(value)
            empty = not listed and not f.metadata["may_be_empty"]
            if empty or len(set(listed)) < len(listed) or any(v not in f.metadata["some_of"] for v in listed):
                problems.append(f"{key} must list some of [{_spelled(f.metadata['some_of'])}], each once, got {listed}")
    if not problems and hasattr(schema, "relations"):
        problems += schema.relations(node, prefix)
    return problems


def checked(cfg: DictConfig, schema: type) -> DictConfig:
    """``cfg`` as a plain struct config once ``schema``'s ranges and relations hold, else :class:`ConfigError`."""
    integral = {}
    problems = _problems(cfg, schema, "", integral)
    if problems:
        raise ConfigError(problems[0] + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    plain = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False, enum_to_str=True))
    for key, value in integral.items():  # 1e6 -> 1000000 (an interpolation of such a key gets the int too)
        OmegaConf.update(plain, key, value, merge=False)
    OmegaConf.set_struct(plain, True)
    return plain


# ---------------------------------------------------------------------------------- the groups
@dataclass
class ObsSchema:
    """conf/obs/*.yaml: the observation variant (docs/observations_and_reward.md)."""

    variant: str = one_of(OBSERVATIONS)
    sun_angle_obs: SunAngleObs = SunAngleObs.wrapped


@dataclass
class EnvSchema:
    """conf/env/*.yaml: InspectionEnv's keywords."""

    task: str = one_of(TASKS, "inspection")  # a key of task.TASKS: inspection | weighted | sixdof (docs/tasks.md)
    half_weighted: bool = False  # the weighted task's: no weight on the far hemisphere
    costs: bool = False  # each step's row violations as keys (docs/training.md#costs); on for learn=lagrangian
    reward: Any = MISSING  # a name of env.REWARDS (paper | act3 | weighted) or the terms: {new_point: 0.2, delta_v: 0.1, ...}
    illumination: bool = True
    crash_radius: float = number(gt=0)
    max_distance: float = number(gt=0)
    max_steps: int = number(ge=1)
    dt: float = number(gt=0, le=ORBIT_PERIOD)  # s, at most one orbit (InspectionEnv's bound)

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        problems = []
        try:
            terms = reward_terms(OmegaConf.to_container(node.reward) if OmegaConf.is_config(node.reward) else node.reward)
            if terms.new_weight and node.task in TASKS and not TASKS[node.task].weighted:
                problems.append(f"{prefix}reward term new_weight needs a weighted task ({prefix}task=weighted), got "
                                f"{prefix}task={node.task}")
            if terms.facing and node.task in TASKS and not TASKS[node.task].attitude:
                problems.append(f"{prefix}reward term facing needs the sixdof task ({prefix}task=sixdof), got "
                                f"{prefix}task={node.task}")
        except ValueError as error:
            problems.append(f"{prefix}{error}")
        if node.max_distance <= node.crash_radius:
            problems.append(f"{prefix}max_distance ({node.max_distance}) must be > {prefix}crash_radius ({node.crash_radius})")
        return problems


@dataclass
class RTASchema:
    """conf/rta/*.yaml: the SafetyFilter transform (docs/filter.md#filter-settings)."""

    _target_: str = "inspection.rta.transform.SafetyFilter"
    enabled: bool = MISSING
    mode: str = "decentralized"  # a team's filter (MODES); one deputy's has none (ignored)
    position_key: str = "position"
    velocity_key: str = "velocity"
    solver: Solver = Solver.exact
    discrete_dt: Optional[float] = number(None, gt=0, le=ORBIT_PERIOD)  # s, at most one orbit
    discrete_iters: int = number(2, ge=1, le=MAX_DISCRETE_ITERS)
    filter_dt: Optional[float] = number(None, gt=0)  # s: one deputy's filter inside the env's hold (None: once a step)
    intervention_tol: float = number(0.01, ge=0)
    robust_position_margin: float = number(0.0, ge=0)
    robust_velocity_margin: float = number(0.0, ge=0)
    robust_std_key: Optional[str] = None
    robust_sigmas: float = number(3.0, ge=0)

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        if node.mode == "off":
            return [f"{prefix}mode=off: the filter is switched off with rta=off; {prefix}mode is the team filter's, "
                    f"one of [{_spelled(MODES)}]"]
        if node.mode not in MODES:
            return [f"{prefix}mode must be one of [{_spelled(MODES)}], got {node.mode!r}"]
        for key, what in (("discrete_dt", "the filter's rows"), ("filter_dt", "the filter's rate")):
            if not node.enabled and node[key] is not None:
                return [f"{prefix}{key}={node[key]} sets {what}, but rta=off runs without a filter: add rta=on"]
        return []


@dataclass
class PPOSchema:
    """conf/ppo/*.yaml: docs/training.md#ppo-hyperparameters-table-2."""

    total_steps: Any = steps()
    num_envs: int = number(ge=1, le=MAX_BATCH)
    batch_size: int = number(ge=1)
    minibatch_size: int = number(ge=1)
    epochs: int = number(ge=1)
    lr: float = number(gt=0, le=1)  # Adam's step size: above 1 it is no learning rate
    gamma: float = number(gt=0, le=1)
    gae_lambda: float = number(ge=0, le=1)
    clip_epsilon: float = number(gt=0)
    critic_coeff: float = number(ge=0)
    entropy_coeff: float = number(ge=0)
    value_clip: Optional[float] = number(gt=0)
    value_clip_style: ValueClipStyle = MISSING
    kl_coeff: float = number(ge=0, le=1e6)
    kl_target: float = number(gt=0)
    normalize_advantage: bool = MISSING
    max_grad_norm: Optional[float] = number(gt=0)
    init_log_std: float = number(ge=-20, le=5)  # an initial std from 2e-9 to 148 N (the thrust box is 1 N)

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        return [f"{prefix}batch_size ({node.batch_size}) must be a multiple of {prefix}{key} ({node[key]})"
                for key in ("minibatch_size", "num_envs") if node.batch_size % node[key]]


# the ppo keys a population's members may differ in (inspection.population: each has a per-member form)
POPULATION_KEYS = ("ppo.lr", "ppo.clip_epsilon", "ppo.entropy_coeff", "ppo.kl_coeff", "ppo.kl_target",
                   "ppo.max_grad_norm", "ppo.init_log_std")
PopulationKey = choices("PopulationKey", POPULATION_KEYS)
MAX_POPULATION = 256


@dataclass
class TrainSchema:
    """The ``train`` node of conf/train.yaml."""

    total_steps: Any = steps()
    checkpoint_every: int = number(ge=1)
    keep_checkpoints: bool = MISSING
    eval_episodes: int = number(ge=0, le=MAX_BATCH)
    eval_seed: int = number(ge=0)
    resume: Optional[str] = None
    stop_after_iterations: Optional[int] = number(None, ge=1)
    population: int = number(1, ge=1, le=MAX_POPULATION)  # members trained in one process (inspection.population)
    population_key: Optional[PopulationKey] = None  # the grid's key: members differ in it, not in their seed
    population_values: List[float] = dataclasses.field(default_factory=list)  # the grid: one value per member
    member_dir: Optional[str] = None  # where members go: a path with {obs} {seed} {value} {name}; null: <job>/<name>

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        if node.population_key is None:
            return [f"{prefix}population_values is the grid of {prefix}population_key: give both, got values "
                    f"{list(node.population_values)} and no key"] if len(node.population_values) else []
        if len(node.population_values) != node.population:
            return [f"{prefix}population_values must hold {prefix}population={node.population} values (one per member) "
                    f"for {prefix}population_key={node.population_key}, got {list(node.population_values)}"]
        return []


PROGRESS = ("auto", True, False)


@dataclass
class ProgressSchema:
    """How a long-running entry point shows progress (inspection.progress)."""

    progress: Any = one_of(PROGRESS, "auto")
    progress_every: float = number(30.0, gt=0)


@dataclass
class RunSchema(ProgressSchema):
    """A training entry point's top: seed, device, threads, progress."""

    seed: int = number(0, ge=0, lt=2**31)
    device: str = "auto"  # checked by inspection.trainer.resolve_device (it asks torch what is available)
    num_threads: int = number(1, ge=1)


@dataclass
class TeamSchema:
    """conf/team/*.yaml (docs/teams.md#training-a-team); ``num_deputies`` None (``team=none``): one deputy."""

    num_deputies: Optional[int] = number(None, ge=1, le=MAX_DEPUTIES)
    policy: Optional[TeamPolicy] = None
    algorithm: Optional[TeamAlgorithm] = None

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        given = [f"{prefix}{key}={node[key]}" for key in ("policy", "algorithm") if node[key] is not None]
        if node.num_deputies is None and given:
            return [f"{given[0]} is a team's setting, but there is no team (team=none: one deputy): add team=<M>"]
        if node.num_deputies is not None and len(given) < 2:
            return [f"{prefix}policy and {prefix}algorithm must be given for a team, got {OmegaConf.to_container(node)}"]
        return []


LearnWay = choices("LearnWay", LEARN_WAYS)
PenaltyKind = choices("PenaltyKind", PENALTY_KINDS)
FILTERED_WAYS = ("replace", "layer")  # the ways that learn through the env's filter: rta=on, one deputy, one run
Learner = choices("Learner", ("ppo", *OFF_POLICY_LEARNERS))


@dataclass
class SACSchema:
    """conf/sac/*.yaml: ``learn.learner=sac | td3``'s settings."""

    lr: float = number(gt=0, le=1)  # Adam's, for the actor, both critics and (sac) α
    batch_size: int = number(ge=1)  # transitions per gradient step
    buffer_size: int = number(ge=1, le=MAX_BATCH * 64)  # the replay buffer's transitions
    updates_per_step: float = number(gt=0, le=64)  # gradient steps per env step collected
    warmup_steps: int = number(ge=0)  # env steps of uniform random actions before the first update
    tau: float = number(gt=0, le=1)  # the target critics' soft update
    gamma: float = number(gt=0, le=1)  # sac: α starts at 1 and is tuned toward the entropy -|A| (torchrl's SACLoss)
    exploration_noise: float = number(0.1, ge=0, le=10)  # td3: collection's N(0, σ²), σ a fraction of the action box
    policy_noise: float = number(0.2, ge=0, le=10)  # td3: the target policy smoothing noise's σ (of the box)
    noise_clip: float = number(0.5, ge=0, le=10)  # td3: that noise clipped to ± this (of the box)
    policy_delay: int = number(2, ge=1)  # td3: critic steps per actor step (and soft update of the targets)


@dataclass
class LearnSchema:
    """conf/learn/*.yaml: how training learns with the safety filter (docs/training.md#ways-to-learn-with-the-filter)."""

    way: LearnWay = LearnWay.env
    penalty: float = number(0.0, ge=0)  # replace: c of the intervention penalty in the reward
    penalty_kind: PenaltyKind = PenaltyKind.norm  # norm: -c ||u_safe - u_des|| | count: -c per intervention
    alias_penalty: float = number(0.0, ge=0)  # layer: c of c * ||mu - proj(mu)||^2 in the loss (sac, td3: a - proj(a))
    learner: Learner = Learner.ppo  # ppo | sac | td3 (inspection.sac: one deputy, learn=env | layer; the sac group's)
    # the lagrangian way's (inspection.lagrangian.Multiplier; OmniSafe's PPOLag defaults for λ)
    cost_limit: float = number(1.0, ge=0)  # the mean episode cost J_c allowed (conf/learn/lagrangian.yaml)
    multiplier_lr: float = number(0.035, gt=0, le=1)  # Adam's step size on λ
    multiplier_init: float = number(0.001, ge=0)  # λ at the start

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        for key, way in (("penalty", "replace"), ("alias_penalty", "layer")):
            if node[key] > 0 and str(node.way) != way:
                return [f"{prefix}{key}={node[key]} is the {way} way's, but {prefix}way={node.way}: add learn={way}"]
        return []


@dataclass
class TrainConfig(RunSchema):
    """conf/train.yaml (``python -m inspection.train``)."""

    obs: Optional[ObsSchema] = None  # +obs=all | +obs=none (required: inspection.train says so)
    env: EnvSchema = MISSING
    rta: RTASchema = MISSING
    lab_noise: Any = MISSING  # a transform spec (_target_, enabled, its class's keywords: LabNoise or LabInTheLoop)
    ppo: PPOSchema = MISSING
    train: TrainSchema = MISSING
    transforms: Any = MISSING  # slot -> a transform spec (_target_ and keywords) or null
    team: TeamSchema = MISSING  # team=<M>: a team of M deputies (inspection.team.train); team=none: one deputy
    learn: LearnSchema = MISSING  # learn=env | replace | layer | lagrangian
    sac: SACSchema = MISSING  # learn.learner=sac | td3's (conf/sac)

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        envs = node.train.population * node.ppo.num_envs
        if envs > MAX_BATCH:
            return [f"train.population × ppo.num_envs must be <= {MAX_BATCH} (one env holds every member's), got "
                    f"{node.train.population} × {node.ppo.num_envs} = {envs}"]
        if node.learn.learner in OFF_POLICY_LEARNERS and (node.team.num_deputies is not None or node.train.population > 1
                                                          or str(node.learn.way) not in ("env", "layer")):
            return [f"learn.learner={node.learn.learner} trains one deputy in one run with learn=env or layer, got team="
                    f"{node.team.num_deputies or 'none'} train.population={node.train.population} learn={node.learn.way}"]
        if str(node.learn.way) in FILTERED_WAYS:
            way, filtered = node.learn.way, node.transforms.get("rta")
            if filtered is None or not filtered.get("enabled", True):
                return [f"learn.way={way} learns through the env's safety filter, but rta=off: add rta=on"]
            if node.train.population > 1:
                return [f"learn.way={way} trains one run at a time, got train.population={node.train.population}"]
        if str(node.learn.way) == "lagrangian" and (node.rta.enabled or node.train.population > 1):
            return ["learn=lagrangian trains one run without the filter (rta=off, train.population=1), got "
                    + ("rta=on" if node.rta.enabled else "train.population > 1")]
        if node.rta.enabled and node.rta.get("filter_dt") is not None and not divides(node.env.dt, node.rta.filter_dt):
            return [f"rta.filter_dt must divide env.dt={node.env.dt} s into 1 to {MAX_SUBSTEPS} whole sub-steps, got "
                    f"{node.rta.filter_dt}"]
        if node.team.num_deputies is None:
            return []
        filtered, attitude = node.transforms.get("rta") or {}, TASKS[node.env.task].attitude
        if attitude and filtered.get("enabled", True) and (
                filtered.get("mode") == "centralized" or str(node.learn.way) == "layer"):
            return [f"{NO_CENTRALIZED_ATTITUDE}, got rta.mode={filtered.get('mode')} learn={node.learn.way}"]
        if not attitude and filtered.get("enabled", True) and filtered.get("filter_dt") is not None:
            return [f"{NO_TEAM_HOLD}, got rta.filter_dt={filtered.filter_dt} team={node.team.num_deputies}"]
        return []


def env_keywords(cfg: DictConfig) -> dict:
    """``cfg.env`` as keywords, ``costs`` on for ``learn=lagrangian``."""
    env = OmegaConf.to_container(cfg.env, resolve=True)
    return {**env, "costs": True} if str(cfg.learn.way) == "lagrangian" else env


@dataclass
class EvaluateConfig(ProgressSchema):
    """conf/evaluate.yaml (``python -m inspection.evaluate``)."""

    run: str = MISSING
    episodes: int = number(100, ge=1, le=MAX_BATCH)
    seed: int = number(EVALUATION_SEED, ge=0)
    rta_settings: List[str] = some_of(RTA_SETTINGS)
    require_obs: Optional[str] = None
    in_training_env: bool = False
    max_steps: Optional[int] = number(None, ge=1)
    record: int = number(1, ge=0)
    figures: bool = True
    export: bool = True
    ship: Optional[str] = None
    ship_overwrite: bool = False
    folder: str = "evaluation"
    num_threads: int = number(2, ge=1)
    trust: bool = False
    select_unfinished: bool = False
    env: EnvSchema = MISSING
    rta: RTASchema = MISSING
    lab_noise: Any = MISSING

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        allowed = [None, *OBSERVATIONS]
        return [] if node.require_obs in allowed else [f"{prefix}require_obs must be one of [null, {_spelled(OBSERVATIONS)}], got {node.require_obs!r}"]


STAGES = ("train", "evaluate", "lab", "report")  # inspection.reproduce's, in their order
LAUNCHERS = ("basic", "local2", "joblib", "slurm", "submitit_slurm", "submitit_local")
Launcher = choices("Launcher", LAUNCHERS)


def overrides_relation(node, prefix: str, keys: tuple[str, ...]) -> list[str]:
    return [f"{prefix}{key} must be a list of key=value overrides, got {list(node[key])}" for key in keys
            if any("=" not in str(o) for o in node[key])]


@dataclass
class ScaleTrainSchema:
    ppo: str = MISSING
    env: str = MISSING
    total_steps: Any = steps()
    population: bool = False  # the seeds of a variant as populations (inspection.population), not separate jobs
    # members per population: the largest size <= this that divides the seeds (None: all); docs/reproduce.md
    population_size: Optional[int] = number(None, ge=1, le=MAX_POPULATION)
    overrides: List[str] = field(default_factory=list)

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        return overrides_relation(node, prefix, ("overrides",))


@dataclass
class ScaleEvaluateSchema:
    episodes: int = number(ge=1, le=MAX_BATCH)
    max_steps: Optional[int] = number(None, ge=1)
    export: bool = True


@dataclass
class ScaleLabSchema:
    duration: float = number(gt=0, le=MAX_DURATION)  # space s of each experiment


@dataclass
class ScaleReportSchema:
    bootstrap_reps: int = number(10000, ge=100)


@dataclass
class ScaleTeamsSchema:
    """A scale's ``teams`` (docs/reproduce.md#teams): the team sizes to train (none: one deputy only)."""

    sizes: List[int] = field(default_factory=list)
    obs: str = one_of(OBSERVATIONS, "all")
    rta_settings: List[str] = some_of(RTA_SETTINGS, ("off", "decentralized", "centralized"))

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        sizes = list(node.sizes)
        bad = len(set(sizes)) < len(sizes) or any(not 1 <= m <= MAX_DEPUTIES for m in sizes)
        return [f"{prefix}sizes must list distinct integers in [1, {MAX_DEPUTIES}], got {sizes}"] if bad else []


@dataclass
class ScaleSchema:
    """conf/scale/*.yaml: the reproduction's size."""

    name: str = MISSING
    seeds: int = number(ge=1)
    observations: List[str] = some_of(OBSERVATIONS, may_be_empty=True)  # []: no single deputy's runs
    launcher: Launcher = MISSING
    train: ScaleTrainSchema = MISSING
    evaluate: ScaleEvaluateSchema = MISSING
    lab: ScaleLabSchema = MISSING
    report: ScaleReportSchema = MISSING
    teams: ScaleTeamsSchema = field(default_factory=ScaleTeamsSchema)
    ways: List[str] = some_of(STUDY_WAYS, (), may_be_empty=True)  # the learning study's (docs/reproduce.md#the-learning-study)
    filter_dt: Optional[float] = number(None, gt=0)  # s: rta.filter_dt of its runs and tests (docs/filter.md)


@dataclass
class ReproduceConfig(ProgressSchema):
    """conf/reproduce.yaml (``python -m inspection.reproduce``)."""

    scale: ScaleSchema = MISSING
    root: str = MISSING
    seeds: int = number(ge=1)
    observations: List[str] = some_of(OBSERVATIONS, may_be_empty=True)
    stages: List[str] = some_of(STAGES)
    launcher: Launcher = MISSING
    launcher_overrides: List[str] = field(default_factory=list)
    train_overrides: List[str] = field(default_factory=list)
    install_policies: bool = False

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        if not node.observations and not node.scale.teams.sizes:
            return ["observations=[] trains no single deputy, and the scale has no teams: nothing to train"]
        return overrides_relation(node, prefix, ("train_overrides", "launcher_overrides"))


ENTRY_POINTS = {"train_config": TrainConfig, "evaluate_config": EvaluateConfig, "reproduce_config": ReproduceConfig}


def register(schemas: dict | None = None) -> None:
    """Store ``schemas`` (default :data:`ENTRY_POINTS`) in Hydra's ConfigStore; register the resolvers."""
    from hydra.core.config_store import ConfigStore

    register_resolvers()
    for name, node in (ENTRY_POINTS if schemas is None else schemas).items():
        ConfigStore.instance().store(name=name, node=node)
