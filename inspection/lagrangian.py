"""PPO-Lagrangian's parts beside PPO's (``learn=lagrangian``): the multiplier λ, episode costs, the cost critic.

The surrogate is :func:`inspection.ppo.ppo_loss`'s. Why: docs/training.md#the-lagrangian-way."""

from __future__ import annotations

import torch
from torchrl.modules import ValueOperator
from torchrl.objectives.value import GAE

COST_KEY = "cost_total"  # the env's per-step cost the constraint reads (inspection.rta.cbf.constraint_costs)
COST_KEYS = ("cost_advantage", "cost_value_target")  # what the cost GAE writes and the minibatches carry


class Multiplier:
    """λ >= 0 (float64) of the constraint J_c <= ``cost_limit``, updated as OmniSafe's ``Lagrange``."""

    def __init__(self, cost_limit: float, lr: float, init: float):
        self.cost_limit = float(cost_limit)
        self.parameter = torch.nn.Parameter(torch.tensor(max(float(init), 0.0), dtype=torch.float64))
        self.optimizer = torch.optim.Adam([self.parameter], lr=lr)

    @property
    def value(self) -> float:
        return self.parameter.item()

    def update(self, episode_cost: float) -> float:
        """One step from the mean episode cost J_c; returns the new λ."""
        self.optimizer.zero_grad()
        # the loss's gradient, d/dλ of −λ (J_c − limit), set directly: the caller may hold torch.no_grad
        self.parameter.grad = torch.tensor(-(float(episode_cost) - self.cost_limit), dtype=torch.float64)
        self.optimizer.step()
        with torch.no_grad():
            self.parameter.clamp_(min=0.0)
        return self.value

    def state_dict(self) -> dict:
        return {"multiplier": self.parameter.detach().clone(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        with torch.no_grad():
            self.parameter.copy_(state["multiplier"])
        self.optimizer.load_state_dict(state["optimizer"])


def ended_episode_costs(cost: torch.Tensor, done: torch.Tensor,
                        running: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``cost`` [B, T] per step, ``done`` [B, T] bool, ``running`` [B] each env's episode cost before the batch ->
    the ended episodes' summed costs [n] (env by env, in time order), the new ``running`` [B]."""
    T = cost.shape[1]
    so_far = running[:, None] + cost.cumsum(1)  # [B, T]: the cost since the env's episode before the batch began
    steps = torch.arange(T, device=cost.device).expand_as(done)
    last_done = torch.where(done, steps, torch.full_like(steps, -1)).cummax(1).values  # [B, T], −1: none yet
    before = torch.cat([torch.full_like(last_done[:, :1], -1), last_done[:, :-1]], 1)

    def at(index):  # so_far at an earlier end (0: none)
        return torch.where(index >= 0, so_far.gather(1, index.clamp_min(0)), 0.0)

    ended = (so_far - at(before))[done]
    return ended, so_far[:, -1] - at(last_done[:, -1:]).squeeze(1)


class Lagrangian:
    """The cost critic V_c (``value_net``), its GAE (``ppo``'s γ, λ) on ``("next", COST_KEY)`` into
    :data:`COST_KEYS`, the :class:`Multiplier` of ``learn``. A team's (``group``): each deputy's cost under the
    group, J_c the team's."""

    def __init__(self, value_net: torch.nn.Module, ppo, learn, group: str | None = None):
        self.value_net, self.group = value_net, group
        key = (lambda name: name) if group is None else (lambda name: (group, name))  # noqa: E731
        self.key = key
        critic = ValueOperator(value_net, in_keys=[key("observation")], out_keys=[key("cost_state_value")])
        self.gae = GAE(gamma=ppo.gamma, lmbda=ppo.gae_lambda, value_network=critic, average_gae=False)
        self.gae.set_keys(reward=key("cost_signal"), advantage=key("cost_advantage"),
                          value_target=key("cost_value_target"), value=key("cost_state_value"),
                          done=key("done"), terminated=key("terminated"))
        self.multiplier = Multiplier(learn.cost_limit, learn.multiplier_lr, learn.multiplier_init)
        self.running = None  # [B] each env's cost of its running episode (episodes start afresh in each process)
        self.scalars = {}

    def advantages(self, data) -> None:
        """The cost GAE of ``data`` [B, T] with the critic that collected it, then λ's step from the ended episodes'
        mean cost (none ended: λ stays)."""
        signal = data.get(("next", self.key(COST_KEY)))
        data.set(("next", self.key("cost_signal")), signal.to(torch.float32))  # in the critics' dtype
        self.gae(data)
        cost = data.get(("next", COST_KEY))  # [B, T, 1]: the team's (one deputy's own)
        if self.running is None:
            self.running = torch.zeros(cost.shape[0], dtype=cost.dtype, device=cost.device)
        ended, self.running = ended_episode_costs(cost[..., 0], data.get(("next", "done"))[..., 0], self.running)
        self.scalars = {"lagrangian/step_cost": cost.mean().item()}
        if ended.numel():
            self.scalars["lagrangian/episode_cost"] = ended.mean().item()
            self.multiplier.update(ended.mean().item())
        self.scalars["lagrangian/multiplier"] = self.multiplier.value

    def state_dict(self) -> dict:
        return {"cost_value": self.value_net.state_dict(), **self.multiplier.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.value_net.load_state_dict(state["cost_value"])
        self.multiplier.load_state_dict(state)
