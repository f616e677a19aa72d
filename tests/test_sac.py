"""SAC as the trainer's off-policy learner (``learn.learner=sac``, inspection/sac.py): the env receives the projected
sample, the actor's gradient crosses the QP (finite differences), the critic target is the hand formula, the config
refuses what SAC cannot run, and a run trains, checkpoints, resumes and evaluates through the entry points."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from torchrl.objectives import SACLoss

from inspection import CONFIG_DIR, schema
from inspection.checkpoint import load_checkpoint, load_policy
from inspection.collect import rollouts
from inspection.factory import Composition
from inspection.networks import SafetyLayer, action_box, mlp, policy_network
from inspection.rta.filter import InspectionRTA
from inspection.rta.transform import SafetyFilter
from inspection.sac import critic, critic_network, make_off_policy_learner, tanh_actor
from inspection.trainer import validate

F64 = torch.float64
FILTER = {"_target_": "inspection.rta.transform.SafetyFilter", "enabled": True}
SAC = {"lr": 3e-4, "batch_size": 32, "buffer_size": 1000, "updates_per_step": 1.0, "warmup_steps": 0, "tau": 0.005,
       "gamma": 0.9}
BOUNDARY = [10.5, 0.0, 0.0, -0.2, 0.0, 0.0]  # at the collision radius, closing in: thrust toward the chief is cut
FAR = [200.0, -300.0, 50.0, 0.0, 0.0, 0.0]  # no row near


def test_the_env_receives_the_projected_sample():
    """Collected the layer way: the action the env's filter is handed (``action_desired``) is an independent
    filter's projection of the actor's sample, which the env's filter then leaves as it is."""
    torch.manual_seed(0)
    env = Composition("all", env={"max_steps": 30}, transforms={"rta": FILTER}).build(8, seed=0)
    learner = make_off_policy_learner(env, policy_network("all"), critic_network("all"), OmegaConf.create(SAC),
                               OmegaConf.create({"way": "layer", "alias_penalty": 0.0}), "all")
    batch = next(rollouts(env, learner.sampling, 8 * 40, 8 * 40)).reshape(-1)
    state = torch.cat([batch["position"], batch["velocity"]], -1)
    proposed = batch["action_proposed"]
    projected = InspectionRTA()(state, proposed.to(F64))["action"]
    moved = torch.linalg.vector_norm(projected - proposed.to(F64), dim=-1) > 1e-3
    assert 0.02 < moved.float().mean() < 0.98  # interventions, and steps without
    assert torch.allclose(batch["action"].to(F64), projected, atol=1e-6)
    assert torch.allclose(batch["next", "action_desired"], projected, atol=1e-6)
    assert not batch["next", "rta_intervened"].any()  # nothing left for the env's filter: the sample was safe


# ---------------------------------------------------------------- the actor's gradient through the projection
def float64_loss(layer: SafetyLayer | None, seed: int = 0) -> tuple[torch.nn.Module, SACLoss]:
    torch.manual_seed(seed)
    actor_net, q = policy_network("none").double(), critic_network("none").double()
    with torch.no_grad():
        actor_net[-1].bias[3:] = -6.0  # a small std: the sample near tanh(loc), whose rows are known
        q[-1].weight.mul_(300.0)  # a critic whose slope in the action is felt through the projection
    loss = SACLoss(tanh_actor(actor_net, action_box(3).double()), critic(q, layer), loss_function="l2",
                   target_entropy=-3.0)
    return actor_net, loss


def actor_loss(loss: SACLoss, batch: TensorDict) -> torch.Tensor:
    torch.manual_seed(7)  # the same reparameterization noise at every evaluation
    return loss.actor_loss(batch)[0]


@pytest.mark.parametrize("where", ["active", "inactive"])
def test_the_actors_gradient_through_the_projection_is_finite_differences(where):
    N = 6
    state = torch.tensor([BOUNDARY if where == "active" else FAR], dtype=F64).repeat(N, 1)
    batch = TensorDict({"observation": torch.randn(N, 6, dtype=F64, generator=torch.Generator().manual_seed(1)),
                        "position": state[:, :3], "velocity": state[:, 3:]}, [N])
    actor_net, loss = float64_loss(SafetyLayer(SafetyFilter()))
    with torch.no_grad():
        actor_net[-1].bias[:3] = torch.tensor([-1.2, 0.1, -0.2], dtype=F64)  # toward the chief: rows cut it
    parameter = actor_net[-1].bias
    gradient = torch.autograd.grad(actor_loss(loss, batch), parameter)[0][:3]
    finite = []
    for j in range(3):
        with torch.no_grad():
            parameter[j] += 1e-6
            up = actor_loss(loss, batch).item()
            parameter[j] -= 2e-6
            down = actor_loss(loss, batch).item()
            parameter[j] += 1e-6
        finite.append((up - down) / 2e-6)
    assert torch.allclose(gradient, torch.tensor(finite, dtype=F64), rtol=1e-5, atol=1e-7)
    # against the same loss without the projection: where a row is active the gradient differs, else it is the same
    plain_net, plain = float64_loss(None)
    with torch.no_grad():
        plain_net.load_state_dict(actor_net.state_dict())
    unprojected = torch.autograd.grad(actor_loss(plain, batch), plain_net[-1].bias)[0][:3]
    if where == "active":
        assert (gradient - unprojected).abs().max() > 1e-2 * unprojected.abs().max()
    else:
        assert torch.allclose(gradient, unprojected, rtol=1e-7, atol=1e-10)


# ---------------------------------------------------------------- the critic target by hand
def hand_batch() -> TensorDict:
    """Four transitions: three at the collision radius closing in, one far from every row; the second terminated, the
    last truncated; the filter's state beside the observations."""
    N = 4
    state = torch.tensor([BOUNDARY, BOUNDARY, FAR, BOUNDARY], dtype=F64)
    g = torch.Generator().manual_seed(2)
    return TensorDict({
        "observation": torch.randn(N, 6, generator=g), "action": torch.tensor([[-0.9, 0.1, 0.0]]).repeat(N, 1),
        "position": state[:, :3], "velocity": state[:, 3:],
        "next": {"observation": torch.randn(N, 6, generator=g), "position": state[:, :3] + 1.0,
                 "velocity": state[:, 3:], "reward": torch.tensor([[0.5], [-1.0], [2.0], [0.1]]),
                 "terminated": torch.tensor([[False], [True], [False], [False]]),
                 "done": torch.tensor([[False], [True], [False], [True]])}}, [N])  # the last: truncated


def test_the_critic_target_is_the_hand_formula():
    """y = r + γ (1 − terminated) (min_i Q'_i(s', proj(a')) − α log π(a'|s')) on a hand-built batch, a' the actor's
    sample at s' (read where the critic is handed it), Q' the target critics' weights in a plain MLP, proj an
    independent filter, log π the tanh-Gaussian's density by hand; SACLoss reports max_i |Q_i(s, proj(a)) − y|."""
    torch.manual_seed(0)
    gamma = SAC["gamma"]
    batch = hand_batch()
    env = Composition("none", transforms={"rta": FILTER}).build(1, seed=0)
    actor_net = policy_network("none")
    loss = make_off_policy_learner(env, actor_net, critic_network("none"), OmegaConf.create(SAC),
                            OmegaConf.create({"way": "layer", "alias_penalty": 0.0}), "none").value_net
    handed = []
    hook = loss.qvalue_network.module.register_forward_pre_hook(lambda module, args: handed.append(args))
    loss(batch)
    hook.remove()
    next_action = handed[0][1].detach()  # the first call: the target's, at s'

    def q_value(params, observation, action, position, velocity) -> torch.Tensor:
        net = mlp(6 + 3, 1)
        for k in (0, 2, 4):
            net[k].weight.data, net[k].bias.data = (params["module", "network", str(k), name].detach().clone()
                                                    for name in ("weight", "bias"))
        projected = InspectionRTA()(torch.cat([position, velocity], -1), action.to(F64))["action"]
        return net(torch.cat([observation, projected.to(torch.float32)], -1)).squeeze(-1), projected

    nxt = batch["next"]
    targets = [q_value(loss.target_qvalue_network_params[i], nxt["observation"], next_action, nxt["position"],
                       nxt["velocity"]) for i in range(2)]
    assert (torch.linalg.vector_norm(targets[0][1] - next_action.to(F64), dim=-1) > 1e-3).any()  # a row cut a'
    with torch.no_grad():  # the actor's parameterization: loc and torchrl's NormalParamExtractor's scale
        loc, scale = NormalParamExtractor()(actor_net(nxt["observation"]))
    u = torch.atanh(next_action.to(F64))
    log_pi = (torch.distributions.Normal(loc.to(F64), scale.to(F64)).log_prob(u) - torch.log1p(-next_action.to(F64) ** 2)).sum(-1)
    alpha = math.exp(loss.log_alpha.item())
    min_q = torch.minimum(targets[0][0], targets[1][0]).to(F64)
    y = nxt["reward"].squeeze(-1).to(F64) + gamma * (~nxt["terminated"].squeeze(-1)).to(F64) * (min_q - alpha * log_pi)
    now = torch.stack([q_value(loss.qvalue_network_params[i], batch["observation"], batch["action"], batch["position"],
                               batch["velocity"])[0] for i in range(2)]).to(F64)
    expected = (now - y).abs().max(0).values
    assert torch.allclose(batch["td_error"].to(F64), expected, rtol=1e-4, atol=1e-4)


def test_the_checkpointed_buffer_is_oldest_first_and_goes_on_as_the_buffer_did():
    """A buffer of 5 after 7 writes holds writes 2..6; stored and extended into an empty buffer, its next write
    replaces write 2 (the oldest), as the original's does."""
    env = Composition("none").build(1, seed=0)
    make = lambda: make_off_policy_learner(env, policy_network("none"), critic_network("none"),  # noqa: E731
                                    OmegaConf.create({**SAC, "buffer_size": 5}),
                                    OmegaConf.create({"way": "env", "alias_penalty": 0.0}), "none")
    items = lambda ids: TensorDict({"observation": torch.tensor(ids, dtype=torch.float32)[:, None]}, [len(ids)])  # noqa: E731
    original, copy = make(), make()
    original.buffer.extend(items([0, 1, 2, 3]))
    original.buffer.extend(items([4, 5, 6]))
    stored = original.replay_state()
    assert stored["observation"].squeeze(-1).tolist() == [2, 3, 4, 5, 6]
    copy.restore_state({"replay": stored})
    for learner in (original, copy):
        learner.buffer.extend(items([7]))
    assert copy.replay_state()["observation"].squeeze(-1).tolist() == [3, 4, 5, 6, 7]
    assert original.replay_state()["observation"].squeeze(-1).tolist() == [3, 4, 5, 6, 7]


def test_sac_passes_the_config_with_env_and_layer():
    schema.register()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        for way in ("learn=env", "learn=layer"):
            cfg = validate(compose("train", overrides=["+obs=none", "learn.learner=sac", way, "rta=on"]))
            assert cfg.learn.learner == "sac" and cfg.sac.buffer_size == 100000 and cfg.sac.tau == 0.005


# ---------------------------------------------------------------- through the entry points
REPO = Path(__file__).resolve().parents[1]


def run_module(module: str, *args: str, status: int = 0) -> subprocess.CompletedProcess:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", module, *args], env=env, capture_output=True, text=True,
                            timeout=300, cwd=REPO)
    assert result.returncode == status, f"{module} exited {result.returncode}:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


@pytest.mark.integration
@pytest.mark.parametrize("overrides, line", [
    (["learn.learner=xyz"], "Invalid value 'xyz', expected one of [ppo, sac, td3]"),
    (["learn.learner=sac", "team=2"], "learn.learner=sac trains one deputy in one run with learn=env or layer, got team=2"),
    (["learn.learner=sac", "learn=replace", "rta=on"], "got team=none train.population=1 learn=replace"),
])
def test_a_bad_setting_is_one_line_and_status_2_before_any_work(tmp_path, overrides, line):
    refused(tmp_path, overrides, line)


def refused(tmp_path, overrides: list[str], line: str) -> None:
    """``inspection.train`` with ``overrides`` exits 2 with ``line`` as its one line and no run folder."""
    result = run_module("inspection.train", "+obs=none", *overrides, f"hydra.run.dir={tmp_path / 'run'}", status=2)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and line in lines[0], result.stderr
    assert not (tmp_path / "run").exists()


SMALL = ["+obs=none", "learn=layer", "learn.learner=sac", "rta=on", "learn.alias_penalty=0.1", "ppo.num_envs=8",
         "ppo.batch_size=128", "ppo.minibatch_size=128", "train.total_steps=384", "sac.warmup_steps=256",
         "sac.batch_size=32", "sac.updates_per_step=0.05", "train.checkpoint_every=1", "train.eval_episodes=1",
         "env.max_steps=12", "progress=false", "num_threads=1"]


@pytest.mark.integration
def test_a_sac_run_trains_stops_resumes_and_evaluates(tmp_path):
    run_dir = tmp_path / "sac"
    run_module("inspection.train", *SMALL, "train.stop_after_iterations=2", f"hydra.run.dir={run_dir}")
    stopped = load_checkpoint(run_dir)
    assert stopped["collected_steps"] == 256 and not stopped["finished"]
    assert stopped["replay"]["observation"].shape == (256, 6)
    updates = stopped["optimizer"]["state"][0]["step"].item()
    assert updates == math.ceil(128 * 0.05)  # the first iteration was warm-up: no update

    resumed = run_module("inspection.train", f"train.resume={run_dir}", "progress=false")
    assert "done: 384 steps, 3 iterations" in resumed.stderr + resumed.stdout
    done = load_checkpoint(run_dir)
    assert done["finished"] and done["config"]["learn"]["learner"] == "sac"
    assert torch.equal(done["replay"]["observation"][:256], stopped["replay"]["observation"])  # the buffer went on
    assert done["optimizer"]["state"][0]["step"].item() == updates + math.ceil(128 * 0.05)
    # the stored policy acts by the tanh-Gaussian's deterministic action, tanh(loc) in the ±1 N box
    network, observation = policy_network("none"), torch.randn(5, 6)
    network.load_state_dict(done["state_dict"])
    with torch.no_grad():
        assert torch.allclose(load_policy(run_dir)(observation), torch.tanh(network(observation)[:, :3]), atol=1e-6)

    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"loss/actor", "loss/critic", "loss/alpha", "loss/alias", "train/alpha", "train/entropy", "episode/reward",
            "episode/success", "perf/steps_per_s"} <= tags
    assert [e.step for e in events.Scalars("loss/actor")] == [256, 384]

    run_module("inspection.evaluate", f"run={run_dir}", "episodes=2", "max_steps=20", "figures=false", "export=false",
               "progress=false", f"hydra.run.dir={tmp_path / 'evaluate'}")
    results = json.loads((run_dir / "evaluation" / "metrics.json").read_text())["results"]
    assert set(results) == {"off", "on"}  # the filter off and on
