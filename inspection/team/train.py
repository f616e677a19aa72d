"""A team of deputies' run: the :class:`inspection.trainer.Recipe` of ``python -m inspection.train +obs=all team=3``.

Why: docs/teams.md#training-a-team.
"""

from __future__ import annotations

import sys

import torch
from omegaconf import DictConfig, OmegaConf
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams

from inspection import schema
from inspection.constants import TEAM_ALGORITHMS
from inspection.env import GROUP
from inspection.factory import Composition
from inspection.ppo import Learner, make_learner
from inspection.team.networks import (
    deterministic_team_policy, team_actor, team_critic, team_policy_network, team_value_network,
)
from inspection.tensorboard import TRAINING_HPARAMS_METRICS
from inspection.trainer import OneDeputy, Run, final_evaluation, finished_episodes

# the team metrics of inspection.rollout.episode_metrics that the curves show (min_pair_distance only for M > 1)
TEAM_TAGS = ("reward", "num_inspected", "delta_v", "success", "crash", "deputy_collision", "out_of_bounds", "length",
             "min_pair_distance")
# GAE's keys: the group's (torchrl's defaults are top-level)
NESTED_KEYS = {"value": (GROUP, "state_value"),
               **{name: (GROUP, name) for name in ("reward", "done", "terminated", "advantage", "value_target")}}


class Team(OneDeputy):
    """A team's run: ``cfg.team`` (M, the networks' layout), its composition's env with ``num_deputies`` (``rta=on``:
    the team filter in ``rta.mode``), checkpoint fields with ``num_deputies``."""

    group, exclude_dims = GROUP, (-2,)  # the deputy dim of the advantage [minibatch, M, 1]

    def __init__(self, cfg: DictConfig, choices: dict):
        self.cfg, team, rta, M = cfg, cfg.team, cfg.rta, cfg.team.num_deputies
        self.composition = Composition(cfg.obs.variant, cfg.obs.sun_angle_obs,
                                       {"num_deputies": M, **schema.env_keywords(cfg)},
                                       OmegaConf.to_container(cfg.transforms, resolve=True))
        self.mode = rta.mode if self.composition.enabled("rta") else "off"
        self.tags = TEAM_TAGS if M > 1 else TEAM_TAGS[:-1]  # no pair in a team of one (+inf)
        self.label = f"team train M={M} {team.algorithm} obs={cfg.obs.variant} seed={cfg.seed}"
        mode = self.mode if rta.discrete_dt is None else f"{self.mode} (discrete_dt={rta.discrete_dt:g})"
        self.settings = (f"obs={cfg.obs.variant} M={M} {team.algorithm} policy={team.policy} seed={cfg.seed} "
                         f"ppo={choices.get('ppo', '?')} rta={mode}")

    def networks(self, device: torch.device) -> tuple[torch.nn.Module, torch.nn.Module]:
        ppo, team, obs = self.cfg.ppo, self.cfg.team, self.cfg.obs.variant
        return (team_policy_network(obs, team.num_deputies, team.policy, init_log_std=ppo.init_log_std).to(device),
                team_value_network(obs, team.num_deputies, team.policy, team.algorithm).to(device))

    def learner(self, env, actor_net: torch.nn.Module, value_net: torch.nn.Module) -> Learner:
        """The loss and GAE on the group's keys, advantages standardized per deputy."""
        return make_learner(env, actor_net, value_net, team_actor(actor_net), team_critic(value_net), self.cfg.ppo,
                            keys=NESTED_KEYS, group=GROUP, advantage_exclude_dims=self.exclude_dims,
                            learn=self.cfg.learn)

    def episodes(self, data) -> tuple[dict, dict]:
        """The ended team episodes' :data:`TEAM_TAGS` and each deputy's ΔV and return (``deputy_<i>/``)."""
        done = data["next", "done"].squeeze(-1)
        metrics = finished_episodes(data)
        deputies = {"delta_v": metrics["deputy_delta_v"], "return": data["next", GROUP, "episode_reward"][done][..., 0]}
        scalars = {f"deputy_{i}/{key}": mean for key, values in deputies.items()  # values [n, M]
                   for i, mean in enumerate(values.mean(0).tolist())} if done.any() else {}
        return {key: metrics[key] for key in self.tags}, scalars

    def checkpoint_fields(self, env) -> dict:
        team = self.cfg.team
        return {**super().checkpoint_fields(env), "num_deputies": team.num_deputies, "policy": team.policy,
                "algorithm": team.algorithm, "critic": TEAM_ALGORITHMS[team.algorithm]}

    def hparams(self, writer: SummaryWriter, cfg: DictConfig, choices: dict, device: torch.device) -> None:
        """The run's HPARAMS row, named ``<obs> M<M> <algorithm> <policy> s<seed> <preset>``."""
        ppo, team = cfg.ppo, cfg.team
        label = f"{cfg.obs.variant} M{team.num_deputies} {team.algorithm} {team.policy} s{cfg.seed} {choices.get('ppo', '?')}"
        values = {"name": label, "obs": cfg.obs.variant, "num_deputies": team.num_deputies, "algorithm": team.algorithm,
                  "rta": self.mode, "rta_discrete_dt": cfg.rta.discrete_dt or 0.0,
                  "policy": team.policy, "seed": cfg.seed, "preset": choices.get("ppo", "?"), "env": choices.get("env", "?"),
                  "num_envs": ppo.num_envs, "batch_size": ppo.batch_size, "minibatch_size": ppo.minibatch_size,
                  "epochs": ppo.epochs, "lr": ppo.lr, "total_steps": cfg.train.total_steps, "device": str(device)}
        experiment, session_start, _ = hparams(values, {tag: 0.0 for tag in TRAINING_HPARAMS_METRICS})
        writer.file_writer.add_summary(experiment)
        writer.file_writer.add_summary(session_start)

    def evaluate(self, actor_net: torch.nn.Module, run: Run, writer: SummaryWriter) -> tuple[dict, str]:
        """``train.eval_episodes`` deterministic team episodes in the run's own env, its filter too."""
        episodes = run.cfg.train.eval_episodes
        env = self.make_env(episodes, run.device, run.cfg.train.eval_seed)
        result = final_evaluation(deterministic_team_policy(actor_net), env, run, writer, self.label, self.tags)
        return result, (
            f"deterministic eval over {episodes} team episodes: reward {result['reward']:.2f} ± "
            f"{result['reward_std']:.2f}, team n_p {result['num_inspected']:.1f} ± {result['num_inspected_std']:.1f}, "
            f"team ΔV {result['delta_v']:.1f} ± {result['delta_v_std']:.1f} m/s, success {100 * result['success']:.0f} %, "
            f"crash {100 * result['crash']:.0f} %, deputy collision {100 * result['deputy_collision']:.0f} %")


if __name__ == "__main__":  # the entry point this module was: one line, exit status 2
    print("error: a team trains with: python -m inspection.train +obs=all team=3 (docs/teams.md)", file=sys.stderr)
    raise SystemExit(2)
