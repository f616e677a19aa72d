"""TD3 as a setting of the off-policy learner (``learn.learner=td3``, inspection/sac.py): the env receives the projected
noisy action, the critic target is the hand formula (target policy smoothing clipped, the min of the twin target
critics, the target actor), the actor and the targets move every ``sac.policy_delay`` critic steps, the config refuses
what TD3 cannot run, and a run trains, checkpoints, resumes and evaluates through the entry points."""

from __future__ import annotations

import json
import math

import pytest
import torch
from omegaconf import OmegaConf
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from inspection.checkpoint import load_checkpoint, load_policy
from inspection.collect import rollouts
from inspection.factory import Composition
from inspection.networks import mlp, policy_network
from inspection.rta.filter import InspectionRTA
from inspection.sac import critic_network, make_off_policy_learner, off_policy_update, transitions
import test_sac
from test_sac import FILTER, hand_batch, refused, run_module

F64 = torch.float64
TD3 = {"lr": 3e-4, "batch_size": 32, "buffer_size": 1000, "updates_per_step": 1.0, "warmup_steps": 0, "tau": 0.005,
       "gamma": 0.9, "exploration_noise": 0.1, "policy_noise": 0.2, "noise_clip": 0.5, "policy_delay": 2}


def td3(env, obs: str, way: str = "layer", **settings):
    return make_off_policy_learner(env, policy_network(obs), critic_network(obs), OmegaConf.create({**TD3, **settings}),
                                   OmegaConf.create({"way": way, "alias_penalty": 0.0, "learner": "td3"}), obs)


def mean_action(network: torch.nn.Module, observation: torch.Tensor) -> torch.Tensor:
    """The deterministic action box·tanh(loc) of a policy MLP, the box ±1 N."""
    with torch.no_grad():
        return torch.tanh(network(observation)[..., :3])


def test_the_env_receives_the_projection_of_the_noisy_deterministic_action():
    """Collected the layer way: the proposal is tanh(loc) plus N(0, 0.1²) noise clipped to the box (the noise's std
    from the samples), and the action the env's filter is handed is an independent filter's projection of it, which
    the env's filter then leaves as it is."""
    torch.manual_seed(0)
    env = Composition("all", env={"max_steps": 30}, transforms={"rta": FILTER}).build(8, seed=0)
    learner = td3(env, "all")
    batch = next(rollouts(env, learner.sampling, 8 * 40, 8 * 40)).reshape(-1)
    proposed = batch["action_proposed"]
    noise = proposed - mean_action(learner.actor_net, batch["observation"])
    inside = proposed.abs() < 1.0  # not clipped to the box
    assert inside.float().mean() > 0.9 and abs(noise[inside].std().item() - 0.1) < 0.01
    state = torch.cat([batch["position"], batch["velocity"]], -1)
    projected = InspectionRTA()(state, proposed.to(F64))["action"]
    moved = torch.linalg.vector_norm(projected - proposed.to(F64), dim=-1) > 1e-3
    assert 0.02 < moved.float().mean() < 0.98  # interventions, and steps without
    assert torch.allclose(batch["action"].to(F64), projected, atol=1e-6)
    assert torch.allclose(batch["next", "action_desired"], projected, atol=1e-6)
    assert not batch["next", "rta_intervened"].any()


# ---------------------------------------------------------------- the critic target by hand
def hand_mlp(params, prefix: tuple, sizes: tuple[int, int]) -> torch.nn.Sequential:
    """A plain MLP holding the weights of a loss module's parameters under ``prefix``."""
    net = mlp(*sizes)
    for k in (0, 2, 4):
        net[k].weight.data, net[k].bias.data = (params[(*prefix, str(k), name)].detach().clone()
                                                for name in ("weight", "bias"))
    return net


def test_the_critic_target_is_the_hand_formula():
    """y = r + γ (1 − terminated) min_i Q'_i(s', proj(clip(μ'(s') + clip(ε, ±c), ±1))), ε ~ N(0, σ²) the loss's own draw
    (its first after the seed), μ' the target actor (moved off the actor), Q'_i the target critics (moved off the
    critics), proj an independent filter: TD3Loss's target_value, and its pred_value Q_i(s, proj(a))."""
    torch.manual_seed(0)
    N, gamma, sigma, c = 4, TD3["gamma"], 0.6, 0.3
    batch = hand_batch()
    env = Composition("none", transforms={"rta": FILTER}).build(1, seed=0)
    loss = td3(env, "none", policy_noise=sigma, noise_clip=c).value_net
    with torch.no_grad():  # targets unlike the online networks: a target read from the wrong one fails
        loss.target_actor_network_params["module", "network", "4", "bias"][:3] = torch.tensor([-1.5, 0.1, -0.2])
        for params in loss.target_qvalue_network_params.values(True, True):
            params.add_(0.05 * torch.randn_like(params))
    for name, params in (("actor", loss.actor_network_params), ("qvalue", loss.qvalue_network_params)):
        target = getattr(loss, f"target_{name}_network_params")  # networks of their own, not views of the online ones
        assert any(not torch.equal(params[k], target[k]) for k in params.keys(True, True))
    torch.manual_seed(5)
    out = loss(batch)
    torch.manual_seed(5)
    raw = torch.randn(N, 3) * sigma
    epsilon = raw.clamp(-c, c)
    nxt = batch["next"]
    with torch.no_grad():
        target_actor = hand_mlp(loss.target_actor_network_params, ("module", "network"), (6, 6))
        next_action = (mean_action(target_actor, nxt["observation"]) + epsilon).clamp(-1.0, 1.0)

        def q(params, i, observation, action, where) -> tuple[torch.Tensor, torch.Tensor]:
            projected = InspectionRTA()(torch.cat([where["position"], where["velocity"]], -1), action.to(F64))["action"]
            net = hand_mlp(params[i], ("module", "network"), (9, 1))
            return net(torch.cat([observation, projected.to(torch.float32)], -1)).squeeze(-1), projected

        targets = [q(loss.target_qvalue_network_params, i, nxt["observation"], next_action, nxt) for i in range(2)]
        now = torch.stack([q(loss.qvalue_network_params, i, batch["observation"], batch["action"], batch)[0]
                           for i in range(2)])
    assert (raw.abs() > c).any() and (raw.abs() < c).any()  # the smoothing noise clipped, and not everywhere
    assert ((mean_action(target_actor, nxt["observation"]) + epsilon).abs() > 1.0).any()  # the box clips a'
    assert (torch.linalg.vector_norm(targets[0][1] - next_action.to(F64), dim=-1) > 1e-3).any()  # a row cut a'
    assert (targets[0][0] - targets[1][0]).abs().min() > 1e-4  # the min picks
    min_q = torch.minimum(targets[0][0], targets[1][0])
    y = nxt["reward"].squeeze(-1) + gamma * (~nxt["terminated"].squeeze(-1)).float() * min_q
    assert torch.allclose(out["target_value"], y, rtol=1e-5, atol=1e-5)
    assert torch.allclose(out["pred_value"], now, rtol=1e-5, atol=1e-5)
    assert torch.allclose(batch["td_error"], ((now - y) ** 2).max(0).values, rtol=1e-4, atol=1e-5)


def test_one_action_read_by_both_critics_is_projected_once_and_a_changed_one_again(monkeypatch):
    """TD3's loss on a batch: outside autograd the twin critics read views of the buffer's and of the smoothed target
    action (two QPs, not four); the same loss with every call projected anew gives the same losses bit for bit; an
    action written in place (new values in the same memory) and another one are projected again, against an
    independent filter."""
    torch.manual_seed(0)
    env = Composition("none", transforms={"rta": FILTER}).build(1, seed=0)
    learner = td3(env, "none")
    calls = []
    project = type(learner.layer.filter).project
    monkeypatch.setattr(type(learner.layer.filter), "project",
                        lambda self, inputs, u: calls.append(u.requires_grad) or project(self, inputs, u))
    batch = hand_batch()
    torch.manual_seed(1)
    memo = learner.value_net(batch.clone())
    assert calls.count(False) == 2, calls
    q = learner.value_net.qvalue_network.module
    monkeypatch.setattr(type(q), "_projected", lambda self, a, state: self.layer(a, dict(zip(self.layer.keys, state))))
    torch.manual_seed(1)
    fresh = learner.value_net(batch.clone())
    assert calls.count(False) == 6
    for key in ("loss_actor", "loss_qvalue", "target_value", "pred_value"):
        assert torch.equal(memo[key], fresh[key]), key
    monkeypatch.undo()
    state = (batch["position"], batch["velocity"])
    ref = lambda a: InspectionRTA()(torch.cat(state, -1), a.to(F64))["action"].to(a.dtype)  # noqa: E731
    action = batch["action"].clone()
    first = q._projected(action, state)
    assert q._projected(action, state) is first and q._projected(action.clone(), state) is first  # equal values
    action[:, 0] = 0.9  # in place: the projection of what the action now holds
    assert torch.allclose(q._projected(action, state), ref(action), atol=1e-6)
    assert not torch.allclose(ref(action), first, atol=1e-3)
    other = torch.tensor([[0.0, 0.0, -1.0]]).repeat(4, 1)
    assert torch.allclose(q._projected(other.clone(), state), ref(other), atol=1e-6)


def test_the_actor_and_the_targets_move_every_policy_delay_critic_steps():
    """policy_delay=3, five updates: the critics step five times, the actor and the target networks at the first and
    the fourth (critic steps 0 and 3 before them), unchanged by the steps between."""
    torch.manual_seed(0)
    env = Composition("none", env={"max_steps": 30}, transforms={"rta": FILTER}).build(8, seed=0)
    learner = td3(env, "none", way="env", policy_delay=3)
    learner.buffer.extend(transitions(next(rollouts(env, learner.sampling, 8 * 8, 8 * 8)), None))
    targets = [learner.value_net.target_actor_network_params.exclude(("module", "box")),  # the box: a constant
               learner.value_net.target_qvalue_network_params]
    snapshot = lambda: [p.detach().clone() for p in (*learner.actor_net.parameters(),  # noqa: E731
                                                     *(v for t in targets for v in t.values(True, True)))]
    moved = []
    for _ in range(5):
        before = snapshot()
        off_policy_update(learner)
        moved.append(all(not torch.equal(a, b) for a, b in zip(before, snapshot())))
        assert moved[-1] or all(torch.equal(a, b) for a, b in zip(before, snapshot()))
    assert moved == [True, False, False, True, False]
    steps = [state["step"].item() for state in learner.optimizer.state_dict()["state"].values()]
    assert steps == [2.0] * 6 + [5.0] * 6  # Adam: the actor's six tensors, then the critics'


@pytest.mark.integration
@pytest.mark.parametrize("overrides, line", [
    (["learn.learner=td3", "team=2"], "learn.learner=td3 trains one deputy in one run with learn=env or layer, got team=2"),
    (["learn.learner=td3", "learn=replace", "rta=on"], "got team=none train.population=1 learn=replace"),
    (["learn.learner=td3", "sac.policy_delay=0"], "sac.policy_delay must be >= 1, got 0"),
    (["learn.learner=td3", "sac.noise_clip=-0.5"], "sac.noise_clip must be >= 0 and <= 10, got -0.5"),
])
def test_a_bad_setting_is_one_line_and_status_2_before_any_work(tmp_path, overrides, line):
    refused(tmp_path, overrides, line)


SMALL = [{"learn.learner=sac": "learn.learner=td3"}.get(override, override) for override in test_sac.SMALL]


@pytest.mark.integration
def test_a_td3_run_trains_stops_resumes_and_evaluates(tmp_path):
    """Iteration 1 is warm-up; 2 and 3 take ⌈128·0.05⌉ = 7 critic steps each, the actor one every 2nd critic step
    counted over the run: 4 by the stop (critic steps 0, 2, 4, 6), 3 more after the resume (8, 10, 12)."""
    run_dir, critic_steps = tmp_path / "td3", math.ceil(128 * 0.05)
    run_module("inspection.train", *SMALL, "train.stop_after_iterations=2", f"hydra.run.dir={run_dir}")
    stopped = load_checkpoint(run_dir)
    assert stopped["collected_steps"] == 256 and not stopped["finished"]
    assert stopped["replay"]["observation"].shape == (256, 6)
    steps = lambda checkpoint: [s["step"].item() for s in checkpoint["optimizer"]["state"].values()]  # noqa: E731
    assert steps(stopped) == [4] * 6 + [critic_steps] * 6  # the actor's tensors, then the critics'

    resumed = run_module("inspection.train", f"train.resume={run_dir}", "progress=false")
    assert "done: 384 steps, 3 iterations" in resumed.stderr + resumed.stdout
    done = load_checkpoint(run_dir)
    assert done["finished"] and done["config"]["learn"]["learner"] == "td3"
    assert torch.equal(done["replay"]["observation"][:256], stopped["replay"]["observation"])  # the buffer went on
    assert steps(done) == [7] * 6 + [2 * critic_steps] * 6
    # the stored policy acts by the deterministic action tanh(loc) in the ±1 N box
    network, observation = policy_network("none"), torch.randn(5, 6)
    network.load_state_dict(done["state_dict"])
    assert torch.allclose(load_policy(run_dir)(observation), mean_action(network, observation), atol=1e-6)

    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"loss/actor", "loss/critic", "loss/alias", "episode/reward", "perf/steps_per_s", "train/updates"} <= tags
    assert not {"loss/alpha", "train/alpha"} & tags
    assert [e.step for e in events.Scalars("loss/actor")] == [256, 384]

    run_module("inspection.evaluate", f"run={run_dir}", "episodes=2", "max_steps=20", "figures=false", "export=false",
               "progress=false", f"hydra.run.dir={tmp_path / 'evaluate'}")
    results = json.loads((run_dir / "evaluation" / "metrics.json").read_text())["results"]
    assert set(results) == {"off", "on"}
