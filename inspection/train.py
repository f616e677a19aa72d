"""PPO training of one inspection NNC (docs/training.md) or of a team of deputies (docs/teams.md), a Hydra entry point.

Usage::

    python -m inspection.train +obs=all seed=3                      # the paper preset (Table 2), 5e6 steps
    python -m inspection.train +obs=none ppo=fast                   # the fast preset
    python -m inspection.train +obs=all train.total_steps=30000     # a smaller budget
    python -m inspection.train +obs=all env=act3 rta=on device=cuda
    python -m inspection.train +obs=all team=3 ppo=fast                    # MAPPO: one policy shared by 3 deputies
    python -m inspection.train +obs=all team=3 team.algorithm=ippo team.policy=per_deputy
    python -m inspection.train -m +obs=all team=1,2,3 seed=0,1             # a sweep over team sizes and seeds
    python -m inspection.train train.resume=outputs/train/<date>/<run>   # continue a killed run (the printed folder)
    python -m inspection.train -m +obs=none,all seed=0,1            # a sweep, one job after the other
    python -m inspection.train -m hydra/launcher=joblib hydra.launcher.n_jobs=2 +obs=none,all seed=0,1
    python -m inspection.train -m hydra/launcher=local2 ...          # the same: conf/hydra/launcher/local2.yaml
    python -m inspection.train -m hydra/launcher=slurm hydra.launcher.partition=<p> +obs=none,all seed='range(10)'

PPO as the paper's RLlib PPO has it: torchrl's ``ClipPPOLoss`` in plain tensors (:func:`ppo_loss`) plus RLlib's
adaptive KL penalty and clamped value loss; one iteration collects ``batch_size`` steps from ``num_envs`` envs
(``inspection.collect.rollouts``), computes GAE with the collecting critic and runs ``epochs`` passes of
minibatch Adam steps (:mod:`inspection.ppo`, the loop :mod:`inspection.trainer`). ``team=<M>`` trains a team with
the same loop (:class:`inspection.team.train.Team`), ``train.population=K`` hands the job to
:mod:`inspection.population`. The run folder gets
TensorBoard events, an HPARAMS row, the custom-scalars layout and ``checkpoints/last.pt`` (atomic, an
:class:`inspection.checkpoint.Checkpoint`); ``train.resume`` goes on from it.

Ctrl-C, SIGTERM, SIGUSR1 and SIGUSR2 (submitit's, under Slurm) write the checkpoint at the end of the iteration in progress and end with one line
that says how to go on, exit status 75.

Semantics and why: docs/training.md#ppo-hyperparameters-table-2 (the loss, RLlib's terms, the presets),
docs/training.md#what-a-run-writes (every tag, the HPARAMS row, the checkpoint),
docs/training.md#populations-many-runs-in-one-process,
docs/training.md#stopping-and-going-on (stops, budgets, refused writes, exit statuses).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from inspection import population, runs, schema, trainer
from inspection.runs import cli, one_line_errors

schema.register()  # the typed schemas of conf/ppo and the train node
runs.register_resolvers()  # before @hydra.main composes conf/train.yaml, here and in every worker that imports us


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
@one_line_errors
def main(cfg: DictConfig) -> dict:
    """Validate, take the run folder's lock, train (:func:`inspection.trainer.launch`) one deputy or, with ``team``
    (also a resumed team's), a team; ``train.population=K`` (or a resumed population's folder) trains K members in
    one process (:mod:`inspection.population`)."""
    if cfg.train.get("population", 1) != 1 or cfg.train.get("population_key") is not None \
            or population.holds_population(cfg.train.resume):
        return trainer.launch(cfg, functools.partial(of_its_kind, population.train), population.validate,
                              population.load, population.POPULATION_NAME)
    return trainer.launch(cfg, functools.partial(of_its_kind, trainer.train))


def of_its_kind(train, cfg: DictConfig, run_dir: Path, checkpoint: dict | None, choices: dict) -> dict:
    """``train`` (a run's or a population's) with the run's kind of :class:`inspection.trainer.Recipe`, known once
    a resumed run has its checkpoint's config."""
    if cfg.team.num_deputies is None:
        return train(cfg, run_dir, checkpoint, choices, kind=trainer.OneDeputy)
    from inspection.team.train import Team  # a team's stack, loaded for a team only

    return train(cfg, run_dir, checkpoint, choices, kind=Team)


if __name__ == "__main__":
    sys.argv = runs.quote_numeric_group(sys.argv, "team")
    cli(main)
