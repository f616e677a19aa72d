"""PPO's loss, its minibatch update and the :class:`Learner` they train, in plain tensors, for every training loop.

Semantics: docs/training.md#ppo-hyperparameters-table-2."""

from __future__ import annotations

import copy
import math
from collections import defaultdict
from dataclasses import dataclass

import torch
from torch.distributions import Normal, kl_divergence
from torchrl.envs import TransformedEnv
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives.value import GAE

from inspection.lagrangian import COST_KEYS, Lagrangian
from inspection.networks import SamplingPolicy, with_way
from inspection.task import AdaptiveDeltaVScale


def update_kl_coeff(kl_coeff: float, kl: float, target: float) -> float:
    """RLlib's adaptive KL coefficient."""
    if kl > 2.0 * target:
        return kl_coeff * 1.5
    if kl < 0.5 * target:
        return kl_coeff * 0.5
    return kl_coeff


def explained_variance(target: torch.Tensor, prediction: torch.Tensor) -> float:
    total = target.var(correction=0)
    return (1.0 - (target - prediction).var(correction=0) / total).item() if total > 0 else float("nan")


def group_key(group: str | None, name: str):
    return name if group is None else (group, name)


SCALE_MIN = 1e-4  # the policy's smallest std, N (torchrl's NormalParamExtractor bound, which the actor applies)
MINIBATCH_KEYS = ("observation", "action", "action_log_prob", "advantage", "value_target", "state_value", "loc", "scale")


def standardize(advantage: torch.Tensor, exclude_dims: tuple[int, ...] = ()) -> torch.Tensor:
    """(A − mean) / std over every dim but ``exclude_dims`` (a team's deputies apart); the std Bessel-corrected and at
    least float32's resolution, as torchrl's."""
    if not exclude_dims:
        mean, std = advantage.mean(), advantage.std()
    else:
        excluded = {d % advantage.ndim for d in exclude_dims}
        dims = tuple(d for d in range(advantage.ndim) if d not in excluded)
        mean, std = advantage.mean(dim=dims, keepdim=True), advantage.std(dim=dims, keepdim=True)
    return (advantage - mean) / std.clamp_min(torch.finfo(torch.float).resolution)


def ppo_loss(actor_net: torch.nn.Module, value_net: torch.nn.Module, batch: dict, ppo, kl_coeff,
             exclude_dims: tuple[int, ...] = (), members: bool = False, layer=None,
             cost: tuple[torch.nn.Module, float] | None = None) -> tuple[torch.Tensor, dict]:
    """One minibatch's (loss, diagnostics): ``ClipPPOLoss`` with RLlib's clamped critic loss and KL(π_old ‖ π) at
    ``kl_coeff``.

    ``batch``: :data:`MINIBATCH_KEYS`, ``observation`` [N, (M,) n], ``action``, ``loc``, ``scale`` [N, (M,) 3],
    ``action_log_prob`` [N, (M)], ``advantage``, ``value_target``, ``state_value`` [N, (M,) 1]. ``members``: a
    population's batch [K, N, ...], means [K]; ``kl_coeff``, ``ppo.clip_epsilon``,
    ``ppo.entropy_coeff`` may be [K]. ``layer``: the ``layer`` way's ``SafetyLayer`` (its keys in ``batch``).
    ``cost``: the lagrangian way's (cost critic, λ), ``batch`` holding :data:`inspection.lagrangian.COST_KEYS`."""
    mean = (lambda x: x.flatten(1).mean(1)) if members else torch.mean
    loc, log_std = actor_net(batch["observation"]).chunk(2, -1)
    if layer is not None:
        proposed, loc = loc, layer(loc, batch)
    # no argument checks: a non-finite output must reach the means (TrainingDiverged), not raise mid-update
    dist = Normal(loc, log_std.exp().clamp_min(SCALE_MIN), validate_args=False)
    advantage = batch["advantage"]
    if ppo.normalize_advantage and advantage.numel() > 1:
        advantage = standardize(advantage, exclude_dims)
    if cost is not None:  # A_c centred only: its scale is λ's to weigh
        cost_advantage = batch["cost_advantage"]
        if ppo.normalize_advantage:  # a team's per deputy, as A_r
            apart = {d % cost_advantage.ndim for d in exclude_dims}
            dims = tuple(d for d in range(cost_advantage.ndim) if d not in apart)
            cost_advantage = cost_advantage - cost_advantage.mean(dim=dims, keepdim=True)
        advantage = (advantage - cost[1] * cost_advantage) / (1.0 + cost[1])
    log_weight = (dist.log_prob(batch["action"]).sum(-1) - batch["action_log_prob"]).unsqueeze(-1)
    epsilon = torch.as_tensor(ppo.clip_epsilon, dtype=log_weight.dtype, device=log_weight.device)
    epsilon = epsilon.reshape(-1, *(1,) * (log_weight.ndim - 1)) if epsilon.ndim else epsilon  # one per member
    clipped = log_weight.clamp((-epsilon).log1p(), epsilon.log1p())
    objective = -mean(torch.minimum(log_weight.exp() * advantage, clipped.exp() * advantage))
    stats = {"objective": objective, "clip_fraction": mean((clipped != log_weight).float())}

    value, target = value_net(batch["observation"]), batch["value_target"]
    critic = (value - target) ** 2
    if ppo.value_clip_style == "ppo2" and ppo.value_clip is not None:
        change = value - batch["state_value"]
        kept = change.clamp(-ppo.value_clip, ppo.value_clip)
        stats["value_clip_fraction"] = mean((kept != change).float())
        critic = torch.maximum(critic, (batch["state_value"] + kept - target) ** 2)
    critic = ppo.critic_coeff * critic
    if ppo.value_clip_style == "rllib" and ppo.value_clip is not None:
        stats["value_clip_fraction"] = mean((critic > ppo.value_clip * ppo.critic_coeff).float())
        critic = critic.clamp(max=ppo.value_clip * ppo.critic_coeff)
    stats["critic"] = mean(critic)
    if cost is not None:
        stats["cost_critic"] = ppo.critic_coeff * mean((cost[0](batch["observation"]) - batch["cost_value_target"]) ** 2)

    stats["kl"] = mean(kl_divergence(Normal(batch["loc"], batch["scale"], validate_args=False), dist).sum(-1))
    entropy = dist.entropy().sum(-1)
    stats["entropy"] = mean(entropy)
    loss = objective + stats["critic"] + kl_coeff * stats["kl"] + stats.get("cost_critic", 0.0)
    if layer is not None and layer.alias_penalty > 0:
        stats["alias"] = mean(((proposed - loc) ** 2).sum(-1))
        loss = loss + layer.alias_penalty * stats["alias"]
    if bool((torch.as_tensor(ppo.entropy_coeff) > 0).any()):
        stats["entropy_loss"] = -ppo.entropy_coeff * stats["entropy"]
        loss = loss + stats["entropy_loss"]
    stats["total"] = loss
    return loss, stats


def ppo_update(flat, learner: Learner, ppo, group: str | None = None) -> dict[str, float]:
    """``ppo.epochs`` passes of minibatch Adam over ``flat`` [batch] (keys inside ``group`` when given): the means of
    the losses and diagnostics; raises :class:`TrainingDiverged` where one is not finite."""
    layer = learner.layer
    keys = MINIBATCH_KEYS + (COST_KEYS if learner.lagrangian is not None else ()) + (layer.keys if layer else ())
    batch = {name: flat.get(group_key(group, name)) for name in keys}
    cost = None if learner.lagrangian is None else (learner.lagrangian.value_net, learner.lagrangian.multiplier.value)
    stats = defaultdict(list)
    for _ in range(ppo.epochs):
        for index in torch.randperm(flat.numel(), device=flat.device).split(ppo.minibatch_size):
            loss, step = ppo_loss(learner.actor_net, learner.value_net, {k: v[index] for k, v in batch.items()}, ppo,
                                  learner.kl_coeff, learner.advantage_exclude_dims, layer=layer, cost=cost)
            learner.optimizer.zero_grad()
            loss.backward()
            step["grad_norm"] = torch.nn.utils.clip_grad_norm_(learner.parameters, ppo.max_grad_norm or float("inf"))
            learner.optimizer.step()
            for key, value in step.items():
                stats[key].append(value.detach())
    return finite_means(stats, learner.iteration, f" (kl_coeff {learner.kl_coeff:g})",
                        " (a smaller ppo.lr, ppo.max_grad_norm=0.5, ...)")


class TrainingDiverged(ValueError):
    """An update whose losses are not finite (NaN or inf): the networks are lost, the run stops."""


def finite_means(stats: dict[str, list[torch.Tensor]], iteration: int, note: str = "", advice: str = ""
                 ) -> dict[str, float]:
    """Each key's mean over its 0-d tensors; :class:`TrainingDiverged` naming the keys whose mean is not finite
    (``note`` after their names, ``advice`` at the end of the message)."""
    means = {key: torch.stack(values).mean().item() for key, values in stats.items()}
    bad = sorted(key for key, value in means.items() if not math.isfinite(value))
    if bad:
        raise TrainingDiverged(f"training diverged at iteration {iteration}: {', '.join(bad)} not finite{note}; the "
                               f"last checkpoint holds the last finite networks: train again with other settings{advice}")
    return means


@dataclass
class Learner:
    """What PPO trains and a checkpoint saves: env, networks, operators, GAE, Adam, KL coefficient, counters."""
    env: TransformedEnv
    actor_net: torch.nn.Module
    value_net: torch.nn.Module
    actor: ProbabilisticActor
    critic: ValueOperator
    gae: GAE
    optimizer: torch.optim.Optimizer
    parameters: list
    kl_coeff: float
    collected: int = 0
    iteration: int = 0
    advantage_exclude_dims: tuple = ()  # dims standardized apart (a team's deputies)
    sampling: SamplingPolicy | None = None  # the actor's sampling in plain tensors, for collection
    curriculum: AdaptiveDeltaVScale | None = None  # the act3 reward's Δv scale (inspection.trainer.curriculum_step)
    layer: object | None = None  # the layer way's networks.SafetyLayer, in the loss and the sampling (networks.with_way)
    lagrangian: Lagrangian | None = None  # learn=lagrangian: the cost critic, its GAE and λ

    def advantages(self, data) -> None:
        """GAE into ``data`` with the critic that collected it (the lagrangian way: the costs' too, then λ's step)."""
        self.gae(data)
        if self.lagrangian is not None:
            self.lagrangian.advantages(data)

    def scalars(self, means: dict) -> dict:
        """The lagrangian way's TensorBoard scalars by tag (``means``: the update's); {} otherwise."""
        if self.lagrangian is None:
            return {}
        return {**self.lagrangian.scalars, "loss/cost_critic": means["cost_critic"]}

    def lagrangian_state(self) -> dict | None:
        return None if self.lagrangian is None else self.lagrangian.state_dict()

    def restore_state(self, checkpoint: dict) -> None:
        if self.lagrangian is not None:
            self.lagrangian.load_state_dict(checkpoint["lagrangian"])


def make_learner(env, actor_net, value_net, actor, critic, ppo, keys: dict | None = None,
                 advantage_exclude_dims: tuple = (), group: str | None = None, learn=None) -> Learner:
    """The :class:`Learner` of built networks; ``keys``: GAE's where not torchrl's defaults. ``learn.way=lagrangian``
    copies the critic (no draw from torch's generator) as the cost critic."""
    gae = GAE(gamma=ppo.gamma, lmbda=ppo.gae_lambda, value_network=critic, average_gae=False)
    if keys:
        gae.set_keys(**keys)
    parameters = list(actor_net.parameters()) + list(value_net.parameters())
    lagrangian = None
    if learn is not None and str(learn.way) == "lagrangian":
        lagrangian = Lagrangian(copy.deepcopy(value_net), ppo, learn, group)
        parameters += list(lagrangian.value_net.parameters())
    return with_way(Learner(env, actor_net, value_net, actor, critic, gae, torch.optim.Adam(parameters, lr=ppo.lr),
                            parameters, float(ppo.kl_coeff), advantage_exclude_dims=tuple(advantage_exclude_dims),
                            sampling=SamplingPolicy(actor_net, group), curriculum=AdaptiveDeltaVScale(env.device),
                            lagrangian=lagrangian), learn)


