"""Deterministic episodes of a policy in an env and their metrics (docs/observations_and_reward.md).

:func:`run_episodes` serves train (its end-of-training evaluation), evaluate and the tests; every
per-episode metric comes from :func:`episode_metrics`, and :func:`summarize` gives means and stds.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import torch
from torch import nn
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

# what an episode ended with, as the env reports it (the keys episode_metrics reads)
END_KEYS = ("num_inspected", "episode_delta_v", "episode_reward", "success", "crash", "out_of_bounds", "step_count")

PAPER_TABLE_3 = {  # docs/training.md: mean, std of n_p, ΔV, success (%), reward
    "baseline none": ((98.6, 0.49), (73.6, 36.9), 59, (2.50, 3.73)),
    "best none": ((95.3, 13.7), (36.2, 8.98), 93, (5.83, 0.93)),
    "baseline all": ((90.5, 13.9), (14.4, 4.70), 40, (7.56, 1.30)),
    "best all": ((96.5, 10.8), (10.0, 2.56), 78, (8.61, 1.13)),
}


def paper_reward(num_inspected, delta_v):
    """The paper's episode reward, 0.1 n_p - 0.1 ΔV (Table 3's column), of tensors, arrays or numbers."""
    return 0.1 * num_inspected - 0.1 * delta_v


def episode_metrics(end: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The per-episode metrics of episodes from what they ended with (``END_KEYS``, each [n]), float64 [n] each:
    ``num_inspected``, ``delta_v`` (m/s), ``success``, ``reward`` (the paper's), ``return`` (the env's own
    reward sum, different only with the act3 reward), ``crash``, ``out_of_bounds``, ``length`` (steps).
    Train's episode curves and evaluate's tables both come from here."""
    value = {k: end[k].reshape(-1).double() for k in END_KEYS}
    return {
        "num_inspected": value["num_inspected"],
        "delta_v": value["episode_delta_v"],
        "success": value["success"],
        "reward": paper_reward(value["num_inspected"], value["episode_delta_v"]),
        "return": value["episode_reward"],
        "crash": value["crash"],
        "out_of_bounds": value["out_of_bounds"],
        "length": value["step_count"],
    }

@torch.no_grad()
def run_episodes(policy: nn.Module, env: TransformedEnv, record: int = 0,
                 on_step: Callable[[], object] | None = None) -> tuple[dict[str, torch.Tensor], list[dict]]:
    """One deterministic episode in each of the env's B sub-envs; record the first ``record`` of them;
    ``on_step()`` after every step (a progress line's count).

    Returns per-episode metrics, each [B]: ``num_inspected``, ``delta_v`` (m/s), ``success``, ``reward``
    (0.1·n_p − 0.1·ΔV), ``return`` (the env's own reward sum), ``length`` (steps), ``crash``,
    ``out_of_bounds``, ``min_distance`` (m), ``max_speed`` (m/s), ``rta_intervention_rate`` and
    ``rta_infeasible`` (zero without a safety filter), each a float64 tensor; and the recorded episodes
    as numpy arrays (time, position, velocity, thrust, num_inspected, delta_v, inspected at the end).
    """
    td = env.reset()
    B = td.batch_size[0]
    base = env.base_env
    finished = torch.zeros(B, dtype=torch.bool)
    final = {}
    min_distance = td["position"].norm(dim=-1)
    max_speed = td["velocity"].norm(dim=-1)
    interventions = torch.zeros(B, dtype=torch.float64)
    infeasible = torch.zeros(B, dtype=torch.float64)
    record = min(record, B)
    trace = {k: [] for k in ("position", "velocity", "thrust", "num_inspected", "delta_v")}
    trace["position"].append(td["position"][:record].clone())
    trace["velocity"].append(td["velocity"][:record].clone())
    trace["num_inspected"].append(td["num_inspected"][:record, 0].clone())
    for _ in range(base.max_steps):
        td["action"] = policy(td["observation"])
        td = env.step(td)
        if on_step is not None:
            on_step()
        nxt = td["next"]
        alive = ~finished
        if "action_applied" in nxt.keys():  # the safety filter's output
            applied = nxt["action_applied"]
        else:
            applied = td["action"].to(torch.float64).clamp(-1.0, 1.0)
        if "rta_intervened" in nxt.keys():
            interventions += (nxt["rta_intervened"].reshape(B) & alive).double()
            infeasible += (nxt["rta_infeasible"].reshape(B) & alive).double()
        min_distance = torch.where(alive, torch.minimum(min_distance, nxt["position"].norm(dim=-1)), min_distance)
        max_speed = torch.where(alive, torch.maximum(max_speed, nxt["velocity"].norm(dim=-1)), max_speed)
        if record:
            trace["position"].append(nxt["position"][:record].clone())
            trace["velocity"].append(nxt["velocity"][:record].clone())
            trace["thrust"].append(applied[:record].to(torch.float64).clone())
            trace["num_inspected"].append(nxt["num_inspected"][:record, 0].clone())
            trace["delta_v"].append(nxt["delta_v"][:record, 0].clone())
        done = nxt["done"].reshape(B) & alive
        for key in END_KEYS:
            value = nxt[key].reshape(B).to(torch.float64)
            final[key] = torch.where(done, value, final.get(key, torch.zeros_like(value)))
        if record:
            final.setdefault("inspected", nxt["inspected"][:record].clone())
            keep = done[:record].unsqueeze(-1) | ~finished[:record].unsqueeze(-1)
            final["inspected"] = torch.where(keep, nxt["inspected"][:record], final["inspected"])
        finished |= done
        if finished.all():
            break
        td = step_mdp(td)
    length = final["step_count"]
    metrics = {
        **episode_metrics(final),
        "min_distance": min_distance,
        "max_speed": max_speed,
        "rta_intervention_rate": interventions / length.clamp_min(1.0),
        "rta_infeasible": infeasible,
    }
    episodes = []
    stacked = {k: torch.stack(v).numpy() for k, v in trace.items()} if record else {}
    for i in range(record):
        steps = int(length[i])
        episodes.append({
            "time": np.arange(steps + 1) * base.dt,
            "position": stacked["position"][: steps + 1, i],
            "velocity": stacked["velocity"][: steps + 1, i],
            "num_inspected": stacked["num_inspected"][: steps + 1, i],
            # thrust [T - 1, 3] and delta_v [T - 1]: step t's, held from time t·dt to (t + 1)·dt.
            "thrust": stacked["thrust"][:steps, i],
            "delta_v": stacked["delta_v"][:steps, i],
            "inspected": final["inspected"][i].numpy(),
        })
    return metrics, episodes


def evaluate(policy: nn.Module, env: TransformedEnv) -> dict[str, torch.Tensor]:
    """The per-episode metrics of :func:`run_episodes`, nothing recorded."""
    return run_episodes(policy, env)[0]


def summarize(metrics: Mapping[str, torch.Tensor]) -> dict[str, float]:
    """Mean (and ``<name>_std``) of each per-episode metric of :func:`evaluate`."""
    out = {}
    for key, value in metrics.items():
        out[key] = value.double().mean().item()
        out[f"{key}_std"] = value.double().std(correction=0).item() if value.numel() > 1 else 0.0
    return out


