"""Typed configs of the team's entry points (``conf/team_train.yaml``, ``conf/team_evaluate.yaml``,
``conf/team_reproduce.yaml``), as :mod:`inspection.schema` types the single deputy's: the same two layers of checks
(types and choices by Hydra, ranges and relations by :func:`inspection.schema.checked`), on the groups they share
with it (``env``, ``ppo``, ``train``) and the team's own (``team``, the team filter's ``rta``, ``team_scale``).

Apart from :mod:`inspection.schema` so that the single deputy's entry points do not load the team's modules.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, List, Optional

from omegaconf import MISSING

from inspection.constants import EVALUATION_SEED
from inspection.env import MAX_DEPUTIES
from inspection.rta.team import SETTINGS as TEAM_FILTERS
from inspection.schema import (
    MAX_BATCH, EnvSchema, Launcher, ObsSchema, PPOSchema, ProgressSchema, RunSchema, TrainSchema, choices, number,
    one_of, overrides_relation, some_of, steps,
)
from inspection.schema import register as schema_register
from inspection.task import OBSERVATIONS
from inspection.team.networks import ALGORITHMS, POLICIES

TeamPolicy = choices("TeamPolicy", POLICIES, module=__name__)
TeamAlgorithm = choices("TeamAlgorithm", ALGORITHMS, module=__name__)


@dataclass
class TeamSchema:
    """conf/team/*.yaml: the team and its algorithm (docs/teams.md)."""

    num_deputies: int = number(ge=1, le=MAX_DEPUTIES)
    policy: TeamPolicy = MISSING
    algorithm: TeamAlgorithm = MISSING


@dataclass
class TeamTrainRTASchema:
    """conf/team_train.yaml's ``rta``: the team filter in the training env (docs/teams.md "Training with the
    filter")."""

    mode: str = one_of(TEAM_FILTERS, "off")
    discrete_dt: Optional[float] = number(None, gt=0)


@dataclass
class TeamTrainConfig(RunSchema):
    """conf/team_train.yaml (``python -m inspection.team.train``)."""

    obs: Optional[ObsSchema] = None
    env: EnvSchema = MISSING
    ppo: PPOSchema = MISSING
    team: TeamSchema = MISSING
    train: TrainSchema = MISSING
    rta: TeamTrainRTASchema = field(default_factory=TeamTrainRTASchema)

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        if node.rta.discrete_dt is not None and node.rta.mode == "off":
            return [f"rta.discrete_dt={node.rta.discrete_dt} sets the team filter's rows, but rta.mode=off trains "
                    "without a filter: add rta.mode=decentralized or rta.mode=centralized"]
        return [] if node.train.population == 1 else [
            f"train.population is inspection.train's (one deputy); a team trains one run per job, got "
            f"train.population={node.train.population}"]


@dataclass
class TeamEvaluateConfig(ProgressSchema):
    """conf/team_evaluate.yaml (``python -m inspection.team.evaluate``)."""

    run: str = MISSING
    episodes: int = number(100, ge=1, le=MAX_BATCH)
    seed: int = number(EVALUATION_SEED, ge=0)
    rta_modes: List[str] = some_of(TEAM_FILTERS)
    in_training_env: bool = False
    max_steps: Optional[int] = number(None, ge=1)
    discrete_dt: Optional[float] = number(None, gt=0)
    figures: bool = True
    num_threads: int = number(2, ge=1)


TEAM_STAGES = ("train", "evaluate", "report")  # inspection.team.reproduce's, in their order


@dataclass
class TeamScaleSchema:
    """conf/team_scale/*.yaml: the team study's size."""

    name: str = MISSING
    team_sizes: List[int] = MISSING
    seeds: int = number(ge=1)
    obs: str = one_of(OBSERVATIONS)
    ppo: str = MISSING
    total_steps: Any = steps()
    launcher: Launcher = MISSING
    train_overrides: List[str] = field(default_factory=list)
    episodes: int = number(ge=1, le=MAX_BATCH)
    max_steps: Optional[int] = number(None, ge=1)

    @staticmethod
    def relations(node, prefix: str) -> list[str]:
        sizes = list(node.team_sizes)
        problems = overrides_relation(node, prefix, ("train_overrides",))
        if not sizes or len(set(sizes)) < len(sizes) or any(not 1 <= m <= MAX_DEPUTIES for m in sizes):
            problems.append(f"{prefix}team_sizes must list distinct integers in [1, {MAX_DEPUTIES}], got {sizes}")
        return problems


@dataclass
class TeamReproduceConfig(ProgressSchema):
    """conf/team_reproduce.yaml (``python -m inspection.team.reproduce``)."""

    team_scale: TeamScaleSchema = MISSING
    root: str = MISSING
    stages: List[str] = some_of(TEAM_STAGES)
    rta_modes: List[str] = some_of(TEAM_FILTERS)
    seed: int = number(EVALUATION_SEED, ge=0)


ENTRY_POINTS = {"team_train_config": TeamTrainConfig, "team_evaluate_config": TeamEvaluateConfig,
                "team_reproduce_config": TeamReproduceConfig}


def register() -> None:
    """Store the team's entry-point schemas in Hydra's ConfigStore (:func:`inspection.schema.register`)."""
    schema_register(ENTRY_POINTS)
