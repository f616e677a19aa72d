"""SAC, the trainer's off-policy learner (``learn.learner=sac``, one deputy; docs/training.md#ways-to-learn-with-the-filter):
torchrl's ``SACLoss`` on a tanh-squashed Gaussian actor, two critics with soft-updated targets, a torchrl replay buffer.

With ``learn=layer`` (SP-RL, Markgraf et al., arXiv 2509.12833) the reparameterized sample a is projected by the env's
own filter: the env receives proj(a) (its filter stays behind, idempotent), and the critics read Q(s, proj(a)),
the projection inside the critic's module (:class:`ProjectedQ`), so SACLoss's actor loss α log π(a|s) − min Q(s, proj(a))
reaches the actor through the QP's active set, and its target r + γ(1 − terminated)(min Q'(s', proj(a')) −
α log π(a'|s')) uses the next state's projection. ``learn.alias_penalty`` c adds c·‖a − proj(a)‖² on a fresh sample.
With ``learn=env`` (SE-RL) there is no projection: the env's filter corrects a, the critics read the proposal.

Collection, budget, checkpoints, stops and resume are :mod:`inspection.trainer`'s (:class:`OneDeputySAC` is its
recipe, :func:`sac_iteration` its step): each iteration collects ``ppo.batch_size`` steps from ``ppo.num_envs`` envs
into the buffer, then takes ``sac.updates_per_step`` gradient steps per env step once ``sac.warmup_steps`` are in.
TensorBoard: ``episode/*``, ``loss/{actor, critic, alpha, alias}``, ``train/{alpha, entropy, updates, buffer_size,
learning_rate}``, ``perf/*``; the checkpoint's ``value`` is the loss module's state (critics, targets, α).
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators

from inspection.networks import SafetyLayer, action_box, mlp, policy_network, squashed
from inspection.rta.transform import safety_filter_of
from inspection.task import AdaptiveDeltaVScale, action_size, observation_size
from inspection.trainer import OneDeputy
from inspection.ppo import TrainingDiverged


class ProjectedQ(nn.Module):
    """A critic Q(s, proj(a)): ``observation`` [N, n], ``action`` [N, a] and the filter's state (``layer.keys``, as
    ``state``) -> [N, 1]; ``layer`` None: Q(s, a)."""

    def __init__(self, network: nn.Module, layer: SafetyLayer | None = None):
        super().__init__()
        self.network, self.layer = network, layer

    def forward(self, observation: torch.Tensor, action: torch.Tensor, *state: torch.Tensor) -> torch.Tensor:
        if self.layer is not None:
            action = self.layer(action, dict(zip(self.layer.keys, state)))
        return self.network(torch.cat([observation, action], -1))


def tanh_actor(network: nn.Module, box: torch.Tensor) -> ProbabilisticActor:
    """The actor: ``network`` (observation -> loc, raw scale) as a TanhNormal on the action box ±``box``."""
    module = TensorDictModule(nn.Sequential(network, NormalParamExtractor()), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=TanhNormal,
                              distribution_kwargs={"low": -box, "high": box})


def critic_network(obs: str) -> nn.Sequential:
    """A critic's MLP, of the policy's shape: [observation, action] -> Q [..., 1]."""
    return mlp(observation_size(obs) + action_size(obs), 1)


def critic(network: nn.Module, layer: SafetyLayer | None = None) -> ValueOperator:
    """Q(s, proj(a)) as torchrl's operator (``state_action_value``), reading the filter's state under a layer."""
    keys = ["observation", "action", *(layer.keys if layer is not None else ())]
    return ValueOperator(ProjectedQ(network, layer), in_keys=keys)


class Sampling:
    """Collection's actions: the actor's sample a (uniform in the box while ``learner.collected`` is below
    ``warmup``), through the layer when there is one; writes ``action`` (what the env receives) and
    ``action_proposed`` (a)."""

    def __init__(self, actor: ProbabilisticActor, box: torch.Tensor, layer: SafetyLayer | None, warmup: int):
        self.actor, self.box, self.layer, self.warmup, self.learner = actor, box, layer, warmup, None

    def __call__(self, tensordict):
        if self.learner.collected < self.warmup:
            shape = tensordict.get("observation").shape[:-1]
            proposed = (2 * torch.rand(*shape, self.box.numel(), device=self.box.device) - 1) * self.box
        else:
            proposed = self.actor(tensordict.select("observation")).get("action")
        tensordict.set("action_proposed", proposed)
        tensordict.set("action", proposed if self.layer is None else self.layer(proposed, tensordict))
        return tensordict


@dataclass
class SACLearner:
    """What SAC trains and the trainer's checkpoint saves (the fields :func:`inspection.trainer.training_state` and
    ``restore`` read): ``value_net`` is the ``SACLoss`` (both critics, their targets, α; its ``state_dict``), one Adam
    on all of them (each loss reaches only its own parameters, so one Adam at one lr is three)."""
    env: object
    actor_net: nn.Module
    actor: ProbabilisticActor
    value_net: SACLoss
    optimizer: torch.optim.Optimizer
    target: SoftUpdate
    buffer: TensorDictReplayBuffer
    sampling: Sampling
    layer: SafetyLayer | None
    sac: object  # the sac config node
    alias_penalty: float = 0.0
    kl_coeff: float = 0.0  # the checkpoint's field; SAC has none
    collected: int = 0
    iteration: int = 0
    curriculum: AdaptiveDeltaVScale | None = None

    def lagrangian_state(self) -> None:
        return None  # the checkpoint's lagrangian field: SAC has no multiplier

    def replay_state(self) -> dict:
        """The buffer's transitions oldest first (as plain tensors): extended into an empty buffer they are the same
        buffer, its next write replacing the oldest."""
        n = len(self.buffer)
        if not n:
            return {}
        start = self.buffer.write_count % n if n == self.buffer.storage.max_size else 0
        return self.buffer.storage[(torch.arange(n) + start) % n].to("cpu").to_dict()

    def restore_state(self, checkpoint: dict) -> None:
        replay = checkpoint.get("replay") or {}
        if replay:
            items = TensorDict(replay, batch_size=[len(replay["observation"])], device=self.buffer.storage.device)
            self.buffer.extend(items)


REPLAY_KEYS = ("observation", "action")
NEXT_KEYS = ("observation", "reward", "terminated", "done")


def make_sac_learner(env, actor_net: nn.Module, critic_net: nn.Module, sac, learn, obs: str) -> SACLearner:
    """The :class:`SACLearner` of the built networks (the policy MLP, a critic's MLP: SACLoss draws the second critic)
    on ``env``, with a layer of its filter under ``learn.way=layer``."""
    layer = None
    if learn.way == "layer":
        safety_filter = safety_filter_of(env)
        if safety_filter is None:
            raise ValueError("learn.way=layer learns with the env's safety filter, which is off: add rta=on")
        layer = SafetyLayer(safety_filter, learn.alias_penalty)
    box = action_box(action_size(obs)).to(env.device)
    actor = tanh_actor(actor_net, box)
    loss = SACLoss(actor, critic(critic_net, layer), num_qvalue_nets=2, loss_function="l2", target_entropy=-float(box.numel()))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=sac.gamma)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(sac.buffer_size, device=env.device),
                                    batch_size=sac.batch_size)
    sampling = Sampling(actor, box, layer, sac.warmup_steps)
    learner = SACLearner(env, actor_net, actor, loss, torch.optim.Adam(loss.parameters(), lr=sac.lr),
                         SoftUpdate(loss, tau=sac.tau), buffer, sampling, layer, sac,
                         alias_penalty=float(learn.alias_penalty), curriculum=AdaptiveDeltaVScale(env.device))
    sampling.learner = learner
    return learner


def transitions(data, layer: SafetyLayer | None) -> TensorDict:
    """A collected batch [B, T] as the buffer's flat transitions: what the critics and the actor read, float32
    rewards, the filter's state beside the observations."""
    state = layer.keys if layer is not None else ()
    flat = data.reshape(-1)
    out = flat.select(*REPLAY_KEYS, *state, *(("next", key) for key in (*NEXT_KEYS, *state)))
    out.set(("next", "reward"), out.get(("next", "reward")).to(torch.float32))
    return out


def alias(learner: SACLearner, batch) -> torch.Tensor:
    """mean ‖a − proj(a)‖² over a fresh reparameterized sample a of the actor at the batch's states."""
    proposed = learner.actor.get_dist(batch.select("observation")).rsample()
    return ((proposed - learner.layer(proposed, batch)) ** 2).sum(-1).mean()


def sac_update(learner: SACLearner) -> dict[str, torch.Tensor]:
    """One gradient step on a batch drawn from the buffer, then the targets' soft update; the step's losses."""
    batch = learner.buffer.sample()
    out = learner.value_net(batch)
    loss = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
    stats = {key: out[key].detach() for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")}
    if learner.layer is not None:
        stats["alias"] = alias(learner, batch)
        if learner.alias_penalty > 0:
            loss = loss + learner.alias_penalty * stats["alias"]
        stats["alias"] = stats["alias"].detach()
    learner.optimizer.zero_grad()
    loss.backward()
    learner.optimizer.step()
    learner.target.step()
    return stats


TAGS = {"loss_actor": "loss/actor", "loss_qvalue": "loss/critic", "loss_alpha": "loss/alpha", "alias": "loss/alias",
        "alpha": "train/alpha", "entropy": "train/entropy"}


def sac_iteration(learner: SACLearner, run, recipe, writer, progress, data, collect_s: float) -> dict:
    """The trainer's step for SAC: a collected batch ``data`` [B, T] into the buffer, the iteration's gradient steps
    (none before ``sac.warmup_steps``), its TensorBoard scalars and progress line. Returns the means."""
    tick = time.perf_counter()
    episodes, scalars = recipe.episodes(data)
    learner.buffer.extend(transitions(data, learner.layer))
    updates = 0 if learner.collected < learner.sac.warmup_steps else math.ceil(data.numel() * learner.sac.updates_per_step)
    stats = defaultdict(list)
    for _ in range(updates if len(learner.buffer) >= learner.sac.batch_size else 0):
        for key, value in sac_update(learner).items():
            stats[key].append(value)
    means = {key: torch.stack(values).mean().item() for key, values in stats.items()}
    bad = sorted(key for key, value in means.items() if not math.isfinite(value))
    if bad:
        raise TrainingDiverged(f"training diverged at iteration {learner.iteration}: {', '.join(bad)} not finite; the "
                               "last checkpoint holds the last finite networks: train again with other settings")
    step, update_s = learner.collected, time.perf_counter() - tick
    if episodes["reward"].numel():
        for key, value in episodes.items():
            writer.add_scalar(f"episode/{key}", value.mean().item(), step)
        writer.add_scalar("episode/count", episodes["reward"].numel(), step)
    for key, value in means.items():
        writer.add_scalar(TAGS[key], value, step)
    for tag, value in {**scalars, "train/updates": updates, "train/buffer_size": len(learner.buffer),
                       "train/learning_rate": learner.optimizer.param_groups[0]["lr"],
                       "perf/env_steps_per_s": data.numel() / collect_s,
                       "perf/steps_per_s": data.numel() / (collect_s + update_s), "perf/collect_s": collect_s,
                       "perf/update_s": update_s}.items():
        writer.add_scalar(tag, value, step)
    fields = {} if not episodes["reward"].numel() else {
        "reward": round(episodes["reward"].mean().item(), 2), "n_p": round(episodes["num_inspected"].mean().item(), 1),
        "ΔV": round(episodes["delta_v"].mean().item(), 1)}
    progress.update(data.numel(), **fields, **({"α": round(means["alpha"], 3)} if "alpha" in means else {}))
    return means


class OneDeputySAC(OneDeputy):
    """One deputy's run with SAC (:mod:`inspection.trainer`'s recipe): the tanh-Gaussian actor (the policy MLP, its
    mean squashed when it acts deterministically), two critics, :func:`sac_iteration` as the trainer's step, the
    replay buffer in the checkpoint."""

    update = staticmethod(sac_iteration)

    def __init__(self, cfg, choices: dict):
        super().__init__(cfg, choices)
        self.settings += f" learner=sac learn={cfg.learn.way}"
        self.built: SACLearner | None = None

    def networks(self, device: torch.device) -> tuple[nn.Module, nn.Module]:
        obs = self.cfg.obs.variant
        return policy_network(obs).to(device), critic_network(obs).to(device)

    def learner(self, env, actor_net: nn.Module, value_net: nn.Module) -> SACLearner:
        self.built = make_sac_learner(env, actor_net, value_net, self.cfg.sac, self.cfg.learn, self.cfg.obs.variant)
        return self.built

    def checkpoint_fields(self, env) -> dict:
        return {**super().checkpoint_fields(env), "replay": self.built.replay_state()}

    def evaluate(self, actor_net: nn.Module, run, writer) -> tuple[dict, str]:
        return super().evaluate(squashed(actor_net, action_size(self.cfg.obs.variant)), run, writer)
