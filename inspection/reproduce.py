"""The paper by one command, a Hydra entry point: ``python -m inspection.reproduce scale=smoke|fast|paper|team_smoke``.

Stages ``train``, ``evaluate``, ``lab``, ``report`` into ``root``, stamped in ``<root>/stages/<stage>.json``.
Why: docs/reproduce.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from inspection import POLICIES_DIR, runs, schema
from inspection.checkpoint import CHECKPOINT_NAME
from inspection.constants import EVALUATION_SEED
from inspection.lab.schema import EXPERIMENTS
from inspection.population import POPULATION_NAME
from inspection.schema import STAGES
from inspection.task import task_variant

log = logging.getLogger(__name__)


class ReproduceError(ValueError):
    """A reproduction setting that cannot run."""


def validate(cfg: DictConfig) -> DictConfig:
    """The config checked against :class:`inspection.schema.ReproduceConfig`, before any stage."""
    cfg = schema.checked(cfg, schema.ReproduceConfig)
    task_of(cfg)  # an env group no file has: one line now
    return cfg


def task_of(cfg: DictConfig) -> str:
    """The scale's task (its env group's ``task``); :class:`ReproduceError` for an unknown env."""
    try:
        return runs.composed_group("env", cfg.scale.train.env).get("task", "inspection")
    except ValueError:
        raise ReproduceError(f"scale.train.env must name a file of conf/env/, got {cfg.scale.train.env!r}") from None


# ------------------------------------------------------------------ stamps
def _stamp_path(root: Path, stage: str) -> Path:
    return root / "stages" / f"{stage}.json"


def read_stamp(root: Path, stage: str) -> dict | None:
    try:
        return json.loads(_stamp_path(root, stage).read_text())
    except (OSError, ValueError):
        return None


def write_stamp(root: Path, stage: str, inputs: dict, outcome: dict, wall_s: float, total_wall_s: float) -> None:
    """Write ``<root>/stages/<stage>.json`` atomically; ``wall_s`` this launch's, ``total_wall_s`` all of them."""
    path = _stamp_path(root, stage)
    runs.atomic_text(path, json.dumps({"inputs": inputs, "outcome": outcome, "wall_s": wall_s, "total_wall_s": total_wall_s,
                                  "finished": time.strftime("%Y-%m-%d %H:%M:%S")}, indent=2) + "\n")


class StageClock:
    """A stage's wall time in s summed over launches with the same inputs, ticked into
    ``<stage>.running.json``."""

    tick_s = 5.0

    def __init__(self, root: Path, stage: str, inputs: dict, previous: dict | None):
        self.path = _stamp_path(root, f"{stage}.running")
        self.inputs = inputs
        running = read_stamp(root, f"{stage}.running")
        if running is not None and running.get("inputs") == inputs:
            self.earlier_s = float(running["earlier_s"]) + float(running["launch_s"])
        elif stage == "train" and previous is not None and previous.get("inputs") == inputs:
            self.earlier_s = float(previous.get("total_wall_s", previous.get("wall_s", 0.0)))
        else:
            self.earlier_s = 0.0
        self.started = time.perf_counter()
        self._stop = threading.Event()
        self._write()
        self._thread = threading.Thread(target=self._run, name=f"{stage}-clock", daemon=True)
        self._thread.start()

    @property
    def launch_s(self) -> float:
        return time.perf_counter() - self.started

    def _write(self) -> None:
        runs.atomic_text(self.path, json.dumps({"inputs": self.inputs, "earlier_s": self.earlier_s,
                                                "launch_s": self.launch_s,
                                                "updated": time.strftime("%Y-%m-%d %H:%M:%S")}) + "\n")

    def _run(self) -> None:
        while not self._stop.wait(self.tick_s):
            with contextlib.suppress(OSError):  # a full disk loses a tick, not the stage
                self._write()

    def stop(self) -> None:
        """Stop the ticks, the running record up to date."""
        self._stop.set()
        self._thread.join()
        with contextlib.suppress(OSError):
            self._write()

    def finish(self) -> tuple[float, float]:
        """Stop, remove the running record; returns (this launch's wall s, total)."""
        self.stop()
        wall = self.launch_s
        self.path.unlink(missing_ok=True)
        return wall, self.earlier_s + wall


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.is_file() else "missing"


def _digests(runs: list[Path]) -> dict[str, str]:
    return {run.name: _digest(run / "checkpoints" / CHECKPOINT_NAME) for run in runs}


def training_runs(root: Path, cfg: DictConfig) -> list[Path]:
    """The train stage's run folders, in its order."""
    ways = [f"_way-{w}" for w in cfg.scale.ways] or [""]
    return [root / "train" / f"obs-{obs}{way}_seed-{seed}" for obs in variants(cfg) for way in ways
            for seed in range(cfg.seeds)]


def variants(cfg: DictConfig) -> list[str]:
    """The observation variants as the task names them: ``all``, ``weighted_all``, ..."""
    return [task_variant(task_of(cfg), obs) for obs in cfg.observations]


def team_runs(root: Path, cfg: DictConfig, sizes=None) -> list[Path]:
    """``<root>/teams/team-<M>_seed-<seed>`` for ``sizes`` (default the scale's)."""
    sizes = cfg.scale.teams.sizes if sizes is None else sizes
    return [root / "teams" / f"team-{size}_seed-{seed}" for size in sizes for seed in range(cfg.seeds)]


def finished(run: Path) -> bool:
    try:
        return bool(torch.load(run / "checkpoints" / CHECKPOINT_NAME, map_location="cpu", weights_only=True)["finished"])
    except Exception:  # none, or one a kill cut short: train again
        return False


# ------------------------------------------------------------------ stages
def python_module(*args: str) -> list[str]:
    return [sys.executable, "-m", *args]


# Ends the process group it leads (the sweep and every job process under it) when its stdin closes: when we
# end, however we end (SIGKILL included, the kernel closes our end of the pipe), or once the sweep is done.
_GUARD = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); sys.stdin.buffer.read(); "
          "os.killpg(os.getpgrp(), signal.SIGKILL)")


def _in_group(group: int) -> dict:
    """``Popen`` keywords for process group ``group`` (0: a new one)."""
    if sys.version_info >= (3, 11):
        return {"process_group": group}  # set by the C fork code: no Python runs between fork and exec
    return {"preexec_fn": lambda: os.setpgid(0, group)}


def launch(command: list[str]) -> None:
    """Run a child entry point in a process group a guard kills when we end (even by ``kill -9``); raises
    :class:`inspection.runs.Stopped` on a stop, ``RuntimeError`` on a failure."""
    log.info("running: %s", " ".join(command))
    guard = subprocess.Popen([sys.executable, "-c", _GUARD], stdin=subprocess.PIPE, **_in_group(0))
    try:
        child = subprocess.Popen(command, env={**os.environ, "HYDRA_FULL_ERROR": "1"}, stdin=subprocess.DEVNULL,
                                 **_in_group(guard.pid))
        try:
            returncode = child.wait()
        except BaseException as error:  # Ctrl-C (or a signal turned exception): the jobs hear it as in our group
            with contextlib.suppress(ProcessLookupError):
                os.killpg(guard.pid, signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.wait(timeout=30)
            if isinstance(error, KeyboardInterrupt):  # its trainings write their checkpoints: one line, not a trace
                raise runs.Stopped(f"stopped by SIGINT during {' '.join(command[2:4])}: go on with: "
                                   f"{runs.entry_command()}") from None
            raise
    finally:
        guard.stdin.close()  # whatever of the group is left ends with the guard
        guard.wait()
    if returncode == runs.STOPPED_STATUS:  # a signal stopped the stage's jobs at their checkpoints
        raise runs.Stopped(f"{' '.join(command[2:4])} was stopped by a signal, its checkpoints written: go on with: "
                           f"{runs.entry_command()}")
    if returncode != 0:
        raise RuntimeError(f"{' '.join(command[2:4])} failed (exit {returncode}); the command was:\n  "
                           + " ".join(command) + "\nfix what it says and launch the reproduction again: finished "
                                                  "work is kept")


def separate_runs_exist(root: Path, cfg: DictConfig) -> bool:
    """Whether an earlier launch trained separate runs (checkpoints, no population's)."""
    populations = list((root / "train").glob(f"population_obs-*/checkpoints/{POPULATION_NAME}"))
    return not populations and any((run / "checkpoints" / CHECKPOINT_NAME).is_file() for run in training_runs(root, cfg))


def population_layout(cfg: DictConfig) -> tuple[int, list[int]]:
    """(members per population, first seeds): docs/reproduce.md#scales."""
    cap = min(cfg.scale.train.population_size or cfg.seeds, cfg.seeds)
    size = max(d for d in range(1, cap + 1) if cfg.seeds % d == 0)
    return size, list(range(0, cfg.seeds, size))


def population_jobs(cfg: DictConfig) -> list[str]:
    """The population jobs' folder names under ``<root>/train``."""
    size, firsts = population_layout(cfg)
    if size == cfg.seeds:
        return [f"population_obs-{obs}" for obs in variants(cfg)]
    return [f"population_obs-{obs}_seed-{first}" for obs in variants(cfg) for first in firsts]


def uses_populations(root: Path, cfg: DictConfig) -> bool:
    """Whether the seeds train as populations (and no earlier separate runs)."""
    return (bool(cfg.scale.train.population) and population_layout(cfg)[0] > 1 and not cfg.scale.ways
            and not separate_runs_exist(root, cfg))


def train_command(root: Path, cfg: DictConfig) -> list[str]:
    """The training sweep (jobs or populations) into ``<root>/train/obs-<variant>_seed-<seed>``."""
    if uses_populations(root, cfg):
        size, firsts = population_layout(cfg)
        subdir = "population_obs-${obs.variant}" + ("" if size == cfg.seeds else "_seed-${seed}")
        jobs = [f"seed={','.join(map(str, firsts))}", f"train.population={size}",
                f"train.member_dir='{root / 'train'}/obs-{{obs}}_seed-{{seed}}'", f"hydra.sweep.subdir={subdir}"]
    else:
        jobs = [f"seed=range(0,{cfg.seeds})", "hydra.sweep.subdir=obs-${obs.variant}_seed-${seed}"]
    return _training(cfg, [f"+obs={','.join(cfg.observations)}", jobs[0]], root / "train", jobs[1:])


def study_commands(root: Path, cfg: DictConfig) -> list[list[str]]:
    """The learning study's sweeps, one per learner and filter (docs/reproduce.md#the-learning-study)."""
    from inspection.study import filter_in_training, learner_and_way

    sweeps: dict[tuple[str, str], list[str]] = {}  # (learner, filter) -> its ways: PPO's in one sweep per filter
    for way in cfg.scale.ways:
        learner, learn = learner_and_way(way)
        sweeps.setdefault((learner if learner == "ppo" else way, filter_in_training(way)), []).append(learn)
    hold = [] if cfg.scale.filter_dt is None else [f"rta.filter_dt={cfg.scale.filter_dt}"]
    # an off-policy way's own sweep names its folders with the way, PPO's with learn.way
    learner = {name: [] if name == "ppo" else [f"learn.learner={learner_and_way(name)[0]}"] for name, _ in sweeps}
    folder = {name: "${learn.way}" if name == "ppo" else name for name, _ in sweeps}
    return [_training(cfg, [f"+obs={','.join(cfg.observations)}", f"learn={','.join(ways)}", f"rta={rta}",
                            f"seed=range(0,{cfg.seeds})"], root / "train",
                      ["env.costs=true", *(hold if rta == "on" else []), *learner[name],
                       f"hydra.sweep.subdir=obs-${{obs.variant}}_way-{folder[name]}_seed-${{seed}}"])
            for (name, rta), ways in sweeps.items()]


def _training(cfg: DictConfig, head: list[str], sweep_dir: Path, tail: list[str]) -> list[str]:
    """``inspection.train -m <head>`` with the scale's settings into ``sweep_dir``, then ``tail``."""
    train = cfg.scale.train
    return python_module(
        "inspection.train", "-m", *head, f"ppo={train.ppo}", f"env={train.env}",
        f"train.total_steps={train.total_steps}", "train.resume=auto", f"progress={cfg.progress}",
        f"progress_every={cfg.progress_every}", "num_threads=1", f"hydra/launcher={cfg.launcher}",
        f"hydra.sweep.dir={sweep_dir}", *tail,
        *train.overrides, *cfg.train_overrides, *cfg.launcher_overrides,
    )


def stage_train(root: Path, cfg: DictConfig) -> dict:
    if uses_populations(root, cfg):
        checkpoints = (root / "train").glob(f"population_obs-*/checkpoints/{POPULATION_NAME}")
        trained = sorted(path.parents[1].name for path in checkpoints)
        other = [name for name in trained if name not in population_jobs(cfg)]
        if other:
            raise ReproduceError(
                f"{runs.shown(root / 'train')} holds the populations {trained}, and scale.train.population_size="
                f"{cfg.scale.train.population_size} with seeds={cfg.seeds} trains {population_jobs(cfg)}: give the "
                "size they were trained with, or another root")
    for command in study_commands(root, cfg) if cfg.scale.ways else [train_command(root, cfg)] if cfg.observations else []:
        launch(command)
    missing = [str(run) for run in training_runs(root, cfg) if not (run / "checkpoints" / CHECKPOINT_NAME).is_file()]
    if missing:
        raise RuntimeError(f"training ended without a checkpoint in {missing}")
    if not cfg.scale.teams.sizes:
        return {"runs": len(training_runs(root, cfg))}
    todo = []
    for size in cfg.scale.teams.sizes:
        unfinished = [run for run in team_runs(root, cfg, [size]) if not finished(run)]
        for run in unfinished:  # killed before its first checkpoint: nothing to go on from, its events start again
            if not (run / "checkpoints" / CHECKPOINT_NAME).is_file():
                shutil.rmtree(run, ignore_errors=True)
        if unfinished:
            todo.append(size)
        else:
            log.info("team of %d: every seed is trained, skipped", size)
    if todo:  # the finished seeds of these sizes skip themselves (train.resume=auto)
        launch(team_command(root, cfg, todo))
    missing = [str(run) for run in team_runs(root, cfg) if not finished(run)]
    if missing:
        raise RuntimeError(f"training ended without a finished checkpoint in {missing}")
    return {"runs": len(training_runs(root, cfg)), "team_runs": len(team_runs(root, cfg))}


def team_command(root: Path, cfg: DictConfig, sizes) -> list[str]:
    """``team=<M>`` over ``sizes`` × seeds into ``<root>/teams``."""
    return _training(cfg, [f"+obs={cfg.scale.teams.obs}", f"team={','.join(map(str, sizes))}", f"seed=range(0,{cfg.seeds})"],
                     root / "teams", ["hydra.sweep.subdir=team-${team.num_deputies}_seed-${seed}"])


def stage_evaluate(root: Path, cfg: DictConfig) -> dict:
    from inspection.evaluate import EvaluationSettings, evaluate_runs
    from inspection.export import ship_selected

    evaluation = cfg.scale.evaluate
    # the paper's env for every run, whatever it trained with: its env keywords and no lab noise
    env = {**runs.composed_group("env", "paper"), **({"costs": True} if cfg.scale.ways else {})}  # the study counts violations
    settings = EvaluationSettings(
        episodes=evaluation.episodes, seed=EVALUATION_SEED, rta=("off", "on"), env=env, rta_spec=_filter_spec(cfg),
        transforms={"lab_noise": runs.composed_group("lab_noise", "off")}, max_steps=evaluation.max_steps, export=evaluation.export,
        progress=cfg.progress, progress_every=cfg.progress_every, ship=root / "policies",
        figures=not cfg.scale.ways)  # the study's runs: its own figure, not one per run and filter
    outcome = {}
    if cfg.observations:
        result = evaluate_runs(root / "train", settings)
        if cfg.install_policies:
            ship_selected(result["selected"], POLICIES_DIR, overwrite=True)
        outcome["selected"] = {k: Path(v["run"]).name for k, v in result["selected"].items()}
    if cfg.scale.teams.sizes:  # in the same env, the team filter off and in each mode of rta_settings
        teams = dataclasses.replace(settings, rta=tuple(cfg.scale.teams.rta_settings), transforms={}, export=False,
                                    ship=None, rta_spec=_filter_spec(cfg, team=True))
        outcome["team_table"] = str(evaluate_runs(root / "teams", teams)["team_folder"] / "team_table.md")
    return outcome


def _filter_spec(cfg: DictConfig, team: bool = False) -> dict:
    """The evaluation's RTA-on filter spec."""
    from inspection.evaluate import SAFETY_FILTER

    hold = cfg.scale.filter_dt is not None and not team
    return {**SAFETY_FILTER, **({"filter_dt": float(cfg.scale.filter_dt)} if hold else {})}


def evaluated(root: Path, cfg: DictConfig) -> bool:
    """Whether the shipped NNCs and team table are there."""
    return ((not cfg.observations or (root / "policies" / "selected.yaml").is_file())
            and (not cfg.scale.teams.sizes or (root / "teams" / "team_evaluation" / "team_table.md").is_file()))


def lab_command(root: Path, cfg: DictConfig, experiments) -> list[str]:
    return python_module(
        "inspection.lab", "-m", f"+experiment={','.join(str(e) for e in experiments)}", "loop=paper",
        f"selected={root / 'policies' / 'selected.yaml'}", f"duration={float(cfg.scale.lab.duration)}",
        f"progress={cfg.progress}", f"progress_every={cfg.progress_every}", f"hydra/launcher={cfg.launcher}",
        f"hydra.sweep.dir={root / 'lab'}",
        "hydra.sweep.subdir=experiment-${experiment.id}", *cfg.launcher_overrides,
    )


def stage_lab(root: Path, cfg: DictConfig, redo: bool) -> dict:
    """Fly the experiments (``redo`` false: only those without a ``summary.json``)."""
    todo = [e for e in EXPERIMENTS if redo or not (root / "lab" / f"experiment-{e}" / "summary.json").is_file()]
    if todo:
        launch(lab_command(root, cfg, todo))
    return {"experiments": list(EXPERIMENTS), "ran": todo}


def stage_inputs(root: Path, cfg: DictConfig, stage: str) -> dict:
    """A stage's stamp ``inputs``: a relaunch with the same goes on from it."""
    teams = cfg.scale.teams.sizes  # none: the single deputy's inputs alone (the stamps of a scale without teams hold)
    if stage == "train":
        return {"command": [c[3:] for c in study_commands(root, cfg)] if cfg.scale.ways else train_command(root, cfg)[3:],
                **({"teams": team_command(root, cfg, teams)[3:]} if teams else {})}
    if stage == "evaluate":
        inputs = {"checkpoints": _digests(training_runs(root, cfg)),
                  **OmegaConf.to_container(cfg.scale.evaluate, resolve=True), "seed": EVALUATION_SEED,
                  "install_policies": cfg.install_policies,
                  # what stage_evaluate evaluates in: a stamp without them (each run in its own lab noise) is redone
                  "env": "paper", "lab_noise": "off", **({"costs": True} if cfg.scale.ways else {}),
                  **({} if cfg.scale.filter_dt is None else {"filter_dt": float(cfg.scale.filter_dt)})}
        if teams:
            inputs.update(team_checkpoints=_digests(team_runs(root, cfg)), rta_settings=list(cfg.scale.teams.rta_settings))
        return inputs
    if stage == "lab":
        return {"selected": _digest(root / "policies" / "selected.yaml"), "duration": float(cfg.scale.lab.duration)}
    return {}


def reproduce(cfg: DictConfig) -> Path:
    """Run the configured stages; returns the report's path (the root without a report)."""
    cfg = validate(cfg)
    root = Path(cfg.root).resolve()
    # the lab flies the paper task's shipped NNCs (obs none, all) in its translational experiments: none without them,
    # nor for the learning study
    lab = bool(cfg.observations) and task_of(cfg) == "inspection" and not cfg.scale.ways
    if "lab" in cfg.stages and cfg.observations and not lab:
        log.info("lab skipped: it flies the paper task's NNCs, and this scale trains task %s or ways (docs/reproduce.md)",
                 task_of(cfg))
    stages = [s for s in STAGES if s in cfg.stages and (s != "lab" or lab)]
    teams = f" and teams of {list(cfg.scale.teams.sizes)} (obs {cfg.scale.teams.obs})" if cfg.scale.teams.sizes else ""
    log.info("reproduction %s into %s: %s; %d seeds × %s%s, %s preset in env %s, %d steps each", cfg.scale.name,
             runs.shown(root), " → ".join(stages), cfg.seeds,
             "/".join(cfg.observations) + (f" × ways {'/'.join(cfg.scale.ways)}" if cfg.scale.ways else "") or "no single deputy", teams,
             cfg.scale.train.ppo, cfg.scale.train.env, cfg.scale.train.total_steps)
    for number, stage in enumerate(stages, 1):
        previous = read_stamp(root, stage)
        log.info("[%d/%d] %s", number, len(stages), stage)
        inputs = stage_inputs(root, cfg, stage)
        if stage == "evaluate" and previous is not None and previous.get("inputs") == inputs and evaluated(root, cfg):
            log.info("evaluation is up to date with the checkpoints (%s): kept", runs.shown(_stamp_path(root, stage)))
            continue
        if stage == "lab" and inputs["selected"] == "missing":
            raise ReproduceError(f"the lab needs the shipped NNCs {runs.shown(root / 'policies' / 'selected.yaml')}: "
                                 "run the evaluate stage first")
        clock = StageClock(root, stage, inputs, previous)
        try:
            if stage == "train":
                outcome = stage_train(root, cfg)
            elif stage == "evaluate":
                outcome = stage_evaluate(root, cfg)
            elif stage == "lab":
                outcome = stage_lab(root, cfg, redo=previous is None or previous.get("inputs") != inputs)
            else:
                from inspection import study
                from inspection.report import write_report

                outcome = {"report": str(write_report(root, OmegaConf.to_container(cfg, resolve=True),
                                                      cfg.scale.report.bootstrap_reps, study))}
        except BaseException:
            clock.stop()  # the time so far stays for the relaunch
            raise
        wall_s, total = clock.finish()
        write_stamp(root, stage, inputs, outcome, wall_s, total)
        log.info("%s done in %.0f s (%.0f s over its launches)", stage, wall_s, total)
    report = root / "report.md"
    if "report" in stages:
        print(f"wrote {runs.shown(report)}")
        return report
    return root


schema.register()
runs.register_resolvers()


@hydra.main(version_base="1.3", config_path="conf", config_name="reproduce")
@runs.one_line_errors
def main(cfg: DictConfig) -> str:
    with contextlib.ExitStack() as hold:
        with runs.discarded_on_failure():  # a refused launch leaves no record of itself
            cfg = validate(cfg)
            hold.enter_context(runs.lock_run(Path(cfg.root)))  # one reproduction per folder
        return str(reproduce(cfg))


if __name__ == "__main__":
    runs.cli(main)
