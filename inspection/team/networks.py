"""The team's networks: one deputy's MLP (:func:`inspection.networks.mlp`) per deputy on [..., M, n] observations.

Layouts (``team.policy``, ``team.algorithm``): docs/teams.md#training-a-team. Not ``torchrl.modules.MultiAgentMLP``:
one CPU matrix product over the team's rows rounds a row's last bits by where it lies; :class:`DeputyMLPs` runs each
deputy on an aligned copy of its row, so a permuted team gets exactly the permuted actions (tests/test_team_train.py).
"""

from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from inspection.constants import TEAM_ALGORITHMS as ALGORITHMS, TEAM_POLICIES as POLICIES
from inspection.env import GROUP
from inspection.networks import HIDDEN, initial_log_std, mlp
from inspection.task import action_size, check_choice, team_observation_size


class DeputyMLPs(nn.Module):
    """Per deputy i: ``networks[i]`` (``shared``: ``networks[0]``) of its row, [..., M, n] -> [..., M, out];
    ``centralized``: of its row then all M rows, [n + M·n]."""

    def __init__(self, num_deputies: int, in_features: int, out_features: int, *, shared: bool,
                 centralized: bool = False, hidden: tuple[int, ...] = HIDDEN, output_std: float = 0.01):
        super().__init__()
        self.num_deputies, self.shared, self.centralized = num_deputies, shared, centralized
        width = in_features * (1 + num_deputies) if centralized else in_features
        self.networks = nn.ModuleList(mlp(width, out_features, hidden, output_std)
                                      for _ in range(1 if shared else num_deputies))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-2] != self.num_deputies:
            raise ValueError(f"expected {self.num_deputies} deputies in dim -2, got an input of shape {list(x.shape)}")
        team = x.flatten(-2) if self.centralized else None
        out = []
        for i in range(self.num_deputies):
            own = x[..., i, :].contiguous()  # an aligned copy: BLAS rounds by alignment too
            network = self.networks[0 if self.shared else i]
            out.append(network(torch.cat([own, team], dim=-1) if self.centralized else own))
        return torch.stack(out, dim=-2)


def team_policy_network(obs: str, num_deputies: int, policy: str = "shared", hidden: tuple[int, ...] = HIDDEN,
                        init_log_std: float = 0.0) -> DeputyMLPs:
    """observation [..., M, n] -> [..., M, 2a]: each deputy's action means, then log-stds, as
    :func:`inspection.networks.policy_network`."""
    check_choice("team.policy", policy, POLICIES)
    size = action_size(obs)
    network = DeputyMLPs(num_deputies, team_observation_size(obs, num_deputies), 2 * size,
                         shared=policy == "shared", hidden=hidden)
    with torch.no_grad():
        for each in network.networks:
            each[-1].bias[size:] = initial_log_std(size, init_log_std)
    return network


def team_value_network(obs: str, num_deputies: int, policy: str = "shared", algorithm: str = "mappo",
                       hidden: tuple[int, ...] = HIDDEN) -> DeputyMLPs:
    """observation [..., M, n] -> each deputy's state value [..., M, 1]: centralized for MAPPO, own for IPPO."""
    check_choice("team.policy", policy, POLICIES)
    check_choice("team.algorithm", algorithm, ALGORITHMS)
    return DeputyMLPs(num_deputies, team_observation_size(obs, num_deputies), 1, shared=policy == "shared",
                      centralized=ALGORITHMS[algorithm] == "centralized", hidden=hidden)


def team_actor(network: nn.Module) -> ProbabilisticActor:
    """The training policy over the group: writes ``("deputies", k)`` for k in ``loc``, ``scale`` = exp(log-std),
    ``action`` [B, M, a] and ``action_log_prob`` [B, M] (per deputy)."""
    module = TensorDictModule(nn.Sequential(network, NormalParamExtractor(scale_mapping="exp")),
                              in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "loc"), (GROUP, "scale")])
    return ProbabilisticActor(
        module,
        in_keys={"loc": (GROUP, "loc"), "scale": (GROUP, "scale")},
        out_keys=[(GROUP, "action")],
        distribution_class=IndependentNormal,
        distribution_kwargs={"tanh_loc": False},
        return_log_prob=True,
        log_prob_key=(GROUP, "action_log_prob"),
    )


def team_critic(network: nn.Module) -> ValueOperator:
    """The critic: ``("deputies", "observation")`` -> ``("deputies", "state_value")`` [B, M, 1]."""
    return ValueOperator(network, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "state_value")])


class TeamMean(nn.Module):
    """The deterministic team policy: observation [..., M, n] (cast to float32) -> each deputy's mean action
    [..., M, a] (thrust N; sixdof: then torque N·m), clipped to [-1, 1] (``clip=False``: raw; the env clips torque)."""

    def __init__(self, network: nn.Module, clip: bool = True):
        super().__init__()
        self.network, self.clip = network, clip

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        mean = self.network(observation.to(torch.float32)).chunk(2, -1)[0]
        return mean.clamp(-1.0, 1.0) if self.clip else mean


def deterministic_team_policy(network: nn.Module, clip: bool = True) -> TensorDictModule:
    """A team tensordict's ``("deputies", "observation")`` -> ``("deputies", "action")``: the policy's mean."""
    return TensorDictModule(TeamMean(network, clip), in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "action")])
