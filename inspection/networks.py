"""The NNC's networks: RLlib-initialized MLPs, training and deterministic policies, ways to learn with the filter.

Why: docs/training.md#networks, docs/training.md#ways-to-learn-with-the-filter (:func:`with_way`)."""

from __future__ import annotations

import math

from collections.abc import Mapping
from typing import TYPE_CHECKING

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torch.nn import functional as F
from torchrl.data import TensorSpec
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from inspection.attitude import TORQUE_MAX, action_box  # action_box: also imported from here
from inspection.collect import Replace
from inspection.dynamics import U_MAX
from inspection.rta.transform import safety_filter_of
from inspection.task import (OBSERVATIONS, SUN_ANGLE_OBS, action_size, check_choice, observation_size,
                             team_observation_size)

if TYPE_CHECKING:  # a policy holds its composition as data; the networks build no env
    from inspection.factory import Composition
    from inspection.ppo import Learner
    from inspection.rta.transform import SafetyFilter

HIDDEN = (256, 256)


def _normc_(linear: nn.Linear, std: float) -> nn.Linear:
    """RLlib's ``normc_initializer``: each output unit's weight row has norm ``std``; zero bias."""
    with torch.no_grad():
        linear.weight.normal_(0.0, 1.0)
        linear.weight.mul_(std / linear.weight.pow(2).sum(dim=1, keepdim=True).sqrt())
        linear.bias.zero_()
    return linear


def mlp(in_features: int, out_features: int, hidden: tuple[int, ...] = HIDDEN, output_std: float = 0.01) -> nn.Sequential:
    """``Linear Tanh Linear Tanh Linear``: hidden layers normc(1.0), output layer normc(``output_std``)."""
    layers, width = [], in_features
    for size in hidden:
        layers += [_normc_(nn.Linear(width, size), 1.0), nn.Tanh()]
        width = size
    layers.append(_normc_(nn.Linear(width, out_features), output_std))
    return nn.Sequential(*layers)


def policy_network(obs: str, hidden: tuple[int, ...] = HIDDEN, init_log_std: float = 0.0) -> nn.Sequential:
    """observation [..., 6 | 11] -> [..., 2a]: the a action means (3 thrusts N; sixdof: then 3 torques N·m), then
    their log-stds (initial bias :func:`initial_log_std`)."""
    size = action_size(obs)
    network = mlp(observation_size(obs), 2 * size, hidden)
    with torch.no_grad():
        network[-1].bias[size:] = initial_log_std(size, init_log_std)
    return network


def initial_log_std(size: int, init_log_std: float) -> torch.Tensor:
    """The a initial log-stds [a]: ``init_log_std`` for the thrusts, lower by log 1000 for the torques
    (docs/tasks.md#six-degrees-of-freedom)."""
    return torch.tensor([init_log_std] * 3 + [init_log_std + math.log(TORQUE_MAX / U_MAX)] * (size - 3))


def value_network(obs: str, hidden: tuple[int, ...] = HIDDEN) -> nn.Sequential:
    """observation [..., 6 | 11] -> state value [..., 1]."""
    return mlp(observation_size(obs), 1, hidden)


def stochastic_actor(network: nn.Module, action_spec: TensorSpec | None = None) -> ProbabilisticActor:
    """The training policy: writes ``loc``, ``scale`` = exp(log-std), ``action`` and ``action_log_prob``."""
    module = TensorDictModule(nn.Sequential(network, NormalParamExtractor(scale_mapping="exp")),
                              in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=IndependentNormal,
        distribution_kwargs={"tanh_loc": False},
        return_log_prob=True,
    )


class Squash(nn.Module):
    """SAC's and TD3's deterministic action: [..., 2a] -> box · tanh(the first a), the rest as it is; no weights (a
    squashed network's ``state_dict`` is its MLP's)."""

    def __init__(self, size: int):
        super().__init__()
        self.register_buffer("box", action_box(size), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = self.box.numel()
        return torch.cat([self.box.to(x.dtype) * torch.tanh(x[..., :n]), x[..., n:]], -1)


def squashed(network: nn.Sequential, size: int) -> nn.Sequential:
    return nn.Sequential(*network, Squash(size))


SCALE_MIN = 1e-4  # N: the smallest std, NormalParamExtractor's bound
LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


class SafetyLayer:
    """The ``layer`` way: the mean μ [..., (M,) 3] N projected by the env's own filter at the raw state under
    :attr:`keys`, differentiable; ``alias_penalty`` c adds c·mean ‖μ − proj(μ)‖² to the loss."""

    def __init__(self, safety_filter: SafetyFilter, alias_penalty: float = 0.0):
        self.filter, self.alias_penalty = safety_filter, float(alias_penalty)
        self.keys = safety_filter.state_keys

    def __call__(self, loc: torch.Tensor, inputs) -> torch.Tensor:
        """proj(``loc``) in ``loc``'s dtype at the state of ``inputs`` (a tensordict or a mapping of :attr:`keys`; a
        team's: the group's)."""
        return self.filter.project(inputs, loc).to(loc.dtype)


class SamplingPolicy:
    """:func:`stochastic_actor`'s (or ``team_actor``'s) sampling in plain tensors, bit for bit: a call writes ``loc``,
    ``scale``, ``action`` (in ``group``); :meth:`complete` the batch's ``action_log_prob``."""

    def __init__(self, network: nn.Module, group: str | None = None, layer: SafetyLayer | None = None):
        self.network, self.layer, self.group = network, layer, group
        self.key = (lambda name: name) if group is None else (lambda name: (group, name))
        plain = type(network) is nn.Sequential and all(type(layer) in (nn.Linear, nn.Tanh) for layer in network)
        self.forward = self._layers if plain else network

    def _layers(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.network:
            x = F.linear(x, layer.weight, layer.bias) if type(layer) is nn.Linear else torch.tanh(x)
        return x

    def __call__(self, tensordict):
        loc, log_std = self.forward(tensordict.get(self.key("observation"))).chunk(2, -1)
        scale = log_std.exp().clamp_min(SCALE_MIN)
        if self.layer is not None:
            loc = self.layer(loc, tensordict if self.group is None else tensordict.get(self.group))
        tensordict.set(self.key("loc"), loc)
        tensordict.set(self.key("scale"), scale)
        tensordict.set(self.key("action"), torch.normal(loc, scale))
        return tensordict

    def complete(self, batch) -> None:
        """``action_log_prob`` = Σ log N(action; loc, scale) per step, in ``Normal.log_prob``'s order of operations."""
        loc, scale, action = (batch.get(self.key(name)) for name in ("loc", "scale", "action"))
        log_prob = -((action - loc) ** 2) / (2 * scale**2) - scale.log() - LOG_SQRT_2PI
        batch.set(self.key("action_log_prob"), log_prob.sum(-1))


def value_operator(network: nn.Module) -> ValueOperator:
    """The critic: ``observation`` -> ``state_value``."""
    return ValueOperator(network, in_keys=["observation"])


class DeterministicPolicy(nn.Module):
    """The deterministic NNC: observation [..., 6 | 11] -> mean thrust [..., 3] N, clipped to [-1, 1] N (``clip=False``:
    raw); a team's: [..., M, n] -> [..., M, 3] N; ValueError on another size. ``composition``: its training env;
    ``config``, ``metadata``: its checkpoint's."""

    def __init__(self, network: nn.Module, composition: Composition, clip: bool = True,
                 config: Mapping | None = None, metadata: Mapping | None = None):
        super().__init__()
        check_choice("obs", composition.obs, OBSERVATIONS)
        check_choice("sun_angle_obs", composition.sun_angle_obs, SUN_ANGLE_OBS)
        self.network = network
        self.composition, self.clip = composition, clip
        self.obs, self.sun_angle_obs = composition.obs, composition.sun_angle_obs
        self.num_deputies = composition.num_deputies
        self.observation_size = (observation_size(self.obs) if self.num_deputies is None
                                 else team_observation_size(self.obs, self.num_deputies))
        self.action_size = action_size(self.obs)
        self.config = dict(config or {})
        self.metadata = dict(metadata or {})

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.observation_size:
            raise ValueError(f"this policy was trained with obs={self.obs!r} ({self.observation_size} inputs), "
                             f"got an observation of shape {list(observation.shape)}")
        mean = self.network(observation.to(torch.float32))[..., :self.action_size]
        return mean.clamp(-1.0, 1.0) if self.clip else mean  # a torque past its box the env clips


def with_way(learner: Learner, learn) -> Learner:
    """``learner`` set up for ``learn.way`` (``replace``: :class:`Replace`; ``layer``: a :class:`SafetyLayer`);
    ValueError where those two find no filter on the env, or for another way."""
    if learn is None or learn.way in ("env", "lagrangian"):  # lagrangian: no filter; its cost critic is make_learner's
        return learner
    safety_filter = safety_filter_of(learner.env)
    if safety_filter is None:
        raise ValueError(f"learn.way={learn.way} learns with the env's safety filter, which is off: add rta=on")
    if learn.way == "replace":
        learner.sampling = Replace(learner.sampling, learn.penalty, learn.penalty_kind)
    elif learn.way == "layer":
        learner.layer = learner.sampling.layer = SafetyLayer(safety_filter, learn.alias_penalty)
    else:
        raise ValueError(f"learn.way={learn.way} is not a way this trainer runs: one of ['env', 'replace', 'layer', 'lagrangian']")
    return learner
