"""Deterministic episodes of a policy in an env of one deputy or a team, and their metrics.

Metric definitions: docs/observations_and_reward.md#episode-metrics, docs/teams.md.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

from inspection.constants import GROUP, MAX_DISTANCE, PAST_END
from inspection.rta.cbf import COLLISION_RADIUS, NU0, NU1, V_MAX
from inspection.task import TASKS

# what an episode ended with, as the env reports it (the keys episode_metrics reads): one deputy's [n]; a team's
# at the root [n] and each deputy's under the group [n, M]
END_KEYS = ("num_inspected", "episode_delta_v", "episode_reward", "success", "crash", "out_of_bounds", "step_count")
TEAM_END_KEYS = ("num_inspected", "episode_delta_v", "success", "crash", "deputy_collision", "out_of_bounds",
                 "step_count", "min_chief_distance", "min_pair_distance",
                 (GROUP, "episode_delta_v"), (GROUP, "episode_reward"))
WEIGHTED_END_KEYS = ("inspected_weight",)  # the weighted task's W (docs/tasks.md), beside the others when the env has it


def constraint_violated(position: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
    """position, velocity [..., 3] -> [...] bool: ‖p‖ < r_c, ‖p‖ > r_max, ‖v‖ > ν0 + ν1‖p‖ or some
    |v_i| > v_max (the constraints, not their barriers)."""
    distance, speed = position.norm(dim=-1), velocity.norm(dim=-1)
    return ((distance < COLLISION_RADIUS) | (distance > MAX_DISTANCE) | (speed > NU0 + NU1 * distance)
            | (velocity.abs() > V_MAX).any(-1))


PAPER_TABLE_3 = {  # docs/training.md: mean, std of n_p, ΔV, success (%), reward
    "baseline none": ((98.6, 0.49), (73.6, 36.9), 59, (2.50, 3.73)),
    "best none": ((95.3, 13.7), (36.2, 8.98), 93, (5.83, 0.93)),
    "baseline all": ((90.5, 13.9), (14.4, 4.70), 40, (7.56, 1.30)),
    "best all": ((96.5, 10.8), (10.0, 2.56), 78, (8.61, 1.13)),
}


def paper_reward(num_inspected, delta_v):
    """0.1 n_p − 0.1 ΔV of tensors, arrays or numbers."""
    return 0.1 * num_inspected - 0.1 * delta_v


def episode_metrics(end: Mapping) -> dict[str, torch.Tensor]:
    """Per-episode metrics, float64 [n], from the ``END_KEYS`` (a team's ``TEAM_END_KEYS``) of a mapping or
    tensordict: ``num_inspected``, ``delta_v`` m/s (a team's: summed over deputies), ``success``, ``reward`` (the
    paper's), ``return`` (the env's reward sum; a team's: mean over deputies), ``crash``, ``out_of_bounds``, ``length``
    (steps); weighted: ``inspected_weight``; a team's also ``deputy_collision``, ``steps_to_success`` (NaN if not a
    success), ``min_chief_distance``, ``min_pair_distance`` m (+inf for one deputy), ``deputy_delta_v`` [n, M] m/s."""
    team = "deputy_collision" in end.keys()
    n = end["step_count"].shape[0]
    value = {k: end[k].reshape(end[k].shape[:2] if isinstance(k, tuple) else n).double()  # [n, M] or [n]
             for k in (TEAM_END_KEYS if team else END_KEYS)}
    success, length = value["success"], value["step_count"]
    metrics = {"num_inspected": value["num_inspected"], "delta_v": value["episode_delta_v"], "success": success,
               "reward": paper_reward(value["num_inspected"], value["episode_delta_v"]),
               "return": value[GROUP, "episode_reward"].mean(-1) if team else value["episode_reward"],
               "crash": value["crash"]}
    if "inspected_weight" in end.keys():
        metrics["inspected_weight"] = end["inspected_weight"].reshape(n).double()
    if team:
        metrics["deputy_collision"] = value["deputy_collision"]
    metrics.update(out_of_bounds=value["out_of_bounds"], length=length)
    if team:
        metrics.update(steps_to_success=torch.where(success > 0, length, torch.full_like(success, float("nan"))),
                       min_chief_distance=value["min_chief_distance"], min_pair_distance=value["min_pair_distance"],
                       deputy_delta_v=value[GROUP, "episode_delta_v"])
    return metrics


@torch.no_grad()
def run_episodes(policy: Callable, env: EnvBase, record: int = 0,
                 on_step: Callable[[], object] | None = None) -> tuple[dict[str, torch.Tensor], list[dict]]:
    """One deterministic episode in each of the env's B sub-envs, the first ``record`` recorded;
    ``on_step()`` after every step.

    Returns (metrics, recorded). metrics, float64 [B] (``deputy_delta_v`` [B, M]): :func:`episode_metrics`, one
    deputy's ``min_distance`` m and ``max_speed`` m/s, ``rta_intervention_rate`` (share of deputy-steps changed) and
    ``rta_infeasible`` (steps), 0 without a filter; ``violations`` (steps ending in :func:`constraint_violated`) with
    costs on or another task than the paper's. recorded, numpy: ``time`` [T+1] s, ``position``, ``velocity``
    [T+1, (M,) 3], applied ``thrust`` [T, (M,) 3] N and ``delta_v`` [T, (M)] (step t's, held over [t·dt, (t+1)·dt)),
    ``num_inspected`` [T+1], ``inspected`` [99]; a team's ``first_seen_by`` [99] (−1: never), ``points`` [99, 3] m;
    weighted: ``weights`` [99]; with attitude: ``quaternion`` [T+1, 4]."""
    td = env.reset()
    B = td.batch_size[0]
    base = env.base_env if hasattr(env, "base_env") else env
    team = base.num_deputies is not None
    key = (lambda k: (GROUP, k)) if team else (lambda k: k)
    finished = torch.zeros(B, dtype=torch.bool)
    final = {}
    if not team:
        min_distance, max_speed = td["position"].norm(dim=-1), td["velocity"].norm(dim=-1)
    interventions = torch.zeros(B, dtype=torch.float64)
    infeasible = torch.zeros(B, dtype=torch.float64)
    counted = not team and (base.costs or base.task != TASKS["inspection"])  # the paper's files keep their keys
    violations = torch.zeros(B, dtype=torch.float64) if counted else None
    record = min(record, B)
    paths = ("position", "velocity") + (("quaternion",) if base.task.attitude else ())
    trace = {k: [] for k in paths + ("thrust", "num_inspected", "delta_v")}
    last = ("inspected", "first_seen_by") if team else ("inspected",)
    end_state = {k: td[k][:record].clone() for k in last}
    weights = td["weights"][:record].clone() if base.task.weighted and not team else None  # fixed at the reset

    def keep(state):
        for name in paths:
            trace[name].append(state[key(name)][:record].clone())
        trace["num_inspected"].append(state["num_inspected"][:record, 0].clone())

    keep(td)
    for _ in range(base.max_steps):
        if isinstance(policy, TensorDictModuleBase):  # it writes the action
            td = policy(td)
        else:  # a callable from the observation to the action
            td = td.set(key("action"), policy(td[key("observation")]))
        if finished.any():  # what an ended episode's env does is not read: the filter skips it
            td.set(PAST_END, finished.unsqueeze(-1))
        td = env.step(td)
        if on_step is not None:
            on_step()
        nxt = td["next"]
        alive = ~finished
        if key("action_applied") in nxt.keys(include_nested=True):  # the safety filter's output
            applied = nxt[key("action_applied")]
            interventions += nxt[key("rta_intervened")].reshape(B, -1).double().mean(-1) * alive
            infeasible += (nxt["rta_infeasible"].reshape(B) & alive).double()
        else:
            applied = td[key("action")].to(torch.float64).clamp(-1.0, 1.0)
        if not team:
            min_distance = torch.where(alive, torch.minimum(min_distance, nxt["position"].norm(dim=-1)), min_distance)
            max_speed = torch.where(alive, torch.maximum(max_speed, nxt["velocity"].norm(dim=-1)), max_speed)
        if violations is not None:
            violations += (constraint_violated(nxt["position"], nxt["velocity"]) & alive).double()
        if record:
            keep(nxt)
            trace["thrust"].append(applied[:record].to(torch.float64).clone())
            trace["delta_v"].append(nxt[key("delta_v")][:record, ..., 0].clone())
        done = nxt["done"].reshape(B) & alive
        for name in (TEAM_END_KEYS if team else END_KEYS) + (WEIGHTED_END_KEYS if base.task.weighted else ()):
            value = nxt[name].to(torch.float64)
            ended = done.view(B, *(1,) * (value.dim() - 1))
            final[name] = torch.where(ended, value, final.get(name, torch.zeros_like(value)))
        if record:
            ended = done[:record].unsqueeze(-1) | ~finished[:record].unsqueeze(-1)
            end_state = {k: torch.where(ended, nxt[k][:record], v) for k, v in end_state.items()}
        finished |= done
        if finished.all():
            break
        td = step_mdp(td)
    metrics = episode_metrics(final)
    length = metrics["length"]
    if not team:
        metrics.update(min_distance=min_distance, max_speed=max_speed)
    metrics["rta_intervention_rate"] = interventions / length.clamp_min(1.0)
    metrics["rta_infeasible"] = infeasible
    if violations is not None:
        metrics["violations"] = violations
    episodes = []
    stacked = {k: torch.stack(v).numpy() for k, v in trace.items()} if record else {}
    for i in range(record):
        steps = int(length[i])
        episode = {"time": np.arange(steps + 1) * base.dt,
                   **{k: stacked[k][: steps + 1, i] for k in paths + ("num_inspected",)},
                   **{k: stacked[k][:steps, i] for k in ("thrust", "delta_v")},
                   **{k: v[i].numpy() for k, v in end_state.items()}}
        if team:
            episode["points"] = base.points.cpu().numpy()
        if weights is not None:
            episode["weights"] = weights[i].numpy()
        episodes.append(episode)
    return metrics, episodes


def evaluate(policy: Callable, env: EnvBase) -> dict[str, torch.Tensor]:
    """:func:`run_episodes`' metrics, nothing recorded."""
    return run_episodes(policy, env)[0]


def summarize(metrics: Mapping[str, torch.Tensor]) -> dict[str, float]:
    """Mean and ``<name>_std`` of each per-episode metric."""
    out = {}
    for key, value in metrics.items():
        out[key] = value.double().mean().item()
        out[f"{key}_std"] = value.double().std(correction=0).item() if value.numel() > 1 else 0.0
    return out
