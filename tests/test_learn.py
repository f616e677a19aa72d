"""The ways to learn with the filter (conf/learn, docs/training.md#ways-to-learn-with-the-filter): ``replace`` stores
the executed action and its log-probability and takes the intervention penalty off the reward, ``layer``'s
projection has the filter's Jacobian (finite differences of an independent filter), the config refuses what the ways
cannot run, and a layer run trains, checkpoints and evaluates through the entry points."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from torch.distributions import Normal

from inspection import CONFIG_DIR, schema
from inspection.checkpoint import load_checkpoint
from inspection.collect import Replace, rollouts
from inspection.factory import Composition
from inspection.networks import SafetyLayer, SamplingPolicy, policy_network, value_network
from inspection.ppo import ppo_loss
from inspection.rta.filter import InspectionRTA
from inspection.rta.transform import SafetyFilter, safety_filter_of
from inspection.trainer import ConfigError, validate

F64 = torch.float64
FILTER = {"_target_": "inspection.rta.transform.SafetyFilter", "enabled": True}
ENVS, STEPS = 8, 40


def collected(make_policy):
    """One batch [ENVS, STEPS] of the filtered env driven by ``make_policy(SamplingPolicy)``, from fixed seeds."""
    torch.manual_seed(0)
    env = Composition("all", env={"max_steps": 30}, transforms={"rta": FILTER}).build(ENVS, seed=0)
    network = policy_network("all", init_log_std=-2.3)
    return next(rollouts(env, make_policy(SamplingPolicy(network)), ENVS * STEPS, ENVS * STEPS))


@pytest.fixture(scope="module")
def proposed_and_replaced():
    """The same episodes collected the ``env`` way (``action``: the proposal) and the ``replace`` way with the norm
    penalty c = 0.5: the env steps the executed action in both, so the trajectories agree step by step."""
    return collected(lambda sampling: sampling), collected(lambda sampling: Replace(sampling, 0.5, "norm"))


def test_replace_stores_the_executed_action_and_its_log_probability(proposed_and_replaced):
    proposed, replaced = proposed_and_replaced
    assert torch.equal(replaced["position"], proposed["position"])  # the same episodes
    state = torch.cat([proposed["position"], proposed["velocity"]], -1).reshape(-1, 6)
    u_des = proposed["action"].to(F64).reshape(-1, 3)
    filtered = InspectionRTA()(state, u_des)["action"].reshape(ENVS, STEPS, 3)
    # interventions by the CBF rows (not only the box's clip), and steps without any
    moved = torch.linalg.vector_norm(filtered - u_des.reshape(filtered.shape).clamp(-1, 1), dim=-1) > 1e-3
    assert 0.05 < moved.float().mean() < 0.95
    assert torch.equal(replaced["action"], filtered.to(torch.float32))
    normal = Normal(proposed["loc"], proposed["scale"])
    assert torch.allclose(replaced["action_log_prob"], normal.log_prob(filtered.to(torch.float32)).sum(-1), atol=1e-5)
    assert not torch.allclose(replaced["action_log_prob"][moved], proposed["action_log_prob"][moved])


@pytest.mark.parametrize("kind", ["norm", "count"])
def test_the_intervention_penalty_is_the_hand_value(proposed_and_replaced, kind):
    proposed, replaced = proposed_and_replaced
    state = torch.cat([proposed["position"], proposed["velocity"]], -1).reshape(-1, 6)
    u_des = proposed["action"].to(F64).reshape(-1, 3)
    distance = torch.linalg.vector_norm(InspectionRTA()(state, u_des)["action"] - u_des, dim=-1)
    term = distance if kind == "norm" else (distance > 0.01).to(F64)  # rta.intervention_tol: 0.01 N
    expected = proposed["next", "reward"].to(F64) - 0.5 * term.reshape(ENVS, STEPS, 1)
    if kind == "norm":
        got = replaced["next", "reward"]
    else:
        got = collected(lambda sampling: Replace(sampling, 0.5, "count"))["next", "reward"]
    assert term.sum() > 0
    assert torch.allclose(got.to(F64), expected, atol=1e-5)


# ---------------------------------------------------------------- layer
def jacobians(state: torch.Tensor, mu: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """d proj(mu) / d mu [N, 3, 3] by autograd through the layer, and by central differences of another filter."""
    layer = SafetyLayer(SafetyFilter())
    inputs = {"position": state[:, :3], "velocity": state[:, 3:]}
    mu = mu.clone().requires_grad_(True)
    projected = layer(mu, inputs)
    autograd = torch.stack([torch.autograd.grad(projected[:, i].sum(), mu, retain_graph=True)[0] for i in range(3)], 1)
    rta, columns = InspectionRTA(), []
    for j in range(3):
        step = torch.zeros_like(mu)
        step[:, j] = eps
        columns.append((rta(state, mu.detach() + step)["action"] - rta(state, mu.detach() - step)["action"]) / (2 * eps))
    return autograd, torch.stack(columns, -1)


def test_the_layers_gradient_is_the_filters_finite_differences_where_rows_are_active():
    # full thrust toward the chief at the collision boundary: the chief-collision row is active (tests/test_rta.py)
    g = torch.Generator().manual_seed(3)
    state = torch.tensor([[10.5, 0.0, 0.0, -0.2, 0.0, 0.0]], dtype=F64).repeat(6, 1)
    state[:, 3:] += 0.01 * torch.randn(6, 3, dtype=F64, generator=g)
    mu = torch.tensor([[-0.8, 0.1, -0.2]], dtype=F64) + 0.1 * torch.randn(6, 3, dtype=F64, generator=g)
    autograd, finite = jacobians(state, mu)
    assert torch.allclose(autograd, finite, atol=1e-6)
    eye = torch.eye(3, dtype=F64).expand_as(autograd)
    assert (torch.linalg.matrix_norm(autograd - eye) > 0.5).all()  # a row takes a direction out: rank deficient
    assert (torch.linalg.matrix_rank(autograd) < 3).all()
    # I - G_a^T (G_a G_a^T)^-1 G_a (docs/training.md): an orthogonal projector, symmetric and idempotent
    assert torch.allclose(autograd, autograd.transpose(1, 2), atol=1e-9)
    assert torch.allclose(autograd @ autograd, autograd, atol=1e-9)


def test_the_layers_gradient_is_the_identity_where_no_row_is_active():
    g = torch.Generator().manual_seed(4)
    state = torch.tensor([[200.0, -300.0, 50.0, 0.0, 0.0, 0.0]], dtype=F64).repeat(6, 1)
    mu = 0.3 * torch.randn(6, 3, dtype=F64, generator=g)
    autograd, finite = jacobians(state, mu)
    assert torch.allclose(finite, torch.eye(3, dtype=F64).expand_as(finite), atol=1e-6)
    assert torch.allclose(autograd, finite, atol=1e-6)


def test_layer_samples_around_the_projected_mean_and_its_loss_starts_at_ratio_one():
    """Collection's ``loc`` is the filter's projection of the network's mean (an independent filter's), and the loss
    at the collecting weights recomputes it: ratio 1, KL 0 on every sample."""
    torch.manual_seed(0)
    env = Composition("all", env={"max_steps": 30}, transforms={"rta": FILTER}).build(ENVS, seed=0)
    network = policy_network("all", init_log_std=-2.3)
    layer = SafetyLayer(safety_filter_of(env))
    batch = next(rollouts(env, SamplingPolicy(network, layer=layer), ENVS * STEPS, ENVS * STEPS)).reshape(-1)
    with torch.no_grad():
        mu = network(batch["observation"])[:, :3]
    state = torch.cat([batch["position"], batch["velocity"]], -1)
    projected = InspectionRTA()(state, mu.to(F64))["action"].to(torch.float32)
    assert torch.equal(batch["loc"], projected)
    assert (torch.linalg.vector_norm(projected - mu, dim=-1) > 1e-3).float().mean() > 0.05  # rows active
    zeros = torch.zeros(batch.numel(), 1)
    inputs = {**{key: batch[key] for key in ("observation", "action", "action_log_prob", "loc", "scale", "position",
                                             "velocity")}, "advantage": zeros, "value_target": zeros,
              "state_value": zeros}
    _, stats = ppo_loss(network, value_network("all"), inputs, compose_train("+obs=all").ppo, 0.0, layer=layer)
    assert stats["kl"].item() < 1e-9 and stats["clip_fraction"].item() == 0.0


def test_the_aliasing_penalty_is_the_hand_value():
    torch.manual_seed(0)
    network = policy_network("none", init_log_std=-1.0)
    with torch.no_grad():
        network[-1].bias[:3] = torch.tensor([-0.9, 0.0, 0.0])  # toward the chief
    N = 16
    state = torch.tensor([[10.5, 0.0, 0.0, -0.2, 0.0, 0.0]], dtype=F64).repeat(N, 1)
    state[N // 2:, :3] = torch.tensor([200.0, -300.0, 50.0], dtype=F64)  # half of them with no row active
    state[N // 2:, 3:] = 0.0
    observation = torch.randn(N, 6)
    loc = network(observation)[:, :3].detach()
    projected = InspectionRTA()(state, loc.to(F64))["action"]
    expected = ((loc.to(F64) - projected) ** 2).sum(-1).mean()
    assert expected > 0.1
    batch = {"observation": observation, "action": loc, "action_log_prob": torch.zeros(N), "loc": loc,
             "scale": torch.ones(N, 3), "advantage": torch.zeros(N, 1), "value_target": torch.zeros(N, 1),
             "state_value": torch.zeros(N, 1), "position": state[:, :3], "velocity": state[:, 3:]}
    ppo, value_net = compose_train("+obs=none").ppo, value_network("none")
    plain, plain_stats = ppo_loss(network, value_net, batch, ppo, 0.0, layer=SafetyLayer(SafetyFilter()))
    loss, stats = ppo_loss(network, value_net, batch, ppo, 0.0, layer=SafetyLayer(SafetyFilter(), alias_penalty=2.0))
    assert "alias" not in plain_stats
    assert abs(stats["alias"].item() - expected.item()) < 1e-5
    assert abs((loss - plain).item() - 2.0 * expected.item()) < 1e-4


# ---------------------------------------------------------------- the config
def compose_train(*overrides: str):
    schema.register()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("train", overrides=list(overrides))


@pytest.mark.parametrize("overrides, line", [
    (["learn=replace"], "learn.way=replace learns through the env's safety filter, but rta=off: add rta=on"),
    (["learn=layer"], "learn.way=layer learns through the env's safety filter, but rta=off: add rta=on"),
    (["learn=replace", "rta=on", "train.population=2"], "learn.way=replace trains one run at a time"),
    (["learn.penalty=0.1", "rta=on"], "learn.penalty=0.1 is the replace way's, but learn.way=env: add learn=replace"),
    (["learn=replace", "rta=on", "learn.penalty=-1"], "learn.penalty"),
    (["env=sixdof", "team='2'", "rta=on", "rta.mode=centralized"], "a team of 6-DOF deputies is filtered decentralized"),
])
def test_the_config_refuses_what_a_way_cannot_run(overrides, line):
    with pytest.raises(ConfigError, match=line.replace(".", r"\.").replace("(", r"\(")):
        validate(compose_train("+obs=all", *overrides))


def test_the_filtered_ways_pass_with_the_filter_on():
    for way in ("replace", "layer"):
        for team in ("team=none", "team='2'"):
            assert validate(compose_train("+obs=all", f"learn={way}", "rta=on", team)).learn.way == way


# ---------------------------------------------------------------- through the entry points
def run_module(module: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", module, *args], env=env, capture_output=True, text=True,
                            timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert result.returncode == 0, f"{module} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


SMALL = ["ppo.num_envs=8", "ppo.batch_size=256", "ppo.minibatch_size=128", "ppo.epochs=2", "train.total_steps=256",
         "train.eval_episodes=1", "env.max_steps=50", "progress=false", "num_threads=1"]


@pytest.mark.integration
@pytest.mark.parametrize("way, options", [("layer", ["learn.alias_penalty=0.1"]),
                                          ("replace", ["learn.penalty=0.1", "learn.penalty_kind=count"])])
def test_a_run_of_each_way_trains_checkpoints_and_evaluates(tmp_path, way, options):
    run_dir = tmp_path / way
    trained = run_module("inspection.train", "+obs=all", "rta=on", f"learn={way}", *options, "ppo=fast", *SMALL,
                         f"hydra.run.dir={run_dir}")
    assert "done: 256 steps, 1 iterations" in trained.stdout
    checkpoint = load_checkpoint(run_dir)
    assert checkpoint["config"]["learn"]["way"] == way
    # the stored composition holds the filter: for layer its replay is the layer policy, proj(mu) (a projection)
    assert checkpoint["composition"]["transforms"]["rta"]["enabled"]
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    assert ("loss/alias" in events.Tags()["scalars"]) == (way == "layer")
    run_module("inspection.evaluate", f"run={run_dir}", "episodes=2", "max_steps=20", "figures=false", "export=false",
               "progress=false", f"hydra.run.dir={tmp_path / 'evaluate'}")
    assert (run_dir / "evaluation" / "metrics.json").is_file()
