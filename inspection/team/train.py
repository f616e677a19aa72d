"""MAPPO and IPPO training of a team of deputies (docs/teams.md, "Training a team"), a Hydra entry point.

Usage::

    python -m inspection.team.train +obs=all team=3 seed=0                   # MAPPO, one policy shared by 3 deputies
    python -m inspection.team.train +obs=all team=3 team.algorithm=ippo      # IPPO: each deputy's critic sees its own observation
    python -m inspection.team.train +obs=all team=3 team.policy=per_deputy   # one policy per deputy (the reference's setup)
    python -m inspection.team.train +obs=all team=3 ppo=fast train.total_steps=300000
    python -m inspection.team.train +obs=all team=3 rta.mode=centralized rta.discrete_dt=10   # train under the filter
    python -m inspection.team.train train.resume=outputs/team_train/<date>/<run>   # continue a killed run
    python -m inspection.team.train -m +obs=all team=1,2,3 seed=0,1                # a sweep into outputs/multirun/

The team env is ``InspectionEnv(num_deputies=M)`` (torchrl's agent group ``deputies`` at [B, M]) with ``observation_norm``
and, with ``rta.mode``, ``TeamSafetyFilter`` on the action path; the networks are :mod:`inspection.team.networks`
(shared or per-deputy policy, MAPPO's centralized or IPPO's own critic); PPO is :mod:`inspection.train`'s, piece by
piece, on the group's keys, each deputy's step one sample and a step a team step. The run folder gets TensorBoard
events over team steps and ``checkpoints/last.pt`` (:class:`inspection.team.checkpoint.TeamCheckpoint`, read back by
:func:`inspection.team.checkpoint.load_team_policy`).

Semantics and why: docs/teams.md#training-a-team.
"""

from __future__ import annotations

import functools
import logging
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams
from torchrl.envs import Compose, InitTracker, TransformedEnv

from inspection import runs
from inspection.env import GROUP, InspectionEnv
from inspection.networks import HIDDEN
from inspection.progress import Progress
from inspection.rollout import summarize
from inspection.runs import cli, one_line_errors
from inspection.team.checkpoint import TeamCheckpoint, env_keywords, load_team_checkpoint
from inspection.rta.team import TeamRTA
from inspection.team import schema as team_schema
from inspection.team.networks import (
    deterministic_team_policy, team_actor, team_critic, team_policy_network, team_value_network,
)
from inspection.team.rollout import finished_team_episodes, run_team_episodes
from inspection.team.transforms import TeamSafetyFilter
from inspection.tensorboard import TRAIN_EVAL_PREFIX, write_episode_series
from inspection.transforms import observation_norm
from inspection.trainer import (
    Learner, Run, collect_and_update, launch, log_iteration, make_learner, open_writer, ppo_update, restore, save_state,
    start, stopped_before_training, training_state,
)
from inspection.trainer import validate as train_validate

log = logging.getLogger(__name__)

# the team metrics of inspection.team.rollout that the curves show (min_pair_distance only for M > 1)
TEAM_TAGS = ("reward", "num_inspected", "delta_v", "success", "crash", "deputy_collision", "out_of_bounds", "length",
             "min_pair_distance")
# GAE's keys: the group's (torchrl's defaults are top-level)
NESTED_KEYS = {"value": (GROUP, "state_value"),
               **{name: (GROUP, name) for name in ("reward", "done", "terminated", "advantage", "value_target")}}


# ------------------------------------------------------------------ config
def validate(cfg: DictConfig) -> DictConfig:
    """inspection.train's checks against the team's schema (:class:`inspection.team.schema.TeamTrainConfig`)."""
    return train_validate(cfg, team_schema.TeamTrainConfig)


# ------------------------------------------------------------------ pieces
def make_env(keywords: dict, num_envs: int, device, seed: int, rta: dict | None = None) -> TransformedEnv:
    """``InspectionEnv(**keywords)`` for ``num_envs`` teams behind the float32 door; with ``rta`` (the config's
    ``rta`` block: ``mode`` off | decentralized | centralized, ``discrete_dt``) the team filter on the action path."""
    base = InspectionEnv(batch_size=[num_envs], device=device, seed=seed, **keywords)
    transforms = [InitTracker()]
    if rta is not None and rta["mode"] != "off":
        filter_ = TeamRTA(rta["mode"], discrete_dt=rta.get("discrete_dt")).to(base.device)
        transforms.append(TeamSafetyFilter(rta=filter_))
    return TransformedEnv(base, Compose(*transforms, observation_norm(group=GROUP)))


def write_team_hparams(writer: SummaryWriter, cfg: DictConfig, choices: dict, device: torch.device) -> None:
    """The run's row in TensorBoard's HPARAMS tab, named ``<obs> M<M> <algorithm> <policy> s<seed> <preset>``."""
    ppo, team = cfg.ppo, cfg.team
    label = f"{cfg.obs.variant} M{team.num_deputies} {team.algorithm} {team.policy} s{cfg.seed} {choices.get('ppo', '?')}"
    values = {"name": label, "obs": cfg.obs.variant, "num_deputies": team.num_deputies, "algorithm": team.algorithm,
              "rta": cfg.rta.mode, "rta_discrete_dt": cfg.rta.discrete_dt or 0.0,
              "policy": team.policy, "seed": cfg.seed, "preset": choices.get("ppo", "?"), "env": choices.get("env", "?"),
              "num_envs": ppo.num_envs, "batch_size": ppo.batch_size, "minibatch_size": ppo.minibatch_size,
              "epochs": ppo.epochs, "lr": ppo.lr, "total_steps": cfg.train.total_steps, "device": str(device)}
    metrics = [f"{TRAIN_EVAL_PREFIX}/mean/{key}" for key in ("reward", "num_inspected", "delta_v", "success")]
    experiment, session_start, _ = hparams(values, {tag: 0.0 for tag in metrics + ["episode/reward", "episode/success"]})
    writer.file_writer.add_summary(experiment)
    writer.file_writer.add_summary(session_start)


# -------------------------------------------------------------------- build
def build(cfg: DictConfig, device: torch.device, seed: int) -> Learner:
    """The team env for ``ppo.num_envs`` teams and fresh networks, all from ``torch.manual_seed(seed)`` in this
    order: env, policy, critic; the loss and GAE on the group's keys, advantages standardized per deputy."""
    ppo, team, obs = cfg.ppo, cfg.team, cfg.obs.variant
    torch.manual_seed(seed)
    env = make_env({"num_deputies": team.num_deputies, "obs": obs, "sun_angle_obs": cfg.obs.sun_angle_obs,
                    **OmegaConf.to_container(cfg.env, resolve=True)}, ppo.num_envs, device, seed,
                   OmegaConf.to_container(cfg.rta, resolve=True))
    actor_net = team_policy_network(obs, team.num_deputies, team.policy, init_log_std=ppo.init_log_std).to(device)
    value_net = team_value_network(obs, team.num_deputies, team.policy, team.algorithm).to(device)
    return make_learner(env, actor_net, value_net, team_actor(actor_net), team_critic(value_net), ppo,
                        keys=NESTED_KEYS, group=GROUP,
                        advantage_exclude_dims=(-2,))  # the deputy dim of the advantage [minibatch, M, 1]


def write_checkpoint(learner: Learner, run: Run, keywords: dict, finished: bool) -> None:
    """The run's :class:`inspection.team.checkpoint.TeamCheckpoint`: the team env's keywords, the networks' layout
    and the training state."""
    team = run.cfg.team
    state = TeamCheckpoint(env=keywords, policy=team.policy, algorithm=team.algorithm, hidden=list(HIDDEN),
                           **training_state(learner, run, finished)).to_dict()
    save_state(run, state, learner.collected)


# -------------------------------------------------------------------- collect / update / log
def iteration(learner: Learner, run: Run, tags: tuple, writer: SummaryWriter, data, collect_s: float) -> tuple[dict, dict]:
    """Learn from one batch ``data`` [num_envs, T] (the deputies at [num_envs, T, M]) collected in ``collect_s``
    and log it, each deputy's ΔV and return too. Returns the ended team episodes' ``tags`` and the means."""
    tick = time.perf_counter()
    done = data["next", "done"].squeeze(-1)
    metrics = finished_team_episodes(data)
    episodes = {key: metrics[key] for key in tags}
    deputies = {"delta_v": metrics["deputy_delta_v"], "return": data["next", GROUP, "episode_reward"][done][..., 0]}
    with torch.no_grad():  # advantages with the critic that collected the batch
        learner.gae(data)
    flat = data.reshape(-1)
    means = ppo_update(flat, learner, run.cfg.ppo, group=GROUP)
    log_iteration(writer, learner.collected, episodes, means, learner.kl_coeff, flat,
                  learner.optimizer.param_groups[0]["lr"], data.numel(),
                  collect_s, time.perf_counter() - tick, group=GROUP)
    if done.any():
        for key, values in deputies.items():  # [n, M]
            for i, mean in enumerate(values.mean(0).tolist()):
                writer.add_scalar(f"deputy_{i}/{key}", mean, learner.collected)
    return episodes, means


# -------------------------------------------------------------------- train
def train(cfg: DictConfig, run_dir: Path, checkpoint: dict | None = None, choices: dict | None = None) -> dict:
    """Train a team with a validated config, writing events and checkpoints into ``run_dir``; returns a summary."""
    started = time.perf_counter()
    team, obs, seed, M = cfg.team, cfg.obs.variant, cfg.seed, cfg.team.num_deputies
    run = start(cfg, run_dir, choices)
    learner = build(cfg, run.device, seed)
    keywords = env_keywords(learner.env.base_env)
    tags = TEAM_TAGS if M > 1 else tuple(t for t in TEAM_TAGS if t != "min_pair_distance")  # +inf for one deputy
    if checkpoint is not None:
        restore(learner, checkpoint)
        log.info("resuming %s at iteration %d, %d of %d steps", runs.shown(run_dir), learner.iteration,
                 learner.collected, run.total_steps)
    start_collected = learner.collected
    stopped_before_training()

    writer = open_writer(run, learner.collected, resumed=checkpoint is not None, hparams=write_team_hparams)
    progress = Progress(run.total_steps, f"team train M={M} {team.algorithm} obs={obs} seed={seed}",
                        setting=cfg.progress, every=cfg.progress_every, initial=learner.collected, logger=log)
    log.info("run %s: obs=%s M=%d %s policy=%s seed=%d ppo=%s rta=%s, %d iterations of %d team steps on %s, "
             "threads=%d", runs.shown(run_dir), obs, M, team.algorithm, team.policy, seed, run.choices.get("ppo", "?"),
             cfg.rta.mode if cfg.rta.discrete_dt is None else f"{cfg.rta.mode} (discrete_dt={cfg.rta.discrete_dt:g})",
             run.num_iterations, cfg.ppo.batch_size, run.device, torch.get_num_threads())

    save = functools.partial(write_checkpoint, learner, run, keywords)
    stopped, _ = collect_and_update(learner, run, progress, functools.partial(iteration, learner, run, tags, writer), save)
    progress.close()
    summary = {"run_dir": str(run_dir), "collected_steps": learner.collected, "total_steps": run.total_steps,
               "iteration": learner.iteration, "wall_time_s": time.perf_counter() - started, "stopped": stopped,
               "eval": None}
    if stopped:
        log.info("stopped after iteration %d (train.stop_after_iterations=%d) at %d of %d steps; continue with: "
                 "python -m inspection.team.train train.resume=%s", learner.iteration, cfg.train.stop_after_iterations,
                 learner.collected, run.total_steps, runs.shown(run_dir))
        writer.close()
        return summary
    save(finished=True)
    return finish(learner, run, keywords, tags, writer, summary, learner.collected - start_collected)


def finish(learner: Learner, run: Run, keywords: dict, tags: tuple, writer: SummaryWriter, summary: dict,
           steps_here: int) -> dict:
    """The end of a run that collected its budget: the deterministic evaluation (``train.eval_episodes`` teams
    from ``train.eval_seed``) into the summary and TensorBoard, the closing log lines."""
    cfg = run.cfg
    message = (f"done: {learner.collected} steps, {learner.iteration} iterations; {steps_here} steps in "
               f"{summary['wall_time_s']:.1f} s here")
    if cfg.train.eval_episodes > 0:
        eval_env = make_env(keywords, cfg.train.eval_episodes, run.device, cfg.train.eval_seed,
                            OmegaConf.to_container(cfg.rta, resolve=True))  # the run's own env, its filter too
        metrics, _ = run_team_episodes(deterministic_team_policy(learner.actor_net), eval_env)
        write_episode_series(writer, TRAIN_EVAL_PREFIX, metrics, keys=tags)
        result = summary["eval"] = summarize(metrics)
        message += (
            f"; deterministic eval over {cfg.train.eval_episodes} team episodes: reward {result['reward']:.2f} ± "
            f"{result['reward_std']:.2f}, team n_p {result['num_inspected']:.1f} ± {result['num_inspected_std']:.1f}, "
            f"team ΔV {result['delta_v']:.1f} ± {result['delta_v_std']:.1f} m/s, success {100 * result['success']:.0f} %, "
            f"crash {100 * result['crash']:.0f} %, deputy collision {100 * result['deputy_collision']:.0f} %"
        )
    writer.close()
    log.info(message)
    print(f"wrote {runs.shown(run.run_dir)} (checkpoints/last.pt, TensorBoard events)")
    return summary


team_schema.register()
runs.register_resolvers()


@hydra.main(version_base="1.3", config_path="../conf", config_name="team_train")
@one_line_errors
def main(cfg: DictConfig) -> dict:
    """Validate, take the run folder's lock, train (:func:`inspection.trainer.launch` with the team's pieces)."""
    return launch(cfg, train, check=validate, load=load_team_checkpoint)



if __name__ == "__main__":
    sys.argv = runs.quote_numeric_group(sys.argv, "team")
    cli(main)
