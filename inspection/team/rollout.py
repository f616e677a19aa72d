"""Deterministic team episodes and their metrics (docs/teams.md): Table 3's columns for a team.

:func:`run_team_episodes` runs one episode in each of a team env's B teams with a team policy (a callable that
writes ``("deputies", "action")`` into the tensordict it gets, as a torchrl actor does) and returns per-episode
metrics from :func:`team_episode_metrics`; :func:`inspection.rollout.summarize` gives their means and stds.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

from inspection.rollout import paper_reward
from inspection.env import GROUP

# what a team's episode ended with, as the team env reports it (team keys [B, 1])
TEAM_END_KEYS = ("num_inspected", "episode_delta_v", "success", "crash", "deputy_collision", "out_of_bounds",
                 "step_count", "min_chief_distance", "min_pair_distance")
DEPUTY_END_KEYS = ("episode_delta_v", "episode_reward")  # [B, M, 1]


def team_episode_metrics(end: Mapping[str, torch.Tensor], deputies: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Per-episode metrics of team episodes from what they ended with: ``end`` holds ``TEAM_END_KEYS`` (each [n, ...]),
    ``deputies`` holds ``DEPUTY_END_KEYS`` (each [n, M, ...]).

    Returns float64 tensors: [n] ``num_inspected`` (the team's), ``delta_v`` (the team's, the sum over deputies,
    m/s), ``success``, ``reward`` (the paper's 0.1·n_p − 0.1·ΔV), ``return`` (the env's reward sum, the mean over
    deputies), ``crash``, ``deputy_collision``, ``out_of_bounds``, ``length`` (steps), ``steps_to_success`` (the
    length of a successful episode, NaN otherwise), ``min_chief_distance``, ``min_pair_distance`` (m, +inf for one
    deputy); and [n, M] ``deputy_delta_v`` (each deputy's ΔV, m/s).
    """
    value = {k: end[k].reshape(end[k].shape[0]).double() for k in TEAM_END_KEYS}
    deputy_delta_v = deputies["episode_delta_v"].reshape(*deputies["episode_delta_v"].shape[:2]).double()
    returns = deputies["episode_reward"].reshape(*deputies["episode_reward"].shape[:2]).double()
    success = value["success"]
    return {
        "num_inspected": value["num_inspected"],
        "delta_v": value["episode_delta_v"],
        "success": success,
        "reward": paper_reward(value["num_inspected"], value["episode_delta_v"]),
        "return": returns.mean(-1),
        "crash": value["crash"],
        "deputy_collision": value["deputy_collision"],
        "out_of_bounds": value["out_of_bounds"],
        "length": value["step_count"],
        "steps_to_success": torch.where(success > 0, value["step_count"], torch.full_like(success, float("nan"))),
        "min_chief_distance": value["min_chief_distance"],
        "min_pair_distance": value["min_pair_distance"],
        "deputy_delta_v": deputy_delta_v,
    }


def finished_team_episodes(data: TensorDictBase) -> dict[str, torch.Tensor]:
    """:func:`team_episode_metrics` of the episodes that ended in a collected batch (any batch shape)."""
    nxt = data["next"]
    done = nxt["done"].squeeze(-1)
    ended = nxt[done]
    return team_episode_metrics({k: ended[k] for k in TEAM_END_KEYS},
                                {k: ended[GROUP, k] for k in DEPUTY_END_KEYS})


@torch.no_grad()
def run_team_episodes(
    policy: Callable[[TensorDictBase], TensorDictBase], env: EnvBase, record: int = 0,
    on_step: Callable[[], object] | None = None,
) -> tuple[dict[str, torch.Tensor], list[dict]]:
    """One deterministic episode in each of the env's B teams; record the first ``record`` of them;
    ``on_step()`` after every step (a progress line's count).

    ``env`` is a team env, possibly transformed (a ``SafetyFilter`` adds its record, counted here as
    ``rta_intervention_rate``, the share of deputy-steps where it intervened, and ``rta_infeasible``, the steps
    with an infeasible QP). Returns :func:`team_episode_metrics` (each [B] or [B, M]) plus those two, and the
    recorded episodes as numpy arrays: ``time`` [T+1] s, ``position`` and ``velocity`` [T+1, M, 3], ``thrust``
    [T, M, 3] (applied), ``num_inspected`` [T+1], ``first_seen_by`` [99] (−1: never seen) and ``points``
    [99, 3] m.
    """
    td = env.reset()
    B = td.batch_size[0]
    base = env.base_env if hasattr(env, "base_env") else env
    M = base.num_deputies
    finished = torch.zeros(B, dtype=torch.bool)
    team_final, deputy_final = {}, {}
    interventions = torch.zeros(B, dtype=torch.float64)
    infeasible = torch.zeros(B, dtype=torch.float64)
    record = min(record, B)
    trace = {k: [] for k in ("position", "velocity", "thrust", "num_inspected")}

    def keep(nxt_or_td, thrust=None):
        if not record:
            return
        trace["position"].append(nxt_or_td[GROUP, "position"][:record].clone())
        trace["velocity"].append(nxt_or_td[GROUP, "velocity"][:record].clone())
        trace["num_inspected"].append(nxt_or_td["num_inspected"][:record, 0].clone())
        if thrust is not None:
            trace["thrust"].append(thrust[:record].clone())

    keep(td)
    first_seen = td["first_seen_by"][:record].clone()
    for _ in range(base.max_steps):
        td = policy(td)
        td = env.step(td)
        if on_step is not None:
            on_step()
        nxt = td["next"]
        alive = ~finished
        if (GROUP, "action_applied") in nxt.keys(include_nested=True):
            applied = nxt[GROUP, "action_applied"]
            interventions += (nxt[GROUP, "rta_intervened"].reshape(B, M).double().mean(-1)) * alive
            infeasible += (nxt["rta_infeasible"].reshape(B) & alive).double()
        else:
            applied = td[GROUP, "action"].to(torch.float64).clamp(-1.0, 1.0)
        keep(nxt, applied.to(torch.float64))
        done = nxt["done"].reshape(B) & alive
        for key in TEAM_END_KEYS:
            value = nxt[key].to(torch.float64)
            team_final[key] = torch.where(done.unsqueeze(-1), value, team_final.get(key, torch.zeros_like(value)))
        for key in DEPUTY_END_KEYS:
            value = nxt[GROUP, key].to(torch.float64)
            deputy_final[key] = torch.where(done.view(B, 1, 1), value, deputy_final.get(key, torch.zeros_like(value)))
        if record:
            first_seen = torch.where(done[:record].unsqueeze(-1) | ~finished[:record].unsqueeze(-1),
                                     nxt["first_seen_by"][:record], first_seen)
        finished |= done
        if finished.all():
            break
        td = step_mdp(td)
    metrics = team_episode_metrics(team_final, deputy_final)
    length = metrics["length"]
    metrics["rta_intervention_rate"] = interventions / length.clamp_min(1.0)
    metrics["rta_infeasible"] = infeasible
    episodes = []
    if record:
        stacked = {k: torch.stack(v).numpy() for k, v in trace.items()}
        points = base.points.cpu().numpy()
        for i in range(record):
            steps = int(length[i])
            episodes.append({
                "time": np.arange(steps + 1) * base.dt,
                "position": stacked["position"][: steps + 1, i],
                "velocity": stacked["velocity"][: steps + 1, i],
                "thrust": stacked["thrust"][:steps, i],
                "num_inspected": stacked["num_inspected"][: steps + 1, i],
                "first_seen_by": first_seen[i].numpy(),
                "points": points,
            })
    return metrics, episodes
