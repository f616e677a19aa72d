"""K members' networks and Adam stacked in tensors with a leading member dimension [K, ...].

For :mod:`inspection.population`; why: docs/training.md#populations-many-runs-in-one-process."""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import nn


class StackedMLP(nn.Module):
    """K copies of one :func:`inspection.networks.mlp` stacked: [K, N, in] -> [K, N, out], member k through its own
    weights; ValueError for other MLPs."""

    def __init__(self, networks: Sequence[nn.Sequential]):
        super().__init__()
        self.layers = [str(i) for i, module in enumerate(networks[0]) if isinstance(module, nn.Linear)]
        for network in networks:
            kinds = [type(m) for m in network]
            if kinds != [nn.Linear if str(i) in self.layers else nn.Tanh for i in range(len(kinds))]:
                raise ValueError(f"StackedMLP stacks Linear/Tanh MLPs of one shape, got {network}")
        self.weights = nn.ParameterList(
            [nn.Parameter(torch.stack([n[int(i)].weight.detach() for n in networks])) for i in self.layers])
        self.biases = nn.ParameterList(
            [nn.Parameter(torch.stack([n[int(i)].bias.detach() for n in networks])) for i in self.layers])

    @property
    def members(self) -> int:
        return self.weights[0].shape[0]

    def ordered_parameters(self) -> list[nn.Parameter]:
        """weight, bias of each layer in turn, as ``nn.Sequential.parameters()`` (Adam's state order)."""
        return [p for pair in zip(self.weights, self.biases) for p in pair]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for j, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))
            if j < last:
                x = torch.tanh(x)
        return x


def _is_mlp(module: nn.Module) -> bool:
    return type(module) is nn.Sequential and all(type(m) in (nn.Linear, nn.Tanh) for m in module)


class Stacked(nn.Module):
    """K copies of one network, each of its MLPs a :class:`StackedMLP`: its forward on [K, N, ...], member k's
    weights read and written as its network's ``state_dict``."""

    def __init__(self, networks: Sequence[nn.Module]):
        super().__init__()
        first = networks[0]
        self.paths = [name for name, module in first.named_modules() if _is_mlp(module)]
        if not self.paths:
            raise ValueError(f"Stacked stacks networks of Linear/Tanh MLPs, got {first}")
        self._template = [copy.deepcopy(first)]  # a list: not a submodule, its weights are no parameters here
        self.network = StackedMLP(networks) if self.paths == [""] else copy.deepcopy(first)
        self.mlps = []
        for path in self.paths:
            mlp = self.network if path == "" else StackedMLP([n.get_submodule(path) for n in networks])
            if path:
                parent, _, name = path.rpartition(".")
                setattr(self.network.get_submodule(parent), name, mlp)
            self.mlps.append(mlp)

    @property
    def members(self) -> int:
        return self.mlps[0].members

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)

    def ordered_parameters(self) -> list[nn.Parameter]:
        """In the order of the member network's ``parameters()`` (Adam's state order)."""
        return [p for mlp in self.mlps for p in mlp.ordered_parameters()]

    def _tensors(self):
        """(state_dict name, stacked tensor) of every weight and bias."""
        return [(f"{path}.{layer}.{kind}".lstrip("."), tensor) for path, mlp in zip(self.paths, self.mlps)
                for layer, weight, bias in zip(mlp.layers, mlp.weights, mlp.biases)
                for kind, tensor in (("weight", weight), ("bias", bias))]

    def member_state_dict(self, k: int) -> dict[str, torch.Tensor]:
        return {name: tensor[k].detach().clone() for name, tensor in self._tensors()}

    @torch.no_grad()
    def load_member(self, k: int, state: dict) -> None:
        for name, tensor in self._tensors():
            tensor[k].copy_(state[name])

    def member(self, k: int) -> nn.Module:
        """Member k's own network (a copy of the network type it was stacked from)."""
        network = copy.deepcopy(self._template[0])
        network.load_state_dict(self.member_state_dict(k))
        return network


class MemberView(nn.Module):
    """A stacked network on an env of K blocks: [K·E, ..., *event] (member-major) -> [K·E, ..., *out];
    ``event_dims``: 1 ([n]), a team's 2 ([M, n])."""

    def __init__(self, network: Stacked, event_dims: int = 1):
        super().__init__()
        self.network, self.event_dims = network, event_dims

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead, event = x.shape[:-self.event_dims], x.shape[-self.event_dims:]
        out = self.network(x.reshape(self.network.members, -1, *event))
        return out.reshape(*lead, *out.shape[2:])


def per_member(values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``values`` [K] shaped to broadcast over ``like`` [K, ...]."""
    return values.reshape(-1, *(1,) * (like.ndim - 1))


class StackedAdam:
    """torch's Adam (non-amsgrad) on K members' stacked parameters, lr and step count per member; ``step(alive)``
    moves only the alive."""

    def __init__(self, parameters: list[nn.Parameter], lr: torch.Tensor, betas=(0.9, 0.999), eps: float = 1e-8):
        self.parameters, self.betas, self.eps = parameters, betas, eps
        self.lr = lr.to(torch.float64)
        self.steps = torch.zeros_like(self.lr)
        self.exp_avg = [torch.zeros_like(p) for p in parameters]
        self.exp_avg_sq = [torch.zeros_like(p) for p in parameters]

    def zero_grad(self) -> None:
        for p in self.parameters:
            p.grad = None

    @torch.no_grad()
    def step(self, alive: torch.Tensor) -> None:
        beta1, beta2 = self.betas
        self.steps += alive.to(self.steps.dtype)
        steps = self.steps.clamp_min(1.0)  # a member that has not stepped is masked below
        step_size = self.lr / (1 - beta1 ** steps)
        bias_correction2_sqrt = (1 - beta2 ** steps).sqrt()
        for p, m, v in zip(self.parameters, self.exp_avg, self.exp_avg_sq):
            keep = per_member(alive, p)
            grad = p.grad
            m_new = m.lerp(grad, 1 - beta1)
            v_new = v * beta2 + (1 - beta2) * grad * grad
            denom = (v_new.sqrt() / per_member(bias_correction2_sqrt, p).to(p.dtype)).add_(self.eps)
            p_new = p - per_member(step_size, p).to(p.dtype) * m_new / denom
            p.copy_(torch.where(keep, p_new, p))
            m.copy_(torch.where(keep, m_new, m))
            v.copy_(torch.where(keep, v_new, v))

    def member_state_dict(self, k: int) -> dict:
        """Member k's state in the format of ``torch.optim.Adam(member_parameters, lr).state_dict()``."""
        template = torch.optim.Adam([torch.zeros(1)], lr=float(self.lr[k]), betas=self.betas, eps=self.eps)
        group = {**template.state_dict()["param_groups"][0], "params": list(range(len(self.parameters)))}
        if self.steps[k] == 0:
            return {"state": {}, "param_groups": [group]}
        state = {i: {"step": torch.tensor(float(self.steps[k])), "exp_avg": m[k].clone(), "exp_avg_sq": v[k].clone()}
                 for i, (m, v) in enumerate(zip(self.exp_avg, self.exp_avg_sq))}
        return {"state": state, "param_groups": [group]}

    @torch.no_grad()
    def load_member(self, k: int, state: dict) -> None:
        self.lr[k] = state["param_groups"][0]["lr"]
        if not state["state"]:
            self.steps[k] = 0
            return
        self.steps[k] = float(state["state"][0]["step"])
        for i, (m, v) in enumerate(zip(self.exp_avg, self.exp_avg_sq)):
            m[k].copy_(state["state"][i]["exp_avg"].reshape(m[k].shape))
            v[k].copy_(state["state"][i]["exp_avg_sq"].reshape(v[k].shape))

    def snapshot(self) -> list[torch.Tensor]:
        return [t.clone() for t in (*self.exp_avg, *self.exp_avg_sq, self.steps)]

    @torch.no_grad()
    def restore_members(self, snapshot: list[torch.Tensor], members: torch.Tensor) -> None:
        for t, saved in zip((*self.exp_avg, *self.exp_avg_sq, self.steps), snapshot):
            t.copy_(torch.where(per_member(members, t), saved, t))


def clip_grad_norms(parameters: list[nn.Parameter], max_norm: torch.Tensor) -> torch.Tensor:
    """``clip_grad_norm_`` per member, to at most ``max_norm`` [K]; returns the norms before clipping [K]."""
    norms = torch.stack([p.grad.flatten(1).norm(dim=1) for p in parameters]).norm(dim=0)
    coefficient = (max_norm.to(norms.dtype) / (norms + 1e-6)).clamp(max=1.0)
    for p in parameters:
        p.grad.mul_(per_member(coefficient, p.grad))
    return norms
