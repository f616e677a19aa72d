"""The ways to learn with the filter for a team (conf/learn with team=M, docs/training.md#ways-to-learn-with-the-filter):
``replace`` stores each deputy's executed action and its log-probability (by hand from ``loc``/``scale``), ``layer``
projects the mean as the team filter does (``TeamRTA`` called here) with its Jacobian (finite differences of that
filter), both set up by the team's own recipe, and a run of each trains one iteration through the entry point."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from tests.conftest import train_one_iteration
from inspection import CONFIG_DIR, schema
from inspection.checkpoint import load_checkpoint
from inspection.collect import rollouts
from inspection.constants import GROUP
from inspection.factory import Composition
from inspection.networks import SafetyLayer
from inspection.rta.team import TeamRTA
from inspection.rta.transform import safety_filter_of
from inspection.team.train import Team
from inspection.trainer import build, validate

F64 = torch.float64
REPO = Path(__file__).resolve().parents[1]
ENVS, STEPS, M = 8, 40, 2


def team_learner(way: str, *overrides: str):
    """The learner ``python -m inspection.train +obs=all team=2 rta=on learn=<way>`` builds (the team's recipe)."""
    schema.register()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["+obs=all", f"team='{M}'", "rta=on", f"learn={way}", f"ppo.num_envs={ENVS}", "ppo.batch_size=320", "ppo.minibatch_size=64",
                                          "ppo.init_log_std=-2.3", "env.max_steps=30", *overrides])
    return build(Team(validate(cfg), {}), torch.device("cpu"), 0)


def collected(learner):
    return next(rollouts(learner.env, learner.sampling, ENVS * STEPS, ENVS * STEPS))


def states_of(batch) -> torch.Tensor:
    return torch.cat([batch[GROUP, "position"], batch[GROUP, "velocity"]], -1).to(F64).reshape(-1, M, 6)


@pytest.fixture(scope="module")
def proposed_and_replaced():
    """The same team episodes collected the ``env`` way (``action``: each deputy's proposal) and the ``replace`` way
    with the norm penalty c = 0.5: the env steps the executed actions in both, so the episodes agree step by step."""
    return collected(team_learner("env")), collected(team_learner("replace", "learn.penalty=0.5"))


def test_replace_stores_each_deputys_executed_action_and_its_log_probability(proposed_and_replaced):
    proposed, replaced = proposed_and_replaced
    assert torch.equal(replaced[GROUP, "position"], proposed[GROUP, "position"])  # the same episodes
    u_des = proposed[GROUP, "action"].to(F64).reshape(-1, M, 3)
    filtered = TeamRTA("decentralized")(states_of(proposed), u_des)["action"].reshape(ENVS, STEPS, M, 3)
    # interventions by the rows (not only the box's clip) on some deputies' steps, and steps without any
    moved = torch.linalg.vector_norm(filtered - u_des.reshape(filtered.shape).clamp(-1, 1), dim=-1) > 1e-3
    assert 0.05 < moved.float().mean() < 0.95
    assert torch.equal(replaced[GROUP, "action"], filtered.to(torch.float32))
    loc, scale, action = (replaced[GROUP, name].to(F64) for name in ("loc", "scale", "action"))
    by_hand = (-(action - loc) ** 2 / (2 * scale**2) - scale.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
    assert replaced[GROUP, "action_log_prob"].shape == (ENVS, STEPS, M)
    assert torch.allclose(replaced[GROUP, "action_log_prob"].to(F64), by_hand, atol=1e-4)
    assert not torch.allclose(replaced[GROUP, "action_log_prob"][moved], proposed[GROUP, "action_log_prob"][moved])
    # each deputy's reward loses 0.5 ||u_safe - u_des|| of its own action
    penalty = 0.5 * torch.linalg.vector_norm(filtered - u_des.reshape(filtered.shape), dim=-1, keepdim=True)
    expected = proposed["next", GROUP, "reward"].to(F64) - penalty
    assert torch.allclose(replaced["next", GROUP, "reward"].to(F64), expected, atol=1e-5)


# ---------------------------------------------------------------- layer
def rows_active_states() -> tuple[torch.Tensor, torch.Tensor]:
    """Teams 0-2: deputy 0 at the chief-collision boundary thrusting toward the chief (deputy 1 far, free); teams 3-5:
    the pair 12 m apart closing, thrusting toward each other, far from the chief (their pair rows). States [6, 2, 6],
    means [6, 2, 3]."""
    g = torch.Generator().manual_seed(3)
    states = torch.zeros(6, M, 6, dtype=F64)
    states[:3, 0] = torch.tensor([10.5, 0.0, 0.0, -0.2, 0.0, 0.0], dtype=F64)
    states[:3, 1] = torch.tensor([200.0, -300.0, 50.0, 0.0, 0.0, 0.0], dtype=F64)
    states[3:, 0] = torch.tensor([100.0, 0.0, 0.0, -0.1, 0.0, 0.0], dtype=F64)
    states[3:, 1] = torch.tensor([88.0, 0.0, 0.0, 0.1, 0.0, 0.0], dtype=F64)
    states[..., 3:] += 0.01 * torch.randn(6, M, 3, dtype=F64, generator=g)
    mu = torch.zeros(6, M, 3, dtype=F64)
    mu[:3, 0] = torch.tensor([-0.8, 0.1, -0.2], dtype=F64)
    mu[3:, 0], mu[3:, 1] = torch.tensor([-0.8, 0.1, 0.0], dtype=F64), torch.tensor([0.8, 0.0, 0.1], dtype=F64)
    return states, mu + 0.1 * torch.randn(6, M, 3, dtype=F64, generator=g)


def team_env(mode: str):
    return Composition("all", env={"num_deputies": M}, transforms={"rta": {
        "_target_": "inspection.rta.transform.SafetyFilter", "enabled": True, "mode": mode}}).build(1, seed=0)


def jacobians(mode: str, states: torch.Tensor, mu: torch.Tensor, eps: float = 1e-6):
    """(proj(mu) [N, M, 3], d proj / d mu [N, 3M, 3M] by autograd through the layer, the same by central differences
    of a TeamRTA of ``mode`` built here)."""
    N = len(mu)
    mu = mu.clone().requires_grad_(True)
    env = team_env(mode)  # held: the filter reads one deputy or a team off its env
    projected = SafetyLayer(safety_filter_of(env))(mu, {"position": states[..., :3], "velocity": states[..., 3:]})
    flat = projected.reshape(N, 3 * M)
    autograd = torch.stack([torch.autograd.grad(flat[:, i].sum(), mu, retain_graph=True)[0].reshape(N, 3 * M)
                            for i in range(3 * M)], 1)
    rta, columns = TeamRTA(mode), []
    for j in range(3 * M):
        step = torch.zeros(N, 3 * M, dtype=F64)
        step[:, j] = eps
        step = step.reshape(N, M, 3)
        columns.append(((rta(states, mu.detach() + step)["action"] - rta(states, mu.detach() - step)["action"])
                        / (2 * eps)).reshape(N, 3 * M))
    return projected.detach(), autograd, torch.stack(columns, -1)


@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_the_team_layer_is_the_team_filter_and_its_gradient_its_finite_differences(mode):
    states, mu = rows_active_states()
    projected, autograd, finite = jacobians(mode, states, mu)
    assert torch.allclose(projected, TeamRTA(mode)(states, mu)["action"], rtol=0, atol=1e-12)
    moved = torch.linalg.vector_norm(projected - mu, dim=-1) > 0.5
    assert moved[:3, 0].all() and not moved[:3, 1].any() and moved[3:].all()  # the rows active where meant
    assert torch.allclose(autograd, finite, atol=1e-6)
    eye = torch.eye(3 * M, dtype=F64).expand_as(autograd)
    assert (torch.linalg.matrix_norm(autograd - eye) > 0.5).all()  # a row takes a direction out: rank deficient
    assert (torch.linalg.matrix_rank(autograd) < 3 * M).all()
    # the free deputy of teams 0-2 keeps its own mean: its block is the identity
    assert torch.allclose(finite[:3, 3:, 3:], torch.eye(3, dtype=F64).expand(3, 3, 3), atol=1e-6)


def test_a_team_layer_run_samples_around_the_team_filters_projection_of_the_mean():
    learner = team_learner("layer")
    batch = collected(learner)
    with torch.no_grad():
        mu = learner.actor_net(batch[GROUP, "observation"])[..., :3]
    projected = TeamRTA("decentralized")(states_of(batch), mu.to(F64).reshape(-1, M, 3))["action"]
    assert torch.equal(batch[GROUP, "loc"], projected.reshape(mu.shape).to(torch.float32))
    assert (torch.linalg.vector_norm(batch[GROUP, "loc"] - mu, dim=-1) > 1e-3).float().mean() > 0.05  # rows active


# ---------------------------------------------------------------- through the entry point
@pytest.mark.integration
@pytest.mark.parametrize("way, options", [("replace", ["learn.penalty=0.1", "learn.penalty_kind=count"]),
                                          ("layer", ["learn.alias_penalty=0.1"])])
def test_a_team_run_of_each_way_trains_one_iteration(tmp_path, way, options):
    run_dir = tmp_path / way
    result = train_one_iteration("paper", run_dir, REPO, "team=2", "rta=on", f"learn={way}", *options)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "done: 64 steps, 1 iterations" in result.stdout
    checkpoint = load_checkpoint(run_dir)
    assert checkpoint["config"]["learn"]["way"] == way and checkpoint["num_deputies"] == M
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    assert ("loss/alias" in events.Tags()["scalars"]) == (way == "layer")
