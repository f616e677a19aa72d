"""PPO training of one NNC or of a team of deputies, a Hydra entry point (docs/training.md, docs/teams.md).

    python -m inspection.train +obs=all seed=3                   # the paper preset (Table 2)
    python -m inspection.train +obs=all team=3 ppo=fast          # MAPPO: one policy shared by 3 deputies
    python -m inspection.train -m +obs=none,all seed=0,1         # a sweep (docs/cluster.md: local2, slurm)
    python -m inspection.train train.resume=outputs/train/<date>/<run>   # go on after a stop (exit status 75)

Loop: :mod:`inspection.trainer`. Why: docs/training.md#what-a-run-writes, docs/training.md#stopping-and-going-on.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from inspection import population, runs, schema, trainer
from inspection.constants import OFF_POLICY_LEARNERS
from inspection.runs import cli, one_line_errors

schema.register()  # the typed schemas of conf/ppo and the train node
runs.register_resolvers()  # before @hydra.main composes conf/train.yaml, here and in every worker that imports us


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
@one_line_errors
def main(cfg: DictConfig) -> dict:
    """:func:`inspection.trainer.launch` of one deputy, a team (``team``) or K members in one process
    (``train.population=K``, or a resumed population's folder); returns the run's summary."""
    if cfg.train.get("population", 1) != 1 or cfg.train.get("population_key") is not None \
            or population.holds_population(cfg.train.resume):
        return trainer.launch(cfg, functools.partial(of_its_kind, population.train), population.validate,
                              population.load, population.POPULATION_NAME)
    return trainer.launch(cfg, functools.partial(of_its_kind, trainer.train))


def of_its_kind(train, cfg: DictConfig, run_dir: Path, checkpoint: dict | None, choices: dict) -> dict:
    """``train`` (a run's or a population's) with the run's :class:`inspection.trainer.Recipe`, known once a resumed
    run has its checkpoint's config."""
    if cfg.team.num_deputies is not None:
        from inspection.team.train import Team as kind  # a team's stack, loaded for a team only
    elif cfg.learn.get("learner", "ppo") in OFF_POLICY_LEARNERS:
        from inspection.sac import OneDeputyOffPolicy as kind  # torchrl's SAC or TD3 loss and buffer, for their runs
    else:
        kind = trainer.OneDeputy
    return train(cfg, run_dir, checkpoint, choices, kind=kind)


if __name__ == "__main__":
    sys.argv = runs.quote_numeric_group(sys.argv, "team")
    cli(main)
