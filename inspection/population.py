"""Populations: K members of ``inspection.train`` trained in one process (``train.population=K``).

Members are :class:`inspection.trainer.Recipe` runs; the job's state is ``<job>/checkpoints/population.pt``.
Why: docs/training.md#populations-many-runs-in-one-process.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import math
import os
import time
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.objectives.value.functional import vec_generalized_advantage_estimate

from inspection import runs, schema
from inspection.checkpoint import Checkpoint, non_finite_tensors, save_checkpoint
from inspection.task import AdaptiveDeltaVScale
from inspection.networks import SamplingPolicy
from inspection.progress import Progress
from inspection.schema import ConfigError
from inspection.stacked import MemberView, Stacked, StackedAdam, clip_grad_norms, per_member
from inspection import trainer as single
from inspection.ppo import MINIBATCH_KEYS, TrainingDiverged, group_key, ppo_loss, update_kl_coeff

log = logging.getLogger(__name__)

POPULATION_NAME = "population.pt"
POPULATION_FORMAT = "inspection-population"
POPULATION_VERSION = 1
# what a member's config keeps of the population's: everything but these (a separate run's values)
MEMBER_DEFAULTS = {"train.population": 1, "train.population_key": None, "train.population_values": [],
                   "train.member_dir": None}


# ------------------------------------------------------------------ members
@dataclasses.dataclass
class Member:
    """One member: its name, seed, grid value (or None), config (a separate run's) and folder."""
    name: str
    seed: int
    value: float | None
    cfg: DictConfig
    folder: Path


def member_configs(cfg: DictConfig) -> list[tuple[str, int, float | None, DictConfig]]:
    """(name, seed, value, config) per member: seeds ``seed .. seed+K-1``, or the grid's values at ``seed``."""
    K, key = int(cfg.train.get("population", 1) or 1), cfg.train.population_key
    out = []
    for k in range(K):
        member = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
        for name, default in MEMBER_DEFAULTS.items():
            OmegaConf.update(member, name, default, merge=False)
        if key is None:
            seed, value, name = cfg.seed + k, None, f"seed-{cfg.seed + k}"
        else:
            seed, value = cfg.seed, float(cfg.train.population_values[k])
            name = runs.path_safe(f"{key.split('.')[-1]}-{value:g}")
            OmegaConf.update(member, key, value, merge=False)
        member.seed = seed
        OmegaConf.set_struct(member, True)
        out.append((name, seed, value, member))
    return out


def validate(cfg: DictConfig) -> DictConfig:
    """:func:`inspection.trainer.validate` and each member's; :class:`ConfigError` names the member."""
    cfg = single.validate(cfg)
    folders = {}
    for name, seed, value, member in member_configs(cfg):
        try:
            schema.checked(member, schema.TrainConfig)
        except ConfigError as error:
            raise ConfigError(f"train.population member {name}: {error}") from None
        folders.setdefault(member_folder(cfg, Path("<job>"), name, seed, value), []).append(name)
    shared = [f"{', '.join(names)} -> {str(folder)!r}" for folder, names in folders.items() if len(names) > 1]
    if shared:
        raise ConfigError(f"train.member_dir={cfg.train.member_dir!r} puts several members in one folder ({'; '.join(shared)}): "
                          "give it {seed} (or {value}, {name} for a grid)")
    return cfg


def member_folder(cfg: DictConfig, run_dir: Path, name: str, seed: int, value: float | None) -> Path:
    """``<job>/<name>``, or ``train.member_dir`` formatted with ``{obs} {seed} {value} {name}``."""
    if cfg.train.member_dir is None:
        return run_dir / name
    try:
        return Path(cfg.train.member_dir.format(obs=cfg.obs.variant, seed=seed, value=value, name=name))
    except (KeyError, IndexError, ValueError) as error:
        raise ConfigError(f"train.member_dir may use {{obs}} {{seed}} {{value}} {{name}}, got "
                          f"{cfg.train.member_dir!r} ({error})") from None


# ------------------------------------------------------------------ the population
@dataclasses.dataclass
class Population:
    """The stacked counterpart of ``inspection.ppo.Learner``."""
    env: object
    actor: Stacked
    critic: Stacked
    optimizer: StackedAdam
    parameters: list
    recipe: single.Recipe  # the kind of run each member is (the first member's: one deputy or a team)
    settings: SimpleNamespace  # the ppo node, its grid key a [K] tensor
    kl_coeff: torch.Tensor  # [K], float64
    kl_target: torch.Tensor  # [K]
    max_grad_norm: torch.Tensor  # [K]
    alive: torch.Tensor  # [K] bool
    sampling: SamplingPolicy
    curriculum: AdaptiveDeltaVScale  # the act3 Δv scale per member
    collected: int = 0  # env steps per member
    iteration: int = 0
    diverged_at: dict = dataclasses.field(default_factory=dict)  # member index -> the iteration it stopped at

    @property
    def members(self) -> int:
        return self.actor.members


def _grid(cfg: DictConfig, key: str, K: int) -> torch.Tensor:
    """ppo ``key``'s value per member [K], float64: the grid's where it is the grid key."""
    if cfg.train.population_key == f"ppo.{key}":
        return torch.tensor([float(v) for v in cfg.train.population_values], dtype=torch.float64)
    value = cfg.ppo[key]
    return torch.full((K,), math.inf if value is None else float(value), dtype=torch.float64)


def build(cfg: DictConfig, kind: type, device: torch.device, members: list[Member], choices: dict | None = None
          ) -> Population:
    """Each member's networks as a separate run of its seed draws them, stacked; one env of K × num_envs seeded with
    the first member's seed."""
    ppo, K = cfg.ppo, len(members)
    recipes = [kind(member.cfg, choices or {}) for member in members]
    nets = []
    for member, recipe in zip(members, recipes):
        torch.manual_seed(member.seed)
        nets.append(recipe.networks(device))
    torch.manual_seed(members[0].seed)
    env = recipes[0].make_env(K * ppo.num_envs, device, members[0].seed)
    actor, critic = (Stacked([pair[i] for pair in nets]) for i in (0, 1))
    parameters = actor.ordered_parameters() + critic.ordered_parameters()
    settings = SimpleNamespace(**OmegaConf.to_container(ppo, resolve=True))
    for key in ("clip_epsilon", "entropy_coeff"):
        setattr(settings, key, _grid(cfg, key, K).to(device))
    group = recipes[0].group
    return Population(env, actor, critic, StackedAdam(parameters, _grid(cfg, "lr", K).to(device)), parameters,
                      recipes[0], settings, _grid(cfg, "kl_coeff", K), _grid(cfg, "kl_target", K),
                      _grid(cfg, "max_grad_norm", K).to(device), torch.ones(K, dtype=torch.bool, device=device),
                      SamplingPolicy(MemberView(actor, 1 + (group is not None)), group),
                      AdaptiveDeltaVScale(env.device, groups=K))


# ------------------------------------------------------------------ one iteration
def advantages(population: Population, data) -> None:
    """GAE(γ, λ) with each member's critic into ``data`` [K·E, T], as a separate run's."""
    group = population.recipe.group
    key = functools.partial(group_key, group)
    critic = MemberView(population.critic, 1 + (group is not None))
    with torch.no_grad():
        value, next_value = critic(data.get(key("observation"))), critic(data.get(("next", key("observation"))))
        advantage, target = vec_generalized_advantage_estimate(
            population.settings.gamma, population.settings.gae_lambda, value, next_value,
            data.get(("next", key("reward"))), done=data.get(("next", key("done"))),
            terminated=data.get(("next", key("terminated"))), time_dim=1 - value.ndim)
    data.set(key("state_value"), value)
    data.set(key("advantage"), advantage)
    data.set(key("value_target"), target)


def update(population: Population, flat) -> dict[str, torch.Tensor]:
    """``ppo.epochs`` passes over ``flat`` [K, N] (member k's in row k, its own minibatch order), per-member
    clipping and Adam; each diagnostic's mean, [K] per key."""
    ppo, K, recipe = population.settings, population.members, population.recipe
    batch = {name: flat.get(group_key(recipe.group, name)) for name in MINIBATCH_KEYS}
    rows = torch.arange(K, device=flat.device).unsqueeze(1)
    stats = defaultdict(list)
    kl_coeff = population.kl_coeff.to(flat.device, torch.float32)
    for _ in range(ppo.epochs):
        order = torch.rand(K, flat.shape[1], device=flat.device).argsort(dim=1)
        for index in order.split(ppo.minibatch_size, dim=1):
            loss, step = ppo_loss(population.actor, population.critic,
                                         {k: v[rows, index] for k, v in batch.items()}, ppo, kl_coeff,
                                  exclude_dims=(0, *recipe.exclude_dims), members=True)
            population.optimizer.zero_grad()
            loss.sum().backward()
            step["grad_norm"] = clip_grad_norms(population.parameters, population.max_grad_norm)
            population.optimizer.step(population.alive)
            for key, value in step.items():
                stats[key].append(value.detach())
    return {key: torch.stack(values).mean(0) for key, values in stats.items()}


def stop_diverged(population: Population, means: dict, saved: tuple) -> list[int]:
    """Stop the members newly not finite, at their weights and Adam state before the update; their indices."""
    finite = torch.stack([torch.isfinite(v) for v in means.values()]).all(0)
    bad = ~finite & population.alive
    newly = bad.nonzero().flatten().tolist()
    if newly:
        with torch.no_grad():
            for p, before in zip(population.parameters, saved[0]):
                p.copy_(torch.where(per_member(bad, p), before, p))
        population.optimizer.restore_members(saved[1], bad)
        population.alive &= ~bad
        for k in newly:
            population.diverged_at[k] = population.iteration
    return newly


def update_kl_coeffs(population: Population, kl: torch.Tensor) -> None:
    """:func:`inspection.ppo.update_kl_coeff` per member (the stopped keep theirs)."""
    rows = zip(population.kl_coeff.tolist(), kl.tolist(), population.kl_target.tolist(), population.alive.tolist())
    population.kl_coeff = torch.tensor([update_kl_coeff(coeff, member_kl, target) if alive else coeff
                                        for coeff, member_kl, target, alive in rows], dtype=torch.float64)


# ------------------------------------------------------------------ checkpoints
def member_state(population: Population, k: int, member_run: single.Run, finished: bool) -> dict:
    """Member k's checkpoint, as ``member_run`` (a separate run of its config) writes it."""
    return Checkpoint(
        **population.recipe.checkpoint_fields(population.env), state_dict=population.actor.member_state_dict(k),
        value=population.critic.member_state_dict(k), config=member_run.config,
        choices=member_run.choices, collected_steps=population.collected, iteration=population.iteration,
        total_steps=member_run.total_steps, finished=finished, optimizer=population.optimizer.member_state_dict(k),
        kl_coeff=float(population.kl_coeff[k]), rng=single.rng_state(population.env),
        env_state=population.curriculum.state_dict(k)).to_dict()


def save(population: Population, run: single.Run, members: list[Member], member_runs: list[single.Run],
         finished: bool) -> None:
    """``<job>/checkpoints/population.pt`` (every member, atomic), then each running member's own checkpoint."""
    states = [member_state(population, k, member_run, finished) for k, member_run in enumerate(member_runs)]
    state = {"format": POPULATION_FORMAT, "version": POPULATION_VERSION, "config": run.config, "choices": run.choices,
             "collected_steps": population.collected, "iteration": population.iteration,
             "total_steps": run.total_steps, "finished": finished, "members": states,
             "member_folders": [str(m.folder) for m in members], "alive": population.alive.tolist(),
             "diverged_at": {str(k): v for k, v in population.diverged_at.items()},
             "rng": single.rng_state(population.env), "env_state": population.curriculum.state_dict()}
    save_checkpoint(run.run_dir / "checkpoints" / POPULATION_NAME, state)
    for k, member_run in enumerate(member_runs):
        if population.alive[k]:
            single.save_state(member_run, states[k], population.collected)


def load(path_or_run_dir) -> dict:
    """A population checkpoint (``<job>/checkpoints/population.pt`` or its job folder), ``weights_only``."""
    path = Path(path_or_run_dir)
    if path.is_dir():
        path = path / "checkpoints" / POPULATION_NAME
    if not path.is_file():
        raise FileNotFoundError(f"no population checkpoint {str(path)!r}: a population job writes "
                                f"checkpoints/{POPULATION_NAME} after train.checkpoint_every iterations")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise ValueError(f"{str(path)!r} is not a readable population checkpoint ({type(error).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != POPULATION_FORMAT or state.get("version") != POPULATION_VERSION:
        raise ValueError(f"{str(path)!r} is not an {POPULATION_FORMAT} v{POPULATION_VERSION} checkpoint")
    bad = [f"member {k}: {problem}" for k, member in enumerate(state.get("members", [])) for problem in non_finite_tensors(member)]
    if bad:
        raise ValueError(f"{str(path)!r} holds non-finite weights ({'; '.join(bad)}): take the members' own checkpoints")
    # killed between population.pt and the members' own files: not finished until every running member's file is
    if state["finished"] and not all(_member_current(Path(folder), state) for folder, alive
                                     in zip(state["member_folders"], state["alive"]) if alive):
        state["finished"] = False
    state["path"] = str(path)
    return state


def _member_current(folder: Path, state: dict) -> bool:
    """Whether the member folder's checkpoint is the population's last (same steps, finished as it is)."""
    try:
        member = torch.load(folder / "checkpoints" / single.CHECKPOINT_NAME, map_location="cpu", weights_only=True)
    except Exception:
        return False
    return member.get("collected_steps") == state["collected_steps"] and member.get("finished") == state["finished"]


def holds_population(folder) -> bool:
    """Whether ``folder`` (a ``train.resume`` value) is a population job's."""
    return folder is not None and folder != single.AUTO_RESUME and (Path(folder) / "checkpoints" / POPULATION_NAME).is_file()


def restore(population: Population, checkpoint: dict) -> None:
    for k, state in enumerate(checkpoint["members"]):
        population.actor.load_member(k, state["state_dict"])
        population.critic.load_member(k, state["value"])
        population.optimizer.load_member(k, state["optimizer"])
        population.kl_coeff[k] = state["kl_coeff"]
    population.alive.copy_(torch.tensor(checkpoint["alive"]))
    population.diverged_at = {int(k): v for k, v in checkpoint["diverged_at"].items()}
    population.collected, population.iteration = checkpoint["collected_steps"], checkpoint["iteration"]
    single.set_rng_state(population.env, checkpoint["rng"])
    population.curriculum.load_state_dict(checkpoint["env_state"])


# ------------------------------------------------------------------ train
def log_members(population: Population, writers: list, data, flat, means: dict, collect_s: float,
                update_s: float) -> list[dict]:
    """Each running member's iteration into its own TensorBoard run, as a separate run's; its ended episodes."""
    E, T, recipe = population.settings.num_envs, data.shape[1], population.recipe
    episodes = []
    for k, writer in enumerate(writers):
        member_episodes, scalars = recipe.episodes(data[k * E:(k + 1) * E])
        episodes.append(member_episodes)
        if population.alive[k]:
            single.log_iteration(writer, population.collected, member_episodes,
                                 {key: float(v[k]) for key, v in means.items()}, float(population.kl_coeff[k]),
                                 flat[k], float(population.optimizer.lr[k]), E * T, collect_s, update_s,
                                 group=recipe.group)
            for tag, value in scalars.items():
                writer.add_scalar(tag, value, population.collected)
    return episodes


def progress_fields(episodes: list[dict], means: dict, alive: torch.Tensor) -> dict:
    """A population's progress fields: the running members' ended episodes pooled, their mean KL."""
    pooled = {key: torch.cat([e[key] for e, a in zip(episodes, alive.tolist()) if a]) for key in episodes[0]} \
        if alive.any() else {"reward": torch.zeros(0)}
    fields = single.progress_fields(pooled, {"kl": float(means["kl"][alive].mean()) if alive.any() else math.nan})
    return {**fields, "members": int(alive.sum())}


def train(cfg: DictConfig, run_dir: Path, checkpoint: dict | None = None, choices: dict | None = None,
          kind: type = single.OneDeputy) -> dict:
    """Train a validated population, each member a run of ``kind`` (a Recipe), into ``run_dir``; returns a summary."""
    started = time.perf_counter()
    run = single.start(cfg, run_dir, choices)
    members = [Member(name, seed, value, member_cfg, member_folder(cfg, run_dir, name, seed, value))
               for name, seed, value, member_cfg in member_configs(cfg)]
    if checkpoint is None:  # a new population writes no member over a run that is there
        taken = [runs.shown(m.folder) for m in members if (m.folder / "checkpoints" / single.CHECKPOINT_NAME).exists()]
        if taken:
            raise ConfigError(f"train.population: {', '.join(taken)} already hold a run; a new population writes no member "
                              "over one: remove them, or give train.member_dir another place")
    population = build(cfg, kind, run.device, members, run.choices)
    single.stopped_before_training()
    if checkpoint is not None:
        restore(population, checkpoint)
        log.info("resuming population %s at iteration %d, %d of %d steps per member", runs.shown(run_dir),
                 population.iteration, population.collected, run.total_steps)
    member_runs = [dataclasses.replace(run, cfg=m.cfg, config=OmegaConf.to_container(m.cfg, resolve=True),
                                       run_dir=m.folder) for m in members]
    K, batch_size = len(members), cfg.ppo.batch_size
    with contextlib.ExitStack() as hold:
        for member in members:
            hold.enter_context(runs.lock_run(member.folder))
            runs.remove_orphaned_temporaries(member.folder / "checkpoints")
            runs.check_writable(member.folder / "checkpoints")
            if checkpoint is None:  # the record Hydra keeps of a separate run's config
                runs.atomic_text(member.folder / ".hydra" / "config.yaml", OmegaConf.to_yaml(member.cfg))
        writers = [hold.enter_context(contextlib.closing(single.open_writer(
            member_run, population.collected, resumed=checkpoint is not None, hparams=population.recipe.hparams)))
            for member_run in member_runs]
        log.info("population %s: %d members (%s) of %s, %d iterations of %d steps each on one env of %d, %s, "
                 "threads=%d", runs.shown(run_dir), K, ", ".join(m.name for m in members),
                 population.recipe.settings.replace(f" seed={cfg.seed}", ""),  # the members' seeds are listed
                 run.num_iterations, batch_size, K * cfg.ppo.num_envs, run.device, torch.get_num_threads())
        progress = Progress(K * run.total_steps, f"train population K={K} obs={cfg.obs.variant}", setting=cfg.progress,
                            every=cfg.progress_every, initial=K * population.collected, logger=log)
        stopped, _ = single.collect_and_update(
            population, run, progress, functools.partial(iteration, population, run, members, member_runs, writers,
                                                         progress),
            functools.partial(save, population, run, members, member_runs), members=K)
        progress.close()
        summary = {"run_dir": str(run_dir), "members": [str(m.folder) for m in members], "collected_steps": population.collected,
                   "total_steps": run.total_steps, "iteration": population.iteration, "stopped": stopped,
                   "diverged": {members[k].name: it for k, it in population.diverged_at.items()},
                   "wall_time_s": time.perf_counter() - started, "eval": None}
        if stopped:
            return summary
        save(population, run, members, member_runs, finished=True)
        summary["eval"] = final_evaluations(population, members, member_runs, writers)
    log.info("done: %d members, %d steps each in %.1f s (%.0f steps/s in all)", K, population.collected,
             summary["wall_time_s"], K * population.collected / summary["wall_time_s"])
    for k, member in enumerate(members):
        if k in population.diverged_at:
            print(f"diverged {runs.shown(member.folder)} (at iteration {population.diverged_at[k]}: its checkpoint "
                  "holds the last finite networks)")
        else:
            print(f"wrote {runs.shown(member.folder)} (checkpoints/last.pt, TensorBoard events)")
    folders = [m.folder.resolve() for m in members]
    common = run_dir if cfg.train.member_dir is None else Path(os.path.commonpath(folders))
    log.info("evaluate with: python -m inspection.evaluate run=%s", runs.shown(common))
    return summary


def iteration(population: Population, run: single.Run, members, member_runs, writers, progress, data,
              collect_s: float) -> dict:
    """GAE, update, logging and KL step on ``data`` [K·E, T] (member-major), a diverged member stopped alone; the
    means, [K] per key."""
    tick, K = time.perf_counter(), population.members
    advantages(population, data)
    flat = data.reshape(K, -1)
    saved = ([p.detach().clone() for p in population.parameters], population.optimizer.snapshot())
    means = update(population, flat)
    for k in stop_diverged(population, means, saved):
        log.warning("member %s diverged at iteration %d (not finite: %s); it stops with its last finite networks, "
                    "the others go on", members[k].name, population.iteration,
                    ", ".join(key for key, v in means.items() if not torch.isfinite(v[k])))
        single.save_state(member_runs[k], member_state(population, k, member_runs[k], False), population.collected)
    if not population.alive.any():
        raise TrainingDiverged(f"every member of the population diverged by iteration {population.iteration}")
    episodes = log_members(population, writers, data, flat, means, collect_s, time.perf_counter() - tick)
    update_kl_coeffs(population, means["kl"])
    progress.update(K * run.cfg.ppo.batch_size, **progress_fields(episodes, means, population.alive))
    return means


def final_evaluations(population: Population, members, member_runs, writers) -> list | None:
    """Each running member's recipe evaluation into its own TensorBoard run (None: stopped), or None."""
    if member_runs[0].cfg.train.eval_episodes <= 0:
        return None
    results = []
    for k, (member, member_run, writer) in enumerate(zip(members, member_runs, writers)):
        if not population.alive[k]:
            results.append(None)
            continue
        result, words = population.recipe.evaluate(population.actor.member(k), member_run, writer)
        log.info("%s: %s", member.name, words)
        results.append(result)
    return results
