"""Typed configs of the team study (``conf/team_reproduce.yaml``; a
team trains through ``conf/train.yaml``, its ``team`` group typed by :class:`inspection.schema.TeamSchema`), checked
as :mod:`inspection.schema` checks the single deputy's.

Apart from :mod:`inspection.schema` so that the single deputy's entry points do not load the team's modules.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, List, Optional

from omegaconf import MISSING

from inspection.constants import EVALUATION_SEED, MAX_DEPUTIES
from inspection.task import OBSERVATIONS
from inspection.schema import (
    MAX_BATCH, RTA_SETTINGS, Launcher, ProgressSchema, number, one_of, overrides_relation, some_of, steps,
)
from inspection.schema import register as schema_register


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
    rta_settings: List[str] = some_of(RTA_SETTINGS)
    seed: int = number(EVALUATION_SEED, ge=0)


ENTRY_POINTS = {"team_reproduce_config": TeamReproduceConfig}


def register() -> None:
    """Store the team's entry-point schemas in Hydra's ConfigStore (:func:`inspection.schema.register`)."""
    schema_register(ENTRY_POINTS)
