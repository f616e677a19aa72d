"""The training loop of one run: config checks, resume rules, collection and update, TensorBoard, checkpoints.

A :class:`Recipe` is what differs between one deputy and a team. Why: docs/training.md#what-a-run-writes,
docs/training.md#stopping-and-going-on.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from torch.utils.tensorboard import SummaryWriter

from inspection import runs, schema
from inspection.checkpoint import CHECKPOINT_NAME, Checkpoint, load_checkpoint, save_checkpoint
from inspection.collect import rollouts
from inspection.factory import Composition
from inspection.networks import HIDDEN, DeterministicPolicy, policy_network, stochastic_actor, value_network, value_operator
from inspection.ppo import Learner, group_key, make_learner, ppo_update, update_kl_coeff, explained_variance
from inspection.progress import Progress
from inspection.rollout import episode_metrics, run_episodes, summarize
from inspection.schema import ConfigError
from inspection.task import AdaptiveDeltaVScale
from inspection.tensorboard import EVAL_TAGS, TRAIN_EVAL_PREFIX, write_episode_series, write_hparams

log = logging.getLogger(__name__)

# What a resumed run may change; everything else comes from its checkpoint.
RESUME_OVERRIDABLE = (
    "train.resume", "train.total_steps", "train.stop_after_iterations", "train.checkpoint_every",
    "train.keep_checkpoints", "train.eval_episodes", "progress", "progress_every", "num_threads", "device",
)
AUTO_RESUME = "auto"  # train.resume=auto: go on in this job's own folder when it holds a checkpoint
# ------------------------------------------------------------------ config
def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda when available, else cpu; ``cuda[:N]`` must be available."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as error:
        raise ConfigError(f"device must be auto, cpu, cuda or cuda:N, got {name!r}") from error
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={name!r} but CUDA is not available here; use device=cpu or device=auto")
    _require(device.type in ("cpu", "cuda"), f"device must be auto, cpu, cuda or cuda:N, got {name!r}")
    return device


def validate(cfg: DictConfig) -> DictConfig:
    """The checked config (plain strings); raises :class:`ConfigError` naming the offending value."""
    if cfg.get("obs") is None:
        raise ConfigError(
            "choose the observation variant: add +obs=all (all sensors, 11 inputs) or +obs=none (no sensors, 6 inputs)"
        )
    cfg = schema.checked(cfg, schema.TrainConfig)
    resolve_device(cfg.device)
    if "transforms" in cfg:
        _require(OmegaConf.is_dict(cfg.transforms),
                 f"transforms must map slot names to transform configs, got {cfg.transforms!r}")
        for slot, spec in OmegaConf.to_container(cfg.transforms, resolve=True).items():
            _require(spec is None or (isinstance(spec, dict) and "_target_" in spec),
                     f"transforms.{slot} needs _target_ (or is null), got {spec!r}")
    return cfg


def resumed_config(cfg: DictConfig, checkpoint: dict, overrides: list[str]) -> DictConfig:
    """The checkpoint's config with the few command-line overrides a resumed run may change."""
    allowed = set(RESUME_OVERRIDABLE)
    given = []
    for override in overrides:
        key = override.split("=", 1)[0].lstrip("+~")
        if key not in allowed:
            raise ConfigError(
                f"train.resume continues a run with the config of its checkpoint; only {sorted(allowed)} may be "
                f"given, got {override!r}"
            )
        given.append(key)
    # keys newer than the checkpoint keep this command's defaults; the checkpoint wins everywhere else
    resumed = OmegaConf.merge(OmegaConf.to_container(cfg, resolve=True), checkpoint["config"])
    for key in given:
        OmegaConf.update(resumed, key, OmegaConf.select(cfg, key), merge=False)
    OmegaConf.set_struct(resumed, True)
    return resumed


def _flat(config, prefix: str = "") -> dict:
    if not isinstance(config, dict):
        return {prefix[:-1]: config}
    return {k: v for key, value in config.items() for k, v in _flat(value, f"{prefix}{key}.").items()}


def config_differences(cfg: DictConfig, checkpoint: dict) -> list[str]:
    """``"key: old in the checkpoint, new now"`` per key both hold and disagree on, :data:`RESUME_OVERRIDABLE` aside."""
    ours = _flat(OmegaConf.to_container(cfg, resolve=True))
    theirs = _flat(checkpoint["config"])
    return [f"{key}: {theirs[key]!r} in the checkpoint, {ours[key]!r} now" for key in sorted(ours.keys() & theirs.keys())
            if key not in RESUME_OVERRIDABLE and ours[key] != theirs[key]]


def auto_resume(cfg: DictConfig, run_dir: Path, load=load_checkpoint, name: str = CHECKPOINT_NAME) -> dict | None:
    """``train.resume=auto``: the checkpoint ``run_dir/checkpoints/<name>``, or ``None`` (a new run); raises
    :class:`ConfigError` where its config differs."""
    path = run_dir / "checkpoints" / name
    if not path.is_file():
        return None
    checkpoint = load(path)
    differences = config_differences(cfg, checkpoint)
    _require(not differences, f"train.resume=auto: {runs.shown(run_dir)!r} holds a run with another config "
                              f"({'; '.join(differences)}); give this job another folder or remove that one")
    return checkpoint


def rounded_budget(total_steps: int, batch_size: int) -> int:
    """The steps a budget of ``total_steps`` collects: whole batches of ``batch_size``, rounded up."""
    return math.ceil(total_steps / batch_size) * batch_size


def check_resume(cfg: DictConfig, checkpoint: dict) -> None:
    """Raises :class:`ConfigError` where the budget, rounded up to whole batches, is below the collected steps."""
    collected = checkpoint["collected_steps"]
    budget = rounded_budget(cfg.train.total_steps, cfg.ppo.batch_size)
    rounded = "" if budget == cfg.train.total_steps else f" ({budget} in whole batches of {cfg.ppo.batch_size})"
    _require(budget >= collected,
             f"train.total_steps={cfg.train.total_steps}{rounded} is below the {collected} steps "
             f"{runs.shown(Path(checkpoint['path']).parent.parent)!r} has already collected; give train.total_steps "
             f">= {collected} to resume it")


# ------------------------------------------------------------------ helpers
def finished_episodes(data) -> dict[str, torch.Tensor]:
    """:func:`inspection.rollout.episode_metrics` of the episodes ended in a batch [B, T] (a team's too)."""
    done = data["next", "done"].squeeze(-1)
    return episode_metrics(data["next"][done])


def rng_state(env) -> dict:
    state = {"torch": torch.get_rng_state(), "env": env.base_env.rng.get_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(env, state: dict) -> None:
    torch.set_rng_state(state["torch"])
    env.base_env.rng.set_state(state["env"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def log_iteration(writer: SummaryWriter, step: int, episodes: dict, means: dict, kl_coeff: float, flat,
                  learning_rate: float, steps: int, collect_s: float, update_s: float, group: str | None = None) -> None:
    """One iteration's scalars at env step ``step`` (times in s; ``group`` as in :func:`ppo_update`)."""
    if episodes["reward"].numel():
        for key, value in episodes.items():
            writer.add_scalar(f"episode/{key}", value.mean().item(), step)
        writer.add_scalar("episode/count", episodes["reward"].numel(), step)
    value = lambda name: flat[group_key(group, name)]  # noqa: E731
    scalars = {
        "loss/objective": means["objective"], "loss/critic": means["critic"], "loss/kl_penalty": kl_coeff * means["kl"],
        "loss/entropy": means.get("entropy_loss", 0.0), "loss/total": means["total"], "train/kl": means["kl"],
        "train/kl_coeff": kl_coeff, "train/clip_fraction": means["clip_fraction"],
        "train/explained_variance": explained_variance(value("value_target"), value("state_value")),
        **({"train/value_clip_fraction": means["value_clip_fraction"]} if "value_clip_fraction" in means else {}),
        **({"loss/alias": means["alias"]} if "alias" in means else {}),  # learn=layer's ||mu - proj(mu)||^2
        "train/learning_rate": learning_rate, "train/action_std": value("scale").mean().item(),
        "train/entropy": means["entropy"], "train/grad_norm": means["grad_norm"],
        "perf/env_steps_per_s": steps / collect_s, "perf/steps_per_s": steps / (collect_s + update_s),
        "perf/collect_s": collect_s, "perf/update_s": update_s}
    for tag, scalar in scalars.items():
        writer.add_scalar(tag, scalar, step)


def final_evaluation(policy, env, run: Run, writer: SummaryWriter, label: str, keys=EVAL_TAGS) -> dict:
    """One deterministic episode of ``policy`` per sub-env, as ``train_eval/`` series of ``keys``; their summary."""
    steps = env.base_env.max_steps
    progress = Progress(steps, f"{label}, deterministic eval", setting=run.cfg.progress, every=run.cfg.progress_every,
                        logger=log)
    metrics = run_episodes(policy, env, 0, progress.update)[0]
    progress.update(steps - progress.done)  # the steps left after every episode ended
    progress.close()
    write_episode_series(writer, TRAIN_EVAL_PREFIX, metrics, keys)
    return summarize(metrics)


# -------------------------------------------------------------------- build
@dataclass
class Run:
    """One run's fixed facts; ``config`` is ``cfg`` as a plain dict, the budget is in whole iterations."""
    cfg: DictConfig
    config: dict
    choices: dict
    run_dir: Path
    device: torch.device
    num_iterations: int
    total_steps: int


def start(cfg: DictConfig, run_dir: Path, choices: dict | None) -> Run:
    """The :class:`Run`; sets torch's threads and denormal flushing."""
    num_iterations = rounded_budget(cfg.train.total_steps, cfg.ppo.batch_size) // cfg.ppo.batch_size
    config = OmegaConf.to_container(cfg, resolve=True)
    torch.set_num_threads(cfg.num_threads)
    # Saturated tanh units give float32 denormal gradients, 10-100x slower on CPU; flushing them to zero keeps
    # resumed runs bit for bit (benchmarks/train_denormals.py).
    torch.set_flush_denormal(True)
    return Run(cfg, config, dict(choices or {}), run_dir, resolve_device(cfg.device), num_iterations,
               num_iterations * cfg.ppo.batch_size)


# -------------------------------------------------------------------- one deputy or a team
class Recipe(Protocol):
    """What the loop asks of one deputy (:class:`OneDeputy`) or a team (``inspection.team.train.Team``)."""

    cfg: DictConfig
    group: str | None  # the agent group holding the batch's values and the policy's scale (None: top-level keys)
    exclude_dims: tuple  # the advantage's dims standardized apart (a team's deputies: (-2,))
    label: str  # the progress line's name of the run
    settings: str  # the start line's: obs, seed, preset, filter, ...

    def make_env(self, num_envs: int, device: torch.device, seed: int):
        """The run's training env (a ``TransformedEnv``) of ``num_envs`` envs or teams."""

    def networks(self, device: torch.device) -> tuple[torch.nn.Module, torch.nn.Module]:
        """Fresh policy and critic, drawn from torch's generator in this order."""

    def learner(self, env, actor_net: torch.nn.Module, value_net: torch.nn.Module) -> Learner:
        """The :class:`Learner` of ``env`` and the networks."""

    def episodes(self, data) -> tuple[dict, dict]:
        """A batch's ended episodes' metrics (``episode/<key>``) and further scalars by tag."""

    def checkpoint_fields(self, env) -> dict:
        """The :class:`inspection.checkpoint.Checkpoint` fields beside the training state."""

    def hparams(self, writer: SummaryWriter, cfg: DictConfig, choices: dict, device: torch.device) -> None:
        """The run's row in TensorBoard's HPARAMS tab."""

    def evaluate(self, actor_net: torch.nn.Module, run: Run, writer: SummaryWriter) -> tuple[dict, str]:
        """``train.eval_episodes`` deterministic episodes from ``train.eval_seed``: their summary, the closing words."""


def build(recipe: Recipe, device: torch.device, seed: int) -> Learner:
    """The recipe's env (``ppo.num_envs``) and fresh networks, drawn after ``torch.manual_seed(seed)`` in the order
    env, policy, critic."""
    torch.manual_seed(seed)
    env = recipe.make_env(recipe.cfg.ppo.num_envs, device, seed)
    return recipe.learner(env, *recipe.networks(device))


class OneDeputy:
    """One deputy's run: its composition's env, the MLP policy and critic."""

    group, exclude_dims = None, ()

    def __init__(self, cfg: DictConfig, choices: dict):
        self.cfg, obs = cfg, cfg.obs.variant
        self.composition = Composition(obs, cfg.obs.sun_angle_obs, schema.env_keywords(cfg),
                                       OmegaConf.to_container(cfg.transforms, resolve=True))
        self.label = f"train obs={obs} seed={cfg.seed}"
        self.settings = (f"obs={obs} seed={cfg.seed} ppo={choices.get('ppo', '?')} "
                         f"rta={'on' if self.composition.enabled('rta') else 'off'}")

    def make_env(self, num_envs: int, device: torch.device, seed: int):
        return self.composition.build(num_envs, device=device, seed=seed)

    def networks(self, device: torch.device) -> tuple[torch.nn.Module, torch.nn.Module]:
        obs = self.cfg.obs.variant
        return policy_network(obs, init_log_std=self.cfg.ppo.init_log_std).to(device), value_network(obs).to(device)

    def learner(self, env, actor_net: torch.nn.Module, value_net: torch.nn.Module) -> Learner:
        return make_learner(env, actor_net, value_net, stochastic_actor(actor_net, env.action_spec),
                            value_operator(value_net), self.cfg.ppo, learn=self.cfg.learn)

    def episodes(self, data) -> tuple[dict, dict]:
        """Metrics of a batch's ended episodes, each [n_ended]; with costs on, its steps with a violated row."""
        cost = data["next"].get("cost_total", None)
        return finished_episodes(data), {} if cost is None else {"train/violating_steps": (cost > 0).sum().item()}

    def checkpoint_fields(self, env) -> dict:
        composition = self.composition
        return {"obs": composition.obs, "sun_angle_obs": composition.sun_angle_obs, "hidden": list(HIDDEN),
                "composition": composition.to_dict()}

    hparams = staticmethod(write_hparams)

    def evaluate(self, actor_net: torch.nn.Module, run: Run, writer: SummaryWriter) -> tuple[dict, str]:
        episodes = run.cfg.train.eval_episodes
        env = self.make_env(episodes, run.device, run.cfg.train.eval_seed)
        result = final_evaluation(DeterministicPolicy(actor_net, self.composition), env, run, writer, self.label)
        return result, (f"deterministic eval over {episodes} episodes: reward {result['reward']:.2f} ± "
                        f"{result['reward_std']:.2f}, n_p {result['num_inspected']:.1f} ± "
                        f"{result['num_inspected_std']:.1f}, ΔV {result['delta_v']:.1f} ± {result['delta_v_std']:.1f} "
                        f"m/s, success {100 * result['success']:.0f} %")


# -------------------------------------------------------------------- checkpoints
def restore(learner: Learner, checkpoint: dict) -> None:
    """Go on from ``checkpoint``: weights, Adam, counters, RNG and the env's state."""
    learner.actor_net.load_state_dict(checkpoint["state_dict"])
    learner.value_net.load_state_dict(checkpoint["value"])
    learner.optimizer.load_state_dict(checkpoint["optimizer"])
    learner.kl_coeff, learner.collected, learner.iteration = (
        checkpoint["kl_coeff"], checkpoint["collected_steps"], checkpoint["iteration"])
    set_rng_state(learner.env, checkpoint["rng"])
    learner.curriculum.load_state_dict(checkpoint["env_state"])  # the Δv curriculum, mid-period
    learner.restore_state(checkpoint)  # lagrangian: the cost critic, λ and its Adam; sac: the replay buffer


def training_state(learner: Learner, run: Run, finished: bool) -> dict:
    """The checkpoint fields that :func:`restore` reads, and the run's."""
    env = learner.env
    return {"state_dict": learner.actor_net.state_dict(), "value": learner.value_net.state_dict(),
            "config": run.config, "choices": run.choices, "collected_steps": learner.collected,
            "iteration": learner.iteration, "total_steps": run.total_steps, "finished": finished,
            "optimizer": learner.optimizer.state_dict(), "kl_coeff": learner.kl_coeff, "rng": rng_state(env),
            "env_state": learner.curriculum.state_dict(), "lagrangian": learner.lagrangian_state()}


def save_state(run: Run, state: dict, collected: int) -> None:
    """``<run>/checkpoints/last.pt`` and, with ``train.keep_checkpoints``, ``step_<collected>.pt`` (atomic)."""
    save_checkpoint(run.run_dir / "checkpoints" / CHECKPOINT_NAME, state)
    if run.cfg.train.keep_checkpoints:
        save_checkpoint(run.run_dir / "checkpoints" / f"step_{collected:09d}.pt", state)


def write_checkpoint(learner: Learner, run: Run, recipe: Recipe, finished: bool) -> None:
    """Save the run's :class:`inspection.checkpoint.Checkpoint`: the recipe's fields and the training state."""
    state = Checkpoint(**recipe.checkpoint_fields(learner.env), **training_state(learner, run, finished)).to_dict()
    save_state(run, state, learner.collected)


# -------------------------------------------------------------------- collect / update / log
EVENTS_GLOB = "events.out.tfevents.*"


def open_writer(run: Run, collected: int, resumed: bool, hparams=write_hparams) -> SummaryWriter:
    """The run folder's TensorBoard writer; a new run's first removes an earlier start's event files, then writes
    its ``hparams`` row and the config."""
    if not resumed:
        stale = sorted(run.run_dir.glob(EVENTS_GLOB))
        for path in stale:
            path.unlink()
        if stale:
            log.info("removed %d TensorBoard event file(s) of an earlier start in %s that left no checkpoint",
                     len(stale), runs.shown(run.run_dir))
    # on resume, hide what the killed process logged after its last checkpoint
    writer = SummaryWriter(str(run.run_dir), purge_step=collected + 1 if resumed else None)
    if not resumed:
        hparams(writer, run.cfg, run.choices, run.device)
        writer.add_text("config", f"```\n{OmegaConf.to_yaml(run.cfg)}\n```")
    return writer


def progress_fields(episodes: dict, shown: dict) -> dict:
    """An iteration's progress fields: its ended episodes' means, ``shown`` (PPO: the KL) to 4 decimals; or none."""
    return {} if not episodes["reward"].numel() else {
        "reward": round(episodes["reward"].mean().item(), 2), "n_p": round(episodes["num_inspected"].mean().item(), 1),
        "ΔV": round(episodes["delta_v"].mean().item(), 1), **{key: round(v, 4) for key, v in shown.items()}}


def iteration(learner: Learner, run: Run, recipe: Recipe, writer: SummaryWriter, progress: Progress, data,
              collect_s: float) -> dict:
    """GAE, :func:`ppo_update`, logging and the KL step on a batch ``data`` [num_envs, T] (a team's [num_envs, T, M])
    collected in ``collect_s`` s; returns the means."""
    tick = time.perf_counter()
    episodes, scalars = recipe.episodes(data)
    with torch.no_grad():  # advantages with the critic that collected the batch
        learner.advantages(data)
    flat = data.reshape(-1)
    means = ppo_update(flat, learner, run.cfg.ppo, group=recipe.group)
    log_iteration(writer, learner.collected, episodes, means, learner.kl_coeff, flat,
                  learner.optimizer.param_groups[0]["lr"], data.numel(),
                  collect_s, time.perf_counter() - tick, group=recipe.group)
    for tag, value in {**scalars, **learner.scalars(means)}.items():
        writer.add_scalar(tag, value, learner.collected)
    learner.kl_coeff = update_kl_coeff(learner.kl_coeff, means["kl"], run.cfg.ppo.kl_target)
    progress.update(data.numel(), **progress_fields(episodes, {"kl": means["kl"]}))
    return means


def curriculum_step(env, curriculum: AdaptiveDeltaVScale):
    """The ``after_step`` of :func:`inspection.collect.rollouts` that adapts ``curriculum`` and sets the base env's
    ``delta_v_scale``; None where the Δv term is a constant."""
    base = env.base_env
    if base.reward_terms.delta_v is not None:
        return None
    B = base.batch_size[0]
    base.delta_v_scale = curriculum.per_env(B)

    def after_step(out) -> None:
        curriculum.update(out["next", "done"], out["next", "num_inspected"], B)
        base.delta_v_scale = curriculum.per_env(B)

    return after_step


def stop_at_safe_point(iteration: int, collected: int, total_steps: int, save, progress: Progress) -> None:
    """On a stop signal (between iterations): ``save(finished=False)``, then raises :class:`inspection.runs.Stopped`."""
    name = runs.stop_signal()
    if name is None:
        return
    save(finished=False)
    progress.close()
    raise runs.Stopped(f"stopped by {name} after iteration {iteration} ({collected} of {total_steps} steps), "
                       "checkpoint written")


def collect_and_update(learner, run: Run, progress: Progress, step, save, members: int = 1) -> tuple[bool, dict | None]:
    """``step(data, collect_s)`` per batch (``ppo.batch_size`` steps per member) until the budget or
    ``train.stop_after_iterations``, saving as configured; returns (stopped early, the first iteration's means)."""
    train_cfg, batch_size = run.cfg.train, run.cfg.ppo.batch_size
    start_iteration, remaining = learner.iteration, run.num_iterations - learner.iteration
    first_iteration = None
    batches = rollouts(learner.env, learner.sampling, members * batch_size, remaining * members * batch_size,
                       curriculum_step(learner.env, learner.curriculum))
    tick = time.perf_counter()
    for data in batches:
        collect_s = time.perf_counter() - tick
        learner.iteration += 1
        learner.collected += batch_size
        means = step(data, collect_s)
        if first_iteration is None:
            first_iteration = {"iteration": learner.iteration, **means}
        if learner.iteration < run.num_iterations:  # the last iteration's save is the caller's
            if learner.iteration % train_cfg.checkpoint_every == 0:
                save(finished=False)
            stop_at_safe_point(learner.iteration, learner.collected, run.total_steps, save, progress)
            if train_cfg.stop_after_iterations is not None \
                    and learner.iteration - start_iteration >= train_cfg.stop_after_iterations:
                log.info("stopped after iteration %d (train.stop_after_iterations=%d) at %d of %d steps; continue "
                         "with: python -m inspection.train train.resume=%s", learner.iteration,
                         train_cfg.stop_after_iterations, learner.collected, run.total_steps, runs.shown(run.run_dir))
                return True, first_iteration
        tick = time.perf_counter()
    return False, first_iteration


# -------------------------------------------------------------------- train
def train(cfg: DictConfig, run_dir: Path, checkpoint: dict | None = None, choices: dict | None = None,
          kind: type = OneDeputy) -> dict:
    """Train a run of ``kind`` (a :class:`Recipe`) with a validated config into ``run_dir``; returns a summary."""
    started = time.perf_counter()
    run = start(cfg, run_dir, choices)
    recipe = kind(cfg, run.choices)
    learner = build(recipe, run.device, cfg.seed)
    if checkpoint is not None:
        restore(learner, checkpoint)
        log.info("resuming %s at iteration %d, %d of %d steps", runs.shown(run_dir), learner.iteration,
                 learner.collected, run.total_steps)
    start_collected = learner.collected
    stopped_before_training()

    writer = open_writer(run, learner.collected, resumed=checkpoint is not None, hparams=recipe.hparams)
    progress = Progress(run.total_steps, recipe.label, setting=cfg.progress, every=cfg.progress_every,
                        initial=learner.collected, logger=log)
    log.info("run %s: %s, %d iterations of %d steps on %s, threads=%d", runs.shown(run_dir), recipe.settings,
             run.num_iterations, cfg.ppo.batch_size, run.device, torch.get_num_threads())

    save = functools.partial(write_checkpoint, learner, run, recipe)
    step = functools.partial(getattr(recipe, "update", iteration), learner, run, recipe, writer, progress)  # sac's own
    stopped, first_iteration = collect_and_update(learner, run, progress, step, save)
    progress.close()
    summary = {"run_dir": str(run_dir), "collected_steps": learner.collected, "total_steps": run.total_steps,
               "iteration": learner.iteration, "wall_time_s": time.perf_counter() - started,
               "first_iteration": first_iteration, "stopped": stopped, "eval": None}
    if stopped:
        writer.close()
        return summary
    save(finished=True)
    return finish(learner, run, recipe, writer, summary, learner.collected - start_collected)


def stopped_before_training() -> None:
    """A stop signal during the set-up of a run or population: :class:`inspection.runs.Stopped`, nothing written."""
    name = runs.stop_signal()
    if name is not None:
        raise runs.Stopped(f"stopped by {name} before training began, nothing new written")


def finish(learner: Learner, run: Run, recipe: Recipe, writer: SummaryWriter, summary: dict, steps_here: int) -> dict:
    """End a run that collected its budget: the recipe's evaluation into ``summary`` (returned)."""
    cfg, wall_s = run.cfg, summary["wall_time_s"]
    message = (f"done: {learner.collected} steps, {learner.iteration} iterations; {steps_here} steps in {wall_s:.1f} s "
               f"here ({steps_here / wall_s:.0f} steps/s)")
    if cfg.train.eval_episodes > 0:
        summary["eval"], words = recipe.evaluate(learner.actor_net, run, writer)
        message += f"; {words}"
    writer.close()
    log.info(message)
    log.info("evaluate with: python -m inspection.evaluate run=%s", runs.shown(run.run_dir))
    print(f"wrote {runs.shown(run.run_dir)} (checkpoints/last.pt, TensorBoard events)")
    return summary


def launch(cfg: DictConfig, run, check=validate, load=load_checkpoint, name: str = CHECKPOINT_NAME) -> dict:
    """Inside a Hydra job: ``run(cfg, run_dir, checkpoint, choices)``, locked, checked, recorded. A refused or failed
    launch leaves the folder as it was; a stop raises :class:`inspection.runs.Stopped` with :func:`go_on`'s line.
    Why: docs/training.md#one-writer-and-what-a-launch-leaves."""
    hydra_cfg = HydraConfig.get()
    output_dir, log_name = Path(hydra_cfg.runtime.output_dir), f"{hydra_cfg.job.name}.log"
    task_cfg = cfg
    with contextlib.ExitStack() as hold:
        hold.enter_context(runs.handling_stops())
        hold.enter_context(runs.lock_run(output_dir))  # first: the folder may be a live run's
        before, record, run_dir = runs.own_files(output_dir, log_name), None, output_dir
        try:
            choices = {key: value for key, value in hydra_cfg.runtime.choices.items() if not key.startswith("hydra")}
            checkpoint = None
            if cfg.train.resume == AUTO_RESUME:
                cfg = check(cfg)
                checkpoint = auto_resume(cfg, run_dir, load, name)
                if checkpoint is not None:
                    overridable = [o for o in hydra_cfg.overrides.task if o.split("=", 1)[0].lstrip("+~") in RESUME_OVERRIDABLE]
                    cfg = resumed_config(cfg, checkpoint, overridable)
            elif cfg.train.resume is not None:
                checkpoint = load(cfg.train.resume)
                cfg = resumed_config(cfg, checkpoint, list(hydra_cfg.overrides.task))
                run_dir = Path(checkpoint["path"]).resolve().parent.parent
                choices = checkpoint["choices"]
            cfg = check(cfg)
            if run_dir.resolve() != output_dir.resolve():
                hold.enter_context(runs.lock_run(run_dir))
            if checkpoint is None:
                if (run_dir / "checkpoints" / name).exists():
                    raise ConfigError(f"{runs.shown(run_dir)!r} holds a run (checkpoints/{name}): go on with it with "
                                      f"train.resume={runs.shown(run_dir)}, or give this run another folder")
            else:
                checkpoint = load(checkpoint["path"])  # as the last writer left it
                if cfg.train.resume == AUTO_RESUME and checkpoint["finished"] \
                        and checkpoint["collected_steps"] >= cfg.train.total_steps:
                    log.info("%s is finished (%d steps): skipped", runs.shown(run_dir), checkpoint["collected_steps"])
                    return {"run_dir": str(run_dir), "collected_steps": checkpoint["collected_steps"], "skipped": True}
                check_resume(cfg, checkpoint)
            record = ".hydra" if checkpoint is None else runs.record_subdir(run_dir)
            runs.record_launch(output_dir, record, task_cfg)
            if checkpoint is not None:
                runs.remove_orphaned_temporaries(run_dir / "checkpoints")
            runs.check_writable(run_dir / "checkpoints")
            try:
                return run(cfg, run_dir, checkpoint, choices)
            except runs.Stopped as stop:
                raise runs.Stopped(f"{stop.line}: {go_on(cfg, run_dir, name)}", stop.status) from None
            except runs.CannotWrite as error:
                kept = "its last checkpoint is intact; " if (run_dir / "checkpoints" / name).is_file() else ""
                raise runs.Stopped(f"error: {error}; {kept}{go_on(cfg, run_dir, name, 'once it can be written')}",
                                   runs.WRITE_FAILED_STATUS) from None
        except BaseException:
            runs.discard_failed_start(output_dir, record, log_name, before)
            raise


def go_on(cfg: DictConfig, run_dir: Path, name: str = CHECKPOINT_NAME, when: str = "") -> str:
    """The command that goes on: ``train.resume=<run>``, or this launch's own (``train.resume=auto``, no checkpoint)."""
    checkpoint = run_dir / "checkpoints" / name
    when = f" {when}" if when else ""
    if cfg.train.resume == AUTO_RESUME or not checkpoint.is_file():
        return f"{'start again' if not checkpoint.is_file() else 'go on'}{when} with: {runs.entry_command()}"
    return f"go on{when} with: {runs.entry_command(f'train.resume={runs.shown(run_dir)}')}"
