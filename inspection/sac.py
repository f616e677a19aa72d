"""The trainer's off-policy learners SAC and TD3 (``learn.learner=sac|td3``, one deputy), one code: :data:`ALGORITHMS`.

torchrl's ``SACLoss`` on a tanh-squashed Gaussian actor, or ``TD3Loss`` on the deterministic actor box·tanh(loc)
with Gaussian exploration; two critics with soft-updated targets. ``learn=layer`` (SP-RL; why:
docs/training.md#ways-to-learn-with-the-filter): the env gets proj(a) (its own filter behind it is idempotent), the
critics read Q(s, proj(a)) (:class:`ProjectedQ`), so the actor loss (SAC: α log π(a|s) − min Q(s, proj(a)); TD3:
−Q₁(s, proj(a))) reaches the actor through the QP's active set, and the targets use the next state's projection
(SAC: r + γ(1 − terminated)(min Q'(s', proj(a')) − α log π(a'|s')); TD3: of proj(clip(a'(s') + ε))). The alias
penalty c·‖a − proj(a)‖² reads a fresh sample (SAC) or a(s) (TD3). Each iteration collects ``ppo.batch_size`` steps into the
buffer, then takes ``sac.updates_per_step`` gradient steps per env step once ``sac.warmup_steps`` are in.
TensorBoard: ``loss/{actor, critic, alpha, alias}``, ``train/{alpha, entropy, updates, buffer_size, learning_rate}``,
``episode/*``, ``perf/*``. Checkpoint: ``value`` the loss module's state, ``replay`` the buffer.
"""

from __future__ import annotations

import functools
import math
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import LossModule, SACLoss, SoftUpdate, TD3Loss, ValueEstimators

from inspection.networks import SafetyLayer, action_box, mlp, policy_network, squashed
from inspection.rta.transform import safety_filter_of
from inspection.task import AdaptiveDeltaVScale, action_size, observation_size
from inspection.trainer import OneDeputy, progress_fields
from inspection.ppo import finite_means


class ProjectedQ(nn.Module):
    """A critic Q(s, proj(a)): ``observation`` [N, n], ``action`` [N, a] and the filter's state (``layer.keys``, as
    ``state``) -> [N, 1]; ``layer`` None: Q(s, a). Inputs outside autograd equal to the last call's (shape, dtype,
    values) reuse its projection, not a second QP (TD3 reads two critics on one action)."""

    def __init__(self, network: nn.Module, layer: SafetyLayer | None = None):
        super().__init__()
        self.network, self.layer, self._last = network, layer, None

    def forward(self, observation: torch.Tensor, action: torch.Tensor, *state: torch.Tensor) -> torch.Tensor:
        if self.layer is not None:
            action = self._projected(action, state)
        return self.network(torch.cat([observation, action], -1))

    def _projected(self, action: torch.Tensor, state: tuple[torch.Tensor, ...]) -> torch.Tensor:
        read = (action, *state)
        graph = any(t.requires_grad for t in read)
        if not graph and self._last is not None and len(self._last[0]) == len(read) and all(
                a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b) for a, b in zip(read, self._last[0])):
            return self._last[1]
        projected = self.layer(action, dict(zip(self.layer.keys, state)))
        self._last = None if graph else (tuple(t.clone() for t in read), projected)
        return projected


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


class TanhLoc(nn.Module):
    """TD3's actor: ``observation`` [N, n] -> box · tanh(the policy MLP's first a outputs) [N, a]; ``state`` is
    read only for the critics."""

    def __init__(self, network: nn.Module, box: torch.Tensor):
        super().__init__()
        self.network = network
        self.register_buffer("box", box, persistent=False)

    def forward(self, observation: torch.Tensor, *state: torch.Tensor) -> torch.Tensor:
        return self.box * torch.tanh(self.network(observation)[..., :self.box.numel()])


def sac_parts(actor_net: nn.Module, q: ValueOperator, box: torch.Tensor, sac, layer) -> tuple:
    actor = tanh_actor(actor_net, box)
    return actor, SACLoss(actor, q, num_qvalue_nets=2, loss_function="l2", target_entropy=-float(box.numel()))


def td3_parts(actor_net: nn.Module, q: ValueOperator, box: torch.Tensor, sac, layer) -> tuple:
    """(actor, TD3Loss), target noise N(0, (``sac.policy_noise``·box)²) clipped to ±``sac.noise_clip``·box. Under a
    layer the actor reads the filter's state (TD3Loss hands the critics only its inputs), the critics run unvmapped
    (the QP cannot check batched states)."""
    actor = TensorDictModule(TanhLoc(actor_net, box), in_keys=["observation", *(layer.keys if layer else ())],
                             out_keys=["action"])
    return actor, TD3Loss(actor, q, bounds=(-box, box), num_qvalue_nets=2, policy_noise=sac.policy_noise * box,
                          noise_clip=sac.noise_clip * box, loss_function="l2", deactivate_vmap=layer is not None)


def td3_explore(actor: TensorDictModule, box: torch.Tensor, sac, tensordict) -> torch.Tensor:
    """a(s) + N(0, (``sac.exploration_noise``·box)²), clipped to the box."""
    action = actor(tensordict.select(*actor.in_keys)).get("action")
    return (action + torch.randn_like(action) * sac.exploration_noise * box).clamp(-box, box)


@dataclass(frozen=True)
class Algorithm:
    """What differs between the learners: ``parts`` (actor MLP, critic, box, sac, layer) -> (actor, loss),
    ``explore`` (actor, box, sac, tensordict) -> collection's a, ``act`` (actor, batch) -> the differentiable a of the
    alias penalty, ``actor_losses`` (added on every ``delay(sac)``-th step), ``stats`` (logged)."""
    parts: Callable
    explore: Callable
    act: Callable
    actor_losses: tuple[str, ...]
    stats: tuple[str, ...]
    delay: Callable


ALGORITHMS = {
    "sac": Algorithm(sac_parts, lambda actor, box, sac, td: actor(td.select("observation")).get("action"),
                     lambda actor, batch: actor.get_dist(batch.select("observation")).rsample(),
                     ("loss_actor", "loss_alpha"), ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"),
                     lambda sac: 1),
    "td3": Algorithm(td3_parts, td3_explore, lambda actor, batch: actor(batch.select(*actor.in_keys)).get("action"),
                     ("loss_actor",), ("loss_actor", "loss_qvalue"), lambda sac: sac.policy_delay),
}


class Sampling:
    """Collection's actions: ``explore`` (uniform in the box before ``warmup`` steps), through the layer if any, as
    ``action``; a itself as ``action_proposed``."""

    def __init__(self, explore: Callable, box: torch.Tensor, layer: SafetyLayer | None, warmup: int):
        self.explore, self.box, self.layer, self.warmup, self.learner = explore, box, layer, warmup, None

    def __call__(self, tensordict):
        if self.learner.collected < self.warmup:
            shape = tensordict.get("observation").shape[:-1]
            proposed = (2 * torch.rand(*shape, self.box.numel(), device=self.box.device) - 1) * self.box
        else:
            proposed = self.explore(tensordict)
        tensordict.set("action_proposed", proposed)
        tensordict.set("action", proposed if self.layer is None else self.layer(proposed, tensordict))
        return tensordict


@dataclass
class OffPolicyLearner:
    """The learner, with the fields :func:`inspection.trainer.training_state` reads; ``value_net`` is the loss module
    (critics, targets, SAC's α, TD3's target actor) under one Adam, each loss reaching only its own parameters."""
    env: object
    actor_net: nn.Module
    actor: TensorDictModule
    value_net: LossModule
    optimizer: torch.optim.Optimizer
    target: SoftUpdate
    buffer: TensorDictReplayBuffer
    sampling: Sampling
    layer: SafetyLayer | None
    sac: object  # the sac config node
    algorithm: Algorithm
    alias_penalty: float = 0.0
    kl_coeff: float = 0.0  # the checkpoint's field; none here
    collected: int = 0
    iteration: int = 0
    curriculum: AdaptiveDeltaVScale | None = None

    def critic_steps(self) -> int:
        """The critics' gradient steps so far: Adam's count of a critic parameter (restored with it on resume)."""
        state = self.optimizer.state.get(next(iter(self.value_net.qvalue_network_params.values(True, True))))
        return int(state["step"]) if state else 0

    def lagrangian_state(self) -> None:
        return None  # the checkpoint's lagrangian field: no multiplier here

    def replay_state(self) -> dict:
        """The buffer's transitions oldest first, plain tensors: extended into an empty buffer, the same buffer."""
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


def make_off_policy_learner(env, actor_net: nn.Module, critic_net: nn.Module, sac, learn, obs: str) -> OffPolicyLearner:
    """The :class:`OffPolicyLearner` of ``learn.learner`` (default sac) for the policy MLP and one critic MLP (the
    loss draws the second); raises ValueError under ``learn.way=layer`` where ``env`` has no filter."""
    layer = None
    if learn.way == "layer":
        safety_filter = safety_filter_of(env)
        if safety_filter is None:
            raise ValueError("learn.way=layer learns with the env's safety filter, which is off: add rta=on")
        layer = SafetyLayer(safety_filter, learn.alias_penalty)
    box, algorithm = action_box(action_size(obs)).to(env.device), ALGORITHMS[learn.get("learner", "sac")]
    actor, loss = algorithm.parts(actor_net, critic(critic_net, layer), box, sac, layer)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=sac.gamma)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(sac.buffer_size, device=env.device),
                                    batch_size=sac.batch_size)
    sampling = Sampling(functools.partial(algorithm.explore, actor, box, sac), box, layer, sac.warmup_steps)
    learner = OffPolicyLearner(env, actor_net, actor, loss, torch.optim.Adam(loss.parameters(), lr=sac.lr),
                               SoftUpdate(loss, tau=sac.tau), buffer, sampling, layer, sac, algorithm,
                               alias_penalty=float(learn.alias_penalty), curriculum=AdaptiveDeltaVScale(env.device))
    sampling.learner = learner
    return learner


def transitions(data, layer: SafetyLayer | None) -> TensorDict:
    """A batch [B, T] as flat transitions [B·T]: float32 rewards, the filter's state beside the observations."""
    state = layer.keys if layer is not None else ()
    flat = data.reshape(-1)
    out = flat.select(*REPLAY_KEYS, *state, *(("next", key) for key in (*NEXT_KEYS, *state)))
    out.set(("next", "reward"), out.get(("next", "reward")).to(torch.float32))
    return out


def alias(learner: OffPolicyLearner, batch) -> torch.Tensor:
    """mean ‖a − proj(a)‖² over the actor's differentiable action a at the batch's states (SAC: a fresh sample)."""
    proposed = learner.algorithm.act(learner.actor, batch)
    return ((proposed - learner.layer(proposed, batch)) ** 2).sum(-1).mean()


def off_policy_update(learner: OffPolicyLearner, diagnose: bool = True) -> dict[str, torch.Tensor]:
    """One gradient step on a buffer batch: the critics', every ``delay``-th (SAC: each) the actor's and the targets';
    returns the losses (``diagnose`` False: no alias at penalty 0)."""
    algorithm, batch = learner.algorithm, learner.buffer.sample()
    acting = learner.critic_steps() % algorithm.delay(learner.sac) == 0
    out = learner.value_net(batch)
    loss = out["loss_qvalue"] + (sum(out[key] for key in algorithm.actor_losses) if acting else 0.0)  # no grad: Adam skips
    stats = {key: out[key].detach() for key in algorithm.stats}
    if learner.layer is not None and acting and (diagnose or learner.alias_penalty > 0):
        stats["alias"] = alias(learner, batch)
        if learner.alias_penalty > 0:
            loss = loss + learner.alias_penalty * stats["alias"]
        stats["alias"] = stats["alias"].detach()
    learner.optimizer.zero_grad()
    loss.backward()
    learner.optimizer.step()
    if acting:
        learner.target.step()
    return stats


TAGS = {"loss_actor": "loss/actor", "loss_qvalue": "loss/critic", "loss_alpha": "loss/alpha", "alias": "loss/alias",
        "alpha": "train/alpha", "entropy": "train/entropy"}


def off_policy_iteration(learner: OffPolicyLearner, run, recipe, writer, progress, data, collect_s: float) -> dict:
    """The trainer's step: ``data`` [B, T] into the buffer, the gradient steps (none before ``sac.warmup_steps``),
    logging; returns the means; raises :class:`inspection.ppo.TrainingDiverged` where one is not finite."""
    tick = time.perf_counter()
    episodes, scalars = recipe.episodes(data)
    learner.buffer.extend(transitions(data, learner.layer))
    updates = 0 if learner.collected < learner.sac.warmup_steps else math.ceil(data.numel() * learner.sac.updates_per_step)
    stats = defaultdict(list)
    for _ in range(updates if len(learner.buffer) >= learner.sac.batch_size else 0):  # loss/alias: its first step's
        for key, value in off_policy_update(learner, diagnose="alias" not in stats).items():
            stats[key].append(value)
    means = finite_means(stats, learner.iteration)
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
    progress.update(data.numel(), **progress_fields(episodes, {}),
                    **({"α": round(means["alpha"], 3)} if "alpha" in means else {}))
    return means


class OneDeputyOffPolicy(OneDeputy):
    """One deputy's recipe with SAC or TD3; evaluated by the actor's squashed mean."""

    update = staticmethod(off_policy_iteration)

    def __init__(self, cfg, choices: dict):
        super().__init__(cfg, choices)
        self.settings += f" learner={cfg.learn.learner} learn={cfg.learn.way}"
        self.built: OffPolicyLearner | None = None

    def networks(self, device: torch.device) -> tuple[nn.Module, nn.Module]:
        obs = self.cfg.obs.variant
        return policy_network(obs).to(device), critic_network(obs).to(device)

    def learner(self, env, actor_net: nn.Module, value_net: nn.Module) -> OffPolicyLearner:
        self.built = make_off_policy_learner(env, actor_net, value_net, self.cfg.sac, self.cfg.learn, self.cfg.obs.variant)
        return self.built

    def checkpoint_fields(self, env) -> dict:
        return {**super().checkpoint_fields(env), "replay": self.built.replay_state()}

    def evaluate(self, actor_net: nn.Module, run, writer) -> tuple[dict, str]:
        return super().evaluate(squashed(actor_net, action_size(self.cfg.obs.variant)), run, writer)
