"""The team study by one command (docs/teams.md): train teams of several sizes over seeds, evaluate, one report.

    python -m inspection.team.reproduce team_scale=smoke     # every stage at tiny budgets (tests)
    python -m inspection.team.reproduce team_scale=fast      # M = 1, 2, 3, three seeds each, a reduced fast preset

Three stages into ``root`` (``outputs/team_reproduce/<scale>`` by default):

1. ``train``: per team size M, one Hydra multirun of :mod:`inspection.train` (``team=M``) over the seeds into
   ``<root>/train/team-<M>_seed-<seed>`` (fixed names) with ``train.resume=auto``: a relaunch skips the runs whose
   checkpoint is finished, goes on with the ones a kill left unfinished from their last checkpoint, and trains
   again the ones killed before their first;
2. ``evaluate``: :func:`inspection.evaluate.evaluate_runs` over ``<root>/train`` (the paper's env, the team
   filter off, decentralized and centralized) into ``<root>/train/team_evaluation``;
3. ``report``: ``<root>/report.md``: the team table, the settings and what each stage took, stamped
   (:mod:`inspection.results`).

The training sweeps run through :func:`inspection.reproduce.launch`: a reproduction killed with ``kill -9``
takes its training jobs with it.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from inspection import runs, schema
from inspection.checkpoint import CHECKPOINT_NAME
from inspection.reproduce import launch, python_module
from inspection.results import stamp
from inspection.runs import atomic_text, cli, one_line_errors
from inspection.evaluate import EvaluationSettings, evaluate_runs
from inspection.team import schema as team_schema

log = logging.getLogger(__name__)


def validate(cfg: DictConfig) -> DictConfig:
    """Every check that can fail before any stage starts (:class:`inspection.team.schema.TeamReproduceConfig`)."""
    return schema.checked(cfg, team_schema.TeamReproduceConfig)


def run_folder(root: Path, size: int, seed: int) -> Path:
    return root / "train" / f"team-{size}_seed-{seed}"


def finished(run: Path) -> bool:
    path = run / "checkpoints" / CHECKPOINT_NAME
    if not path.is_file():
        return False
    try:
        return bool(torch.load(path, map_location="cpu", weights_only=True).get("finished", False))
    except Exception:  # a checkpoint a kill cut short: train again
        return False


def stage_train(root: Path, cfg: DictConfig) -> dict:
    scale = cfg.team_scale
    trained = 0
    for size in scale.team_sizes:
        todo = [seed for seed in range(scale.seeds) if not finished(run_folder(root, size, seed))]
        for seed in todo:  # killed before its first checkpoint: nothing to go on from, its events start again
            if not (run_folder(root, size, seed) / "checkpoints" / CHECKPOINT_NAME).is_file():
                shutil.rmtree(run_folder(root, size, seed), ignore_errors=True)
        if not todo:
            log.info("team of %d: every seed is trained, skipped", size)
            continue
        launch(python_module(
            "inspection.train", "-m", f"+obs={scale.obs}", f"team={size}", f"seed={','.join(map(str, todo))}",
            f"ppo={scale.ppo}", f"train.total_steps={scale.total_steps}", "train.resume=auto", f"progress={cfg.progress}",
            f"progress_every={cfg.progress_every}", "num_threads=1", f"hydra/launcher={scale.launcher}",
            f"hydra.sweep.dir={root / 'train'}", f"hydra.sweep.subdir=team-{size}_seed-${{seed}}",
            *scale.train_overrides,
        ))
        trained += len(todo)
    missing = [str(run_folder(root, m, s)) for m in scale.team_sizes for s in range(scale.seeds)
               if not finished(run_folder(root, m, s))]
    if missing:
        raise RuntimeError(f"training ended without a finished checkpoint in {missing}")
    return {"trained": trained}


def write_report(root: Path, cfg: DictConfig, times: dict) -> Path:
    scale = cfg.team_scale
    table_path = root / "train" / "team_evaluation" / "team_table.md"
    table = table_path.read_text() if table_path.is_file() else "(no evaluation yet)\n"
    lines = [
        f"# The team study ({scale.name})", "",
        f"Teams of {list(scale.team_sizes)} deputies, obs {scale.obs}, {scale.seeds} seeds each, the `{scale.ppo}` "
        f"preset for {scale.total_steps} team steps (train overrides: {list(scale.train_overrides)}); evaluated over "
        f"{scale.episodes} episodes per run and filter setting in the paper's env.", "",
        table.split("\n", 2)[2] if table.startswith("# ") else table, "",
        "Stage wall times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items()), "",
        "```json", json.dumps(stamp(), indent=1), "```", "",
    ]
    return atomic_text(root / "report.md", "\n".join(lines))


def reproduce(cfg: DictConfig) -> Path:
    cfg = validate(cfg)
    root = Path(cfg.root)
    root.mkdir(parents=True, exist_ok=True)
    times = {}
    with runs.lock_run(root):
        for stage in cfg.stages:
            started = time.perf_counter()
            if stage == "train":
                stage_train(root, cfg)
            elif stage == "evaluate":
                evaluate_runs(root / "train", EvaluationSettings(
                    episodes=cfg.team_scale.episodes, seed=cfg.seed, rta=tuple(cfg.rta_settings),
                    env=runs.composed_group("env", "paper"), max_steps=cfg.team_scale.max_steps, export=False,
                    progress=cfg.progress, progress_every=cfg.progress_every))
            else:
                write_report(root, cfg, times)
            times[stage] = time.perf_counter() - started
            log.info("stage %s done in %.0f s", stage, times[stage])
    return root / "report.md"


team_schema.register()
runs.register_resolvers()


@hydra.main(version_base="1.3", config_path="../conf", config_name="team_reproduce")
@one_line_errors
def main(cfg: DictConfig) -> str:
    with runs.discarded_on_failure():  # a refused launch leaves no record of itself
        cfg = validate(cfg)
    log.info("team study into %s: %s", runs.shown(cfg.root), OmegaConf.to_container(cfg.team_scale))
    report = reproduce(cfg)
    print(f"wrote {runs.shown(report)} (and {runs.shown(Path(cfg.root) / 'train')}: the runs and their evaluation)")
    return str(report)


if __name__ == "__main__":
    cli(main)
