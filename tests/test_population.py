"""Populations (inspection.population): the stacked parts against their per-member references (each member's own
nn.Sequential, torch's Adam and clip_grad_norm_, inspection.ppo.ppo_loss on the member's own networks, torchrl's
GAE, separate act3 scales), a member that diverges alone, and the Hydra entry point: member folders a separate
run's tools read unchanged, resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from torchrl.objectives.value import GAE

from inspection import CONFIG_DIR, population, schema
from inspection.checkpoint import find_runs, load_checkpoint
from inspection.collect import rollouts
from inspection.task import ACT3_SCALE_PERIOD, AdaptiveDeltaVScale
from inspection.networks import policy_network, value_network, value_operator
from inspection.ppo import MINIBATCH_KEYS, ppo_loss
from inspection.stacked import MemberView, Stacked, StackedAdam, StackedMLP, clip_grad_norms
from inspection.trainer import OneDeputy

REPO = Path(__file__).resolve().parents[1]
QUIET = ["progress=false", "num_threads=1"]


BARE = {"seed": 0, "env": {}, "transforms": {}, "learn": {"way": "env"}}  # a hand-made config: the paper env


def members(K=3, obs="all", seed=0):
    torch.manual_seed(seed)
    return [policy_network(obs, init_log_std=-1.0) for _ in range(K)], [value_network(obs) for _ in range(K)]


# ------------------------------------------------------------------ the stacked parts
def test_a_stacked_mlp_gives_each_member_its_own_networks_outputs():
    actors, _ = members()
    stacked = Stacked(actors)
    x = torch.randn(3, 17, 11)
    out = stacked(x)
    for k, actor in enumerate(actors):
        torch.testing.assert_close(out[k], actor(x[k]), rtol=1e-5, atol=1e-6)
        assert stacked.member_state_dict(k).keys() == actor.state_dict().keys()
        for name, tensor in actor.state_dict().items():
            assert torch.equal(stacked.member_state_dict(k)[name], tensor)
    view = MemberView(stacked)  # an env of 3 blocks of 5 envs, T = 4 steps
    y = torch.randn(15, 4, 11)
    torch.testing.assert_close(view(y)[5:10], actors[1](y[5:10]), rtol=1e-5, atol=1e-6)


def test_stacked_adam_and_clipping_follow_torchs_adam_member_by_member():
    actors, critics = members(K=3)
    stacked_a, stacked_c = StackedMLP(actors), StackedMLP(critics)
    parameters = stacked_a.ordered_parameters() + stacked_c.ordered_parameters()
    lr = torch.tensor([1e-3, 3e-4, 1e-2])
    adam = StackedAdam(parameters, lr)
    references = [torch.optim.Adam(list(a.parameters()) + list(c.parameters()), lr=float(r))
                  for a, c, r in zip(actors, critics, lr)]
    alive = torch.tensor([True, True, False])  # member 2 stopped: it must not move
    frozen = [p[2].clone() for p in parameters]
    max_norm = torch.tensor([0.5, 1e9, 0.5])
    g = torch.Generator().manual_seed(1)
    for _ in range(5):
        grads = [torch.randn(p.shape, generator=g) for p in parameters]
        for p, grad in zip(parameters, grads):
            p.grad = grad.clone()
        norms = clip_grad_norms(parameters, max_norm)
        adam.step(alive)
        for k in (0, 1):
            own = list(actors[k].parameters()) + list(critics[k].parameters())
            for p, grad in zip(own, grads):
                p.grad = grad[k].clone()
            norm = torch.nn.utils.clip_grad_norm_(own, float(max_norm[k]))
            torch.testing.assert_close(norms[k], norm)
            references[k].step()
    for k in (0, 1):
        own = list(actors[k].parameters()) + list(critics[k].parameters())
        for p, mine in zip(own, parameters):
            torch.testing.assert_close(mine[k], p, rtol=1e-5, atol=1e-7)
        state = adam.member_state_dict(k)  # torch's format: a fresh torch Adam takes it and goes on the same way
        reference = references[k].state_dict()
        assert state["param_groups"][0].keys() == reference["param_groups"][0].keys()
        fresh = torch.optim.Adam(own, lr=0.5)
        fresh.load_state_dict(state)
        assert fresh.param_groups[0]["lr"] == pytest.approx(float(lr[k]))
        for i, entry in reference["state"].items():
            assert float(state["state"][i]["step"]) == float(entry["step"]) == 5
            torch.testing.assert_close(state["state"][i]["exp_avg_sq"], entry["exp_avg_sq"], rtol=1e-5, atol=1e-12)
    for p, before in zip(parameters, frozen):
        assert torch.equal(p[2], before)


def test_each_member_counts_its_own_adam_steps_like_torchs_adam_run_on_it_alone():
    """Member 1 sits out step 3 and goes on, member 2 stops after step 2: each member's weights and Adam state
    (step count, moments) are those of a torch.optim.Adam stepped on that member alone, only when it ran."""
    actors, critics = members(K=3)
    stacked_a, stacked_c = StackedMLP(actors), StackedMLP(critics)
    parameters = stacked_a.ordered_parameters() + stacked_c.ordered_parameters()
    lr = torch.tensor([1e-2, 3e-3, 1e-2])
    adam = StackedAdam(parameters, lr)
    own = [list(a.parameters()) + list(c.parameters()) for a, c in zip(actors, critics)]
    references = [torch.optim.Adam(p, lr=float(r)) for p, r in zip(own, lr)]
    runs = torch.tensor([[True, True, True], [True, True, True], [True, False, False],
                         [True, True, False], [True, True, False], [True, True, False]])
    g = torch.Generator().manual_seed(4)
    for alive in runs:
        grads = [torch.randn(p.shape, generator=g) for p in parameters]
        for p, grad in zip(parameters, grads):
            p.grad = grad.clone()
        adam.step(alive)
        for k in alive.nonzero()[:, 0].tolist():
            for p, grad in zip(own[k], grads):
                p.grad = grad[k].clone()
            references[k].step()
    for k, ran in enumerate(runs.sum(0).tolist()):
        for p, mine in zip(own[k], parameters):
            torch.testing.assert_close(mine[k], p, rtol=1e-5, atol=1e-7)
        state, reference = adam.member_state_dict(k), references[k].state_dict()
        for i, entry in reference["state"].items():
            assert float(state["state"][i]["step"]) == float(entry["step"]) == ran, (k, i)
            torch.testing.assert_close(state["state"][i]["exp_avg"], entry["exp_avg"], rtol=1e-5, atol=1e-12)
            torch.testing.assert_close(state["state"][i]["exp_avg_sq"], entry["exp_avg_sq"], rtol=1e-5, atol=1e-12)
    assert runs.sum(0).tolist() == [6, 5, 2]


def test_the_population_loss_gives_each_member_the_gradient_of_its_own_loss():
    """ppo_loss(members=True) on stacked networks against ppo_loss of each member's own networks on its rows,
    per-member clip epsilon and KL coefficients (the grid's forms)."""
    K, N = 3, 64
    actors, critics = members(K)
    stacked_a, stacked_c = StackedMLP(actors), StackedMLP(critics)
    g = torch.Generator().manual_seed(2)
    batch = {"observation": torch.randn(K, N, 11, generator=g), "action": torch.randn(K, N, 3, generator=g),
             "action_log_prob": torch.randn(K, N, generator=g) - 3, "advantage": torch.randn(K, N, 1, generator=g),
             "value_target": 5 * torch.randn(K, N, 1, generator=g), "state_value": torch.randn(K, N, 1, generator=g),
             "loc": 0.3 * torch.randn(K, N, 3, generator=g), "scale": torch.rand(K, N, 3, generator=g) + 0.2}
    assert set(batch) == set(MINIBATCH_KEYS)
    epsilon, kl_coeff = torch.tensor([0.1, 0.3, 0.5]), torch.tensor([0.2, 1.0, 5.0])
    base = dict(critic_coeff=1.0, value_clip=10.0, value_clip_style="rllib", normalize_advantage=True)
    loss, stats = ppo_loss(stacked_a, stacked_c, batch, SimpleNamespace(clip_epsilon=epsilon, entropy_coeff=0.0, **base),
                           kl_coeff, exclude_dims=(0,), members=True)
    loss.sum().backward()
    grads = [p.grad for p in stacked_a.ordered_parameters()]
    for k in range(K):
        own_loss, own_stats = ppo_loss(actors[k], critics[k], {key: v[k] for key, v in batch.items()},
                                       SimpleNamespace(clip_epsilon=float(epsilon[k]), entropy_coeff=0.0, **base),
                                       float(kl_coeff[k]))
        torch.testing.assert_close(loss[k], own_loss, rtol=1e-5, atol=1e-6)
        for key in ("objective", "critic", "kl", "clip_fraction", "value_clip_fraction"):
            torch.testing.assert_close(stats[key][k], own_stats[key], rtol=1e-5, atol=1e-6)
        own_loss.backward()
        for mine, p in zip(grads, actors[k].parameters()):
            torch.testing.assert_close(mine[k], p.grad, rtol=1e-4, atol=1e-6)


def test_population_advantages_are_torchrls_gae_with_each_members_critic():
    built = [population.Member(f"seed-{s}", s, None, None, Path(".")) for s in (0, 1)]
    cfg = OmegaConf.create({**BARE, "obs": {"variant": "all", "sun_angle_obs": "wrapped"},
                            "train": {"population_key": None, "population_values": []},
                            "ppo": {"num_envs": 4, "clip_epsilon": 0.3, "entropy_coeff": 0.0, "lr": 1e-3,
                                    "kl_coeff": 0.2, "kl_target": 0.01, "max_grad_norm": None, "gamma": 0.99,
                                    "gae_lambda": 0.95, "init_log_std": 0.0}})
    for member in built:
        member.cfg = cfg
    pop = population.build(cfg, OneDeputy, torch.device("cpu"), built)
    data = next(rollouts(pop.env, pop.sampling, 8 * 50, 8 * 50))  # [8, 50]: long enough for some episodes to end
    population.advantages(pop, data)
    for k in (0, 1):
        critic = value_network("all")
        critic.load_state_dict(pop.critic.member_state_dict(k))
        block = data[4 * k:4 * (k + 1)].exclude("advantage", "value_target", "state_value")
        GAE(gamma=0.99, lmbda=0.95, value_network=value_operator(critic), average_gae=False)(block)
        for key in ("state_value", "advantage", "value_target"):
            torch.testing.assert_close(data[4 * k:4 * (k + 1)][key], block[key], rtol=1e-5, atol=1e-5)


def test_a_grouped_act3_scale_adapts_each_block_as_a_separate_env_would():
    grouped = AdaptiveDeltaVScale(groups=2)
    separate = [AdaptiveDeltaVScale() for _ in range(2)]
    g = torch.Generator().manual_seed(3)
    for _ in range(3 * ACT3_SCALE_PERIOD // 4):
        done = torch.rand(8, 1, generator=g) < 0.05
        inspected = torch.cat([torch.full((4, 1), 95), torch.full((4, 1), 50)])  # block 0 inspects, block 1 not
        grouped.update(done, inspected, 8)
        for k, scale in enumerate(separate):
            scale.update(done[4 * k:4 * (k + 1)], inspected[4 * k:4 * (k + 1)], 4)
    for k, scale in enumerate(separate):
        for key, value in scale.state_dict().items():
            assert torch.equal(torch.as_tensor(grouped.state_dict(k)[key]), torch.as_tensor(value)), key
    assert grouped.scale[0] > grouped.scale[1]  # the blocks adapted apart
    assert torch.equal(grouped.per_env(8)[:4, 0], grouped.scale[0].expand(4))


def test_a_member_whose_update_is_not_finite_stops_alone():
    cfg = OmegaConf.create({**BARE, "obs": {"variant": "none", "sun_angle_obs": "wrapped"},
                            "train": {"population_key": None, "population_values": []},
                            "ppo": {"num_envs": 8, "clip_epsilon": 0.3, "entropy_coeff": 0.0, "lr": 1e-3,
                                    "kl_coeff": 0.2, "kl_target": 0.01, "max_grad_norm": 0.5, "gamma": 0.99,
                                    "gae_lambda": 0.95, "init_log_std": 0.0, "epochs": 2, "minibatch_size": 64,
                                    "critic_coeff": 1.0, "value_clip": 10.0, "value_clip_style": "rllib",
                                    "normalize_advantage": True}})
    built = [population.Member(f"seed-{s}", s, None, cfg, Path(".")) for s in (0, 1)]
    pop = population.build(cfg, OneDeputy, torch.device("cpu"), built)
    data = next(rollouts(pop.env, pop.sampling, 16 * 16, 16 * 16))
    population.advantages(pop, data)
    data["advantage"][:8] = float("nan")  # member 0's batch is poisoned
    flat = data.reshape(2, -1)
    saved = ([p.detach().clone() for p in pop.parameters], pop.optimizer.snapshot())
    means = population.update(pop, flat)
    assert not torch.isfinite(means["objective"][0]) and torch.isfinite(means["objective"][1])
    assert population.stop_diverged(pop, means, saved) == [0]
    assert pop.alive.tolist() == [False, True]
    for p, before in zip(pop.parameters, saved[0]):
        assert torch.equal(p[0], before[0])  # back to its last finite networks
        assert torch.isfinite(p[1]).all()
    assert not torch.equal(pop.parameters[0][1], saved[0][0][1])  # the other member learned
    kl_before = pop.kl_coeff.clone()
    population.update_kl_coeffs(pop, means["kl"])
    assert pop.kl_coeff[0] == kl_before[0]


def test_each_member_adapts_and_uses_its_own_kl_coefficient():
    """Two rounds of the KL rule (x1.5 above 2 kl_target, x0.5 below kl_target / 2) move the members' coefficients
    apart, 2 -> 4.5 and 2 -> 0.5 (by hand); then one update of two epochs on a full-batch minibatch gives each
    member the weights of its own networks trained alone (ppo_loss at its coefficient, clip_grad_norm_,
    torch.optim.Adam). The KL term acts from the second epoch on, where the policy has moved off the batch's."""
    cfg = OmegaConf.create({**BARE, "obs": {"variant": "none", "sun_angle_obs": "wrapped"},
                            "train": {"population_key": None, "population_values": []},
                            "ppo": {"num_envs": 8, "clip_epsilon": 0.3, "entropy_coeff": 0.0, "lr": 1e-2,
                                    "kl_coeff": 2.0, "kl_target": 0.01, "max_grad_norm": 0.5, "gamma": 0.99,
                                    "gae_lambda": 0.95, "init_log_std": 0.0, "epochs": 2, "minibatch_size": 128,
                                    "critic_coeff": 1.0, "value_clip": 10.0, "value_clip_style": "rllib",
                                    "normalize_advantage": True}})
    built = [population.Member(f"seed-{s}", s, None, cfg, Path(".")) for s in (0, 1)]
    pop = population.build(cfg, OneDeputy, torch.device("cpu"), built)
    for _ in range(2):
        population.update_kl_coeffs(pop, torch.tensor([1.0, 1e-4]))  # member 0 far above its target, 1 below
    assert pop.kl_coeff.tolist() == pytest.approx([2.0 * 1.5 * 1.5, 2.0 * 0.5 * 0.5], rel=1e-12)
    data = next(rollouts(pop.env, pop.sampling, 16 * 16, 16 * 16))
    population.advantages(pop, data)
    flat = data.reshape(2, -1)
    assert flat.shape[1] == cfg.ppo.minibatch_size  # one minibatch: its order does not matter
    alone = []
    for k in range(2):
        actor, critic = policy_network("none"), value_network("none")
        actor.load_state_dict(pop.actor.member_state_dict(k))
        critic.load_state_dict(pop.critic.member_state_dict(k))
        alone.append((actor, critic))
    population.update(pop, flat)
    settings = SimpleNamespace(clip_epsilon=0.3, entropy_coeff=0.0, critic_coeff=1.0, value_clip=10.0,
                               value_clip_style="rllib", normalize_advantage=True)

    def trained_alone(k: int, kl_coeff: float) -> dict:
        actor, critic = policy_network("none"), value_network("none")
        actor.load_state_dict(alone[k][0].state_dict())
        critic.load_state_dict(alone[k][1].state_dict())
        parameters = list(actor.parameters()) + list(critic.parameters())
        adam = torch.optim.Adam(parameters, lr=1e-2)
        batch = {key: flat.get(key)[k] for key in MINIBATCH_KEYS}
        for _ in range(2):
            loss, _ = ppo_loss(actor, critic, batch, settings, kl_coeff)
            adam.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(parameters, 0.5)
            adam.step()
        return actor.state_dict()

    gap = lambda a, b: max((a[n] - b[n]).abs().max().item() for n in a)  # noqa: E731
    for k, (own, other) in enumerate(((4.5, 0.5), (0.5, 4.5))):
        mine = pop.actor.member_state_dict(k)
        assert gap(mine, trained_alone(k, own)) <= 1e-4, k
        assert gap(mine, trained_alone(k, other)) >= 1e-3, k  # the coefficient shows in one update


# ------------------------------------------------------------------ the entry point
def run_train(*args, cwd=REPO, check=True):
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "inspection.train", *args], cwd=cwd, env=env, capture_output=True,
                            text=True, timeout=600)
    if check and result.returncode:
        raise AssertionError(f"failed ({result.returncode}):\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}")
    return result


def tags(folder: Path) -> set[str]:
    events = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    events.Reload()
    return set(events.Tags()["scalars"])


def steps(folder: Path, tag: str) -> list[int]:
    events = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    events.Reload()
    return [e.step for e in events.Scalars(tag)]


BUDGET = ["ppo=fast", "ppo.num_envs=16", "ppo.batch_size=1024", "ppo.minibatch_size=512", "ppo.epochs=2",
          "train.total_steps=2048", "train.eval_episodes=2"]


@pytest.mark.integration
def test_population_members_are_run_folders_a_separate_runs_tools_read(tmp_path):
    job = tmp_path / "job"
    result = run_train("+obs=all", "seed=4", "train.population=2", *BUDGET, f"hydra.run.dir={job}", *QUIET)
    separate = tmp_path / "separate"
    run_train("+obs=all", "seed=5", *BUDGET, f"hydra.run.dir={separate}", *QUIET)
    assert find_runs(job) == [job / "seed-4", job / "seed-5"]
    assert "wrote " in result.stdout and "seed-5" in result.stdout
    theirs = load_checkpoint(separate)
    schema.register()  # this process has not imported inspection.train, which registers the schemas
    with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
        composed = compose("train", overrides=["+obs=all", "seed=5", *BUDGET, *QUIET])
    expected = OmegaConf.to_container(schema.checked(composed, schema.TrainConfig), resolve=True)
    for member, seed in ((job / "seed-4", 4), (job / "seed-5", 5)):
        ours = load_checkpoint(member)
        assert ours.keys() == theirs.keys()
        assert ours["config"]["seed"] == seed and ours["collected_steps"] == 2048 and ours["finished"]
        assert ours["choices"] == theirs["choices"]
        if seed == 5:  # the config a separate run of that seed stores, key for key
            assert ours["config"] == expected == theirs["config"]
        # the member starts from the weights a separate run of its seed draws: its optimizer state is torch's
        fresh = torch.optim.Adam(list(policy_network("all").parameters()) + list(value_network("all").parameters()))
        fresh.load_state_dict(ours["optimizer"])
        assert tags(member) == tags(separate)
        assert (member / ".hydra" / "config.yaml").is_file()
    # evaluate reads the job folder as a sweep of its members
    evaluation = subprocess.run([sys.executable, "-m", "inspection.evaluate", f"run={job}", "episodes=2", "record=0",
                                 "figures=false", "export=false", "rta_settings=[off]", f"hydra.run.dir={tmp_path / 'ev'}", *QUIET],
                                cwd=REPO,
                                capture_output=True, text=True, timeout=600)
    assert evaluation.returncode == 0, evaluation.stderr[-2000:]
    assert (job / "evaluation" / "table3.md").is_file() and (job / "seed-5" / "evaluation" / "metrics.json").is_file()
    # and a member goes on as a separate run
    run_train(f"train.resume={job / 'seed-4'}", "train.total_steps=3072", *QUIET)
    assert load_checkpoint(job / "seed-4")["collected_steps"] == 3072


@pytest.mark.integration
def test_a_stopped_population_resumes_every_member_once(tmp_path):
    job = tmp_path / "job"
    run_train("+obs=none", "train.population=2", *BUDGET, "train.checkpoint_every=1", "train.stop_after_iterations=1",
              f"hydra.run.dir={job}", *QUIET)
    assert load_checkpoint(job / "seed-0")["iteration"] == 1
    result = run_train(f"train.resume={job}", "train.stop_after_iterations=5", *QUIET)
    assert "resuming population" in result.stdout + result.stderr
    for member in ("seed-0", "seed-1"):
        assert load_checkpoint(job / member)["collected_steps"] == 2048
        assert steps(job / member, "loss/total") == [1024, 2048]  # each iteration once


@pytest.mark.integration
def test_a_grid_member_that_diverges_leaves_the_other_to_finish(tmp_path):
    job = tmp_path / "job"
    result = run_train("+obs=none", "train.population=2", "train.population_key=ppo.lr",
                       "train.population_values=[1.0,2e-4]", "ppo.kl_coeff=1e6", *BUDGET, f"hydra.run.dir={job}", *QUIET)
    assert "member lr-1 diverged at iteration 1" in result.stdout + result.stderr
    assert load_checkpoint(job / "lr-0.0002")["finished"]
    diverged = load_checkpoint(job / "lr-1")  # loads: its weights are finite
    assert not diverged["finished"] and diverged["config"]["ppo"]["lr"] == 1.0


@pytest.mark.integration
def test_a_population_killed_between_its_files_finishes_its_members_on_relaunch(tmp_path):
    """population.pt is written before the members' own files: a kill between them leaves population.pt finished
    and a member behind. The relaunch (train.resume=auto) must not skip the job as finished."""
    import shutil

    job = tmp_path / "job"
    # a budget that is not whole batches (1500 -> 2 batches of 1024): the relaunch is checked against what it collects
    args = ["+obs=none", "train.population=2", *BUDGET, "train.total_steps=1500", "train.checkpoint_every=1",
            "train.eval_episodes=0", "train.resume=auto", f"hydra.run.dir={job}", *QUIET]
    run_train(*args, "train.stop_after_iterations=1")
    older = tmp_path / "older.pt"
    shutil.copy(job / "seed-1" / "checkpoints" / "last.pt", older)  # the member as it was after iteration 1
    run_train(*args)
    assert load_checkpoint(job / "seed-1")["finished"]
    shutil.copy(older, job / "seed-1" / "checkpoints" / "last.pt")  # as if killed before its final write
    result = run_train(*args)
    assert "is finished" not in result.stdout + result.stderr
    member = load_checkpoint(job / "seed-1")
    assert member["finished"] and member["collected_steps"] == 2048


@pytest.mark.integration
def test_ctrl_c_stops_a_population_with_every_members_checkpoint_and_one_line(tmp_path):
    import re
    import signal
    import time

    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    env.pop("INSPECTION_TRACEBACK", None)
    process = subprocess.Popen([sys.executable, "-m", "inspection.train", "+obs=none", "train.population=2", *BUDGET,
                                "train.total_steps=1e6", "train.eval_episodes=0", "hydra.run.dir=job", *QUIET],
                               cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 180
        while "iterations of" not in ((tmp_path / "job" / "train.log").read_text() if (tmp_path / "job" / "train.log").exists() else ""):
            assert time.time() < deadline and process.poll() is None, process.communicate()
            time.sleep(0.1)
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=180)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 75 and "Traceback" not in out + err, err
    (line,) = err.strip().splitlines()
    match = re.fullmatch(r"stopped by SIGINT after iteration (\d+) \((\d+) of 1000448 steps\), checkpoint written: "
                         r"go on with: python -m inspection.train train.resume=job", line)
    assert match, line
    iteration, collected = int(match[1]), int(match[2])
    assert collected == iteration * 1024
    assert population.load(tmp_path / "job")["collected_steps"] == collected
    for member in ("seed-0", "seed-1"):
        assert load_checkpoint(tmp_path / "job" / member)["collected_steps"] == collected


@pytest.mark.parametrize("override, message", [
    ("train.population=0", "train.population must be >= 1 and <= 256, got 0"),
    ("train.population_key=ppo.lr", "train.population_values must hold train.population=1 values"),
    ("train.population_values=[1e-3]", "give both"),
    ("train.population_key=ppo.gamma", "train.population_key"),
    ("train.population=2 train.member_dir=/tmp/one_folder", "puts several members in one folder"),
    ("train.population=2 train.population_key=ppo.lr train.population_values=[1e-4,1e-4]",
     "puts several members in one folder"),
])
@pytest.mark.integration
def test_bad_population_settings_are_one_line_errors_before_any_folder(tmp_path, override, message):
    result = run_train("+obs=none", *override.split(), f"hydra.run.dir={tmp_path / 'job'}", *QUIET, check=False)
    assert result.returncode == 2 and message in result.stderr, result.stderr[-2000:]
    assert not (tmp_path / "job").exists()


@pytest.mark.integration
def test_a_grid_value_out_of_its_keys_range_is_named(tmp_path):
    result = run_train("+obs=none", "train.population=2", "train.population_key=ppo.lr",
                       "train.population_values=[1e-3,5.0]", f"hydra.run.dir={tmp_path / 'job'}", *QUIET, check=False)
    assert result.returncode == 2
    assert "train.population member lr-5: ppo.lr must be > 0 and <= 1, got 5" in result.stderr, result.stderr[-2000:]


# ------------------------------------------------------------------ a population of teams
def composed(*overrides: str):
    schema.register()
    with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
        return schema.checked(compose("train", overrides=list(overrides)), schema.TrainConfig)


def test_a_team_member_starts_and_makes_the_first_update_of_its_own_team_run():
    """A population of two teams of 2 (MAPPO, shared policy): member k's networks are those a separate team run of
    its seed draws (inspection.trainer.build of Team), its advantages are torchrl's GAE on the group's keys with
    that run's critic, and one update (two epochs of one full-batch minibatch: its order does not matter) leaves
    it with the weights that run's own ppo_update gives on member k's batch (torch's Adam, clip_grad_norm_, each
    deputy's advantages standardized apart)."""
    from inspection.env import GROUP
    from inspection.ppo import ppo_update
    from inspection.team.train import Team
    from inspection.trainer import build

    cfg = composed("+obs=none", "team='2'", "seed=3", "train.population=2", "ppo=fast", "ppo.num_envs=4",
                   "ppo.batch_size=64", "ppo.minibatch_size=64", "ppo.epochs=2", "ppo.lr=1e-2", "env.max_steps=8", *QUIET)
    built = [population.Member(name, seed, value, member_cfg, Path("."))
             for name, seed, value, member_cfg in population.member_configs(cfg)]
    pop = population.build(cfg, Team, torch.device("cpu"), built)
    alone = [build(Team(m.cfg, {}), torch.device("cpu"), m.seed) for m in built]
    for k, learner in enumerate(alone):
        for network, stacked in ((learner.actor_net, pop.actor), (learner.value_net, pop.critic)):
            mine = stacked.member_state_dict(k)
            assert mine.keys() == network.state_dict().keys()
            assert all(torch.equal(mine[name], value) for name, value in network.state_dict().items())
    data = next(rollouts(pop.env, pop.sampling, 2 * 64, 2 * 64))  # [8, 16]: 8-step episodes end in it
    population.advantages(pop, data)
    flat = data.reshape(2, -1)
    population.update(pop, flat)
    for k, learner in enumerate(alone):
        block = data[4 * k:4 * (k + 1)].exclude((GROUP, "advantage"), (GROUP, "value_target"), (GROUP, "state_value"))
        with torch.no_grad():
            learner.gae(block)
        for key in ("state_value", "advantage", "value_target"):
            torch.testing.assert_close(data[4 * k:4 * (k + 1)][GROUP, key], block[GROUP, key], rtol=1e-5, atol=1e-5)
        ppo_update(flat[k].clone(), learner, cfg.ppo, group=GROUP)
        mine, theirs = pop.actor.member_state_dict(k), learner.actor_net.state_dict()
        assert max((mine[n] - theirs[n]).abs().max().item() for n in theirs) <= 1e-4, k
        moved = max((mine[n] - p).abs().max().item() for n, p in build(Team(built[k].cfg, {}), torch.device("cpu"),
                                                                     built[k].seed).actor_net.state_dict().items())
        assert moved >= 1e-2, k  # the update moved it (the comparison above means something)


@pytest.mark.integration
def test_a_population_of_teams_writes_team_runs_that_evaluate(tmp_path):
    job = tmp_path / "job"
    tiny = ["ppo=fast", "ppo.num_envs=4", "ppo.batch_size=256", "ppo.minibatch_size=128", "ppo.epochs=1",
            "env.max_steps=20", "train.total_steps=512", "train.eval_episodes=2"]
    result = run_train("+obs=all", "team=2", "train.population=2", *tiny, f"hydra.run.dir={job}", *QUIET)
    assert "wrote " in result.stdout and "seed-1" in result.stdout
    assert find_runs(job) == [job / "seed-0", job / "seed-1"]
    for seed in (0, 1):
        member = job / f"seed-{seed}"
        checkpoint = load_checkpoint(member)
        assert (checkpoint["num_deputies"], checkpoint["config"]["seed"], checkpoint["collected_steps"]) == (2, seed, 512)
        assert checkpoint["finished"] and checkpoint["config"]["train"]["population"] == 1
        assert {"episode/min_pair_distance", "deputy_1/delta_v", "train_eval/mean/reward"} <= tags(member)
        evaluation = subprocess.run([sys.executable, "-m", "inspection.evaluate", f"run={member}", "episodes=2",
                                     "max_steps=20", "figures=false", "export=false",
                                     f"hydra.run.dir={tmp_path / f'ev{seed}'}", *QUIET],
                                    cwd=REPO, capture_output=True, text=True, timeout=600)
        assert evaluation.returncode == 0, evaluation.stderr[-2000:]
        metrics = json.loads((member / "team_evaluation" / "metrics.json").read_text())
        assert metrics
