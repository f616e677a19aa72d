"""MAPPO / IPPO team training (docs/teams.md, "Training a team"): the networks' symmetries, the real Hydra entry
point (``python -m inspection.train team=M``), its events, checkpoint (the one format, with the team size), resume and
one-line errors; the same command without ``team`` trains one deputy."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from inspection.checkpoint import CHECKPOINT_NAME, Checkpoint, load_checkpoint, load_policy, save_checkpoint
from inspection.env import GROUP, InspectionEnv
from inspection.team.checkpoint import load_team_checkpoint
from inspection.team.networks import (
    deterministic_team_policy, team_actor, team_critic, team_policy_network, team_value_network,
)
from inspection.runs import quote_numeric_group

REPO = Path(__file__).resolve().parents[1]
QUIET = ["progress=false", "num_threads=1"]
# 3 iterations of 256 team steps (4 teams × 64 steps), 20-step episodes so that some end in every batch
TINY = ["ppo=fast", "ppo.num_envs=4", "ppo.batch_size=256", "ppo.minibatch_size=128", "ppo.epochs=1",
        "env.max_steps=20", "train.total_steps=768", "train.eval_episodes=2", *QUIET]


def run_team_train(*args: str, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "inspection.train", *args], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=timeout)
    if check and result.returncode != 0:
        raise AssertionError(f"team training failed ({result.returncode}):\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}")
    return result


def scalars(run_dir: Path) -> EventAccumulator:
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    return events


def team_td(M: int, obs: str = "all", B: int = 5, seed: int = 0):
    """A reset team tensordict of the real env (float32 observations, as the policy sees them)."""
    td = InspectionEnv(batch_size=[B], num_deputies=M, obs=obs, seed=seed).reset()
    td[GROUP, "observation"] = td[GROUP, "observation"].float()
    return td


def permuted(td, order):
    out = td.clone()
    out[GROUP] = td[GROUP][:, list(order)]
    return out


# ------------------------------------------------------------ the networks
@pytest.mark.parametrize("M, B", [(2, 7), (3, 1), (3, 7)])
def test_the_shared_policy_is_permutation_equivariant_exactly(M, B):
    """Permuting the deputies of a team tensordict permutes the actions the same way, bit for bit: the mean of the
    deterministic policy and the training policy's loc and scale. (One matrix product over the B·M rows fails
    this at B = 1, one over each deputy's strided slice at B = 7: inspection/team/networks.py.)"""
    torch.manual_seed(0)
    network = team_policy_network("all", M, "shared", init_log_std=-1.0)
    for each in network.networks:  # weights of a trained size: the default output layer is 100× smaller
        each[-1].weight.data.mul_(100.0)
    policy, actor = deterministic_team_policy(network, clip=False), team_actor(network)
    td = team_td(M, B=B)
    action = policy(td.clone())[GROUP, "action"]
    params = actor.get_dist_params(td.clone())
    assert not torch.equal(action[:, 0], action[:, 1])  # the deputies see different observations and act differently
    for order in itertools.permutations(range(M)):
        assert torch.equal(policy(permuted(td, order))[GROUP, "action"], action[:, list(order)]), order
        moved = actor.get_dist_params(permuted(td, order))
        assert torch.equal(moved[GROUP, "loc"], params[GROUP, "loc"][:, list(order)]), order
        assert torch.equal(moved[GROUP, "scale"], params[GROUP, "scale"][:, list(order)]), order


def test_per_deputy_policies_differ_per_deputy():
    """The same observation for every deputy: one shared policy gives one action, per-deputy policies one each."""
    torch.manual_seed(0)
    td = team_td(3)
    same = td.clone()
    same[GROUP, "observation"] = td[GROUP, "observation"][:, :1].expand(-1, 3, -1).clone()
    shared = deterministic_team_policy(team_policy_network("all", 3, "shared"))(same.clone())[GROUP, "action"]
    each = deterministic_team_policy(team_policy_network("all", 3, "per_deputy"))(same.clone())[GROUP, "action"]
    assert torch.equal(shared[:, 0], shared[:, 1]) and torch.equal(shared[:, 0], shared[:, 2])
    for i, j in ((0, 1), (0, 2), (1, 2)):
        assert (each[:, i] - each[:, j]).abs().min() > 0, (i, j)
    # and a permuted team does not get the permuted actions
    network = team_policy_network("all", 3, "per_deputy")
    policy = deterministic_team_policy(network)
    assert not torch.equal(policy(permuted(td, (1, 2, 0)))[GROUP, "action"], policy(td.clone())[GROUP, "action"][:, [1, 2, 0]])


@pytest.mark.parametrize("policy", ["shared", "per_deputy"])
def test_the_centralized_critic_sees_the_teammates_and_the_ippo_critic_does_not(policy):
    torch.manual_seed(0)
    td = team_td(3)
    other = td.clone()
    other[GROUP, "observation"][:, 1:] += torch.randn_like(other[GROUP, "observation"][:, 1:])  # teammates of 0
    for algorithm, depends in (("mappo", True), ("ippo", False)):
        critic = team_critic(team_value_network("all", 3, policy, algorithm))
        value, moved = critic(td.clone())[GROUP, "state_value"], critic(other.clone())[GROUP, "state_value"]
        assert value.shape == (5, 3, 1)
        if depends:
            assert (value[:, 0] - moved[:, 0]).abs().min() > 0, algorithm
        else:
            assert torch.equal(value[:, 0], moved[:, 0]), algorithm
        assert not torch.equal(value[:, 1:], moved[:, 1:])  # their own observations changed


def test_numeric_team_names_are_quoted_for_hydra():
    assert quote_numeric_group(["x", "team=3", "-m", "team=1,2,3", "team.num_deputies=4", "+obs=all"], "team") == \
        ["x", "team='3'", "-m", "team='1','2','3'", "team.num_deputies=4", "+obs=all"]
    assert quote_numeric_group(["team=-1", "team=2,-3"], "team") == ["team='-1'", "team='2','-3'"]  # a group name


TEAM_POLICY = REPO / "inspection" / "policies" / "team_3_all.pt"  # the shipped team, of the earlier format


# ------------------------------------------------- the real entry point
@pytest.mark.integration
def test_one_entry_point_trains_a_team_of_two_or_one_deputy_and_a_team_goes_on(tmp_path):
    """``python -m inspection.train +obs=none team=2 ppo=fast train.total_steps=<small>``: a team checkpoint with
    num_deputies 2 (the policy's input a deputy's 6 obs=none values), TensorBoard events for deputies 0 and 1 only,
    and a stop after one iteration goes on to the budget with every step once; the same command without ``team``
    is one deputy's run, and its checkpoint says so."""
    small = ["ppo=fast", "ppo.num_envs=4", "ppo.batch_size=128", "ppo.minibatch_size=128", "ppo.epochs=1",
             "env.max_steps=16", "train.total_steps=300", "train.eval_episodes=0", *QUIET]  # 3 batches of 128 = 384
    team, single = tmp_path / "team", tmp_path / "single"
    stopped = run_team_train("+obs=none", "team=2", *small, "train.checkpoint_every=1", "train.stop_after_iterations=1",
                             f"hydra.run.dir={team}")
    assert f"python -m inspection.train train.resume={team}" in stopped.stdout
    first = load_checkpoint(team)
    assert (first["num_deputies"], first["collected_steps"], first["finished"]) == (2, 128, False)
    assert first["composition"]["env"]["num_deputies"] == 2 and first["state_dict"]["networks.0.0.weight"].shape[1] == 12
    resumed = run_team_train(f"train.resume={team}", "train.stop_after_iterations=null", *QUIET)
    assert "at iteration 1, 128 of 384 steps" in resumed.stdout + resumed.stderr  # goes on, not again from 0
    assert "done: 384 steps, 3 iterations; 256 steps in" in resumed.stdout + resumed.stderr
    done = load_checkpoint(team)
    assert (done["num_deputies"], done["collected_steps"], done["iteration"], done["finished"]) == (2, 384, 3, True)
    steps = [e.step for e in scalars(team).Scalars("train/kl")]
    assert steps == [128, 256, 384], steps
    tags = set(scalars(team).Tags()["scalars"])
    assert {"deputy_0/delta_v", "deputy_1/delta_v"} <= tags and "deputy_2/delta_v" not in tags

    run_team_train("+obs=none", *small, f"hydra.run.dir={single}")
    one = load_checkpoint(single)
    assert one["num_deputies"] is None and one["collected_steps"] == 384 and one["composition"]["obs"] == "none"
    assert load_policy(single).observation_size == 6
    with pytest.raises(ValueError, match="single deputy's NNC"):
        load_team_checkpoint(single)
    assert not any(tag.startswith("deputy_") for tag in scalars(single).Tags()["scalars"])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("team") / "run"
    result = run_team_train("+obs=all", "team=3", "seed=0", *TINY, f"hydra.run.dir={run_dir}")
    return run_dir, result


@pytest.mark.integration
def test_a_tiny_run_writes_team_and_deputy_curves_and_a_checkpoint(tiny_run):
    run_dir, result = tiny_run
    assert any(line.startswith("wrote ") for line in result.stdout.splitlines()), result.stdout
    assert "done: 768 steps, 3 iterations" in result.stdout
    assert "deterministic eval over 2 team episodes: reward " in result.stdout and "team n_p " in result.stdout
    events = scalars(run_dir)
    tags = set(events.Tags()["scalars"])
    team = {f"episode/{key}" for key in ("reward", "num_inspected", "delta_v", "success", "crash", "deputy_collision",
                                         "out_of_bounds", "length", "min_pair_distance")}
    deputies = {f"deputy_{i}/{key}" for i in range(3) for key in ("delta_v", "return")}
    ppo = {"loss/objective", "loss/critic", "loss/kl_penalty", "loss/total", "train/kl", "train/kl_coeff",
           "train/clip_fraction", "train/explained_variance", "train/value_clip_fraction", "train/action_std",
           "train/grad_norm", "perf/env_steps_per_s"}
    evaluation = {f"train_eval/mean/{key}" for key in ("reward", "num_inspected", "delta_v", "success")}
    assert team | deputies | ppo | evaluation <= tags, sorted((team | deputies | ppo | evaluation) - tags)
    assert "deputy_3/delta_v" not in tags
    assert [e.step for e in events.Scalars("train/kl")] == [256, 512, 768]
    # the team's episode reward is 0.1 n_p - 0.1 ΔV of the team (ΔV the deputies' sum), as the curves show it
    reward, n_p, delta_v = (events.Scalars(f"episode/{k}")[0].value for k in ("reward", "num_inspected", "delta_v"))
    assert reward == pytest.approx(0.1 * n_p - 0.1 * delta_v, abs=1e-4)
    assert delta_v == pytest.approx(sum(events.Scalars(f"deputy_{i}/delta_v")[0].value for i in range(3)), rel=1e-5)
    assert events.PluginTagToContent("hparams")

    checkpoint = load_team_checkpoint(run_dir)
    assert (checkpoint["format"], checkpoint["version"], checkpoint["num_deputies"]) == ("inspection-ppo", 2, 3)
    assert (checkpoint["collected_steps"], checkpoint["iteration"], checkpoint["finished"]) == (768, 3, True)
    assert (checkpoint["policy"], checkpoint["algorithm"], checkpoint["critic"]) == ("shared", "mappo", "centralized")
    composition = checkpoint["composition"]  # as one deputy's: the env keywords and the transform slots
    assert (composition["obs"], composition["sun_angle_obs"]) == ("all", "wrapped")
    assert composition["env"] == {"num_deputies": 3, "reward": "paper", "illumination": True, "crash_radius": 10.0,
                                  "max_distance": 1000.0, "max_steps": 20, "dt": 10.0, "task": "inspection",
                                  "half_weighted": False, "costs": False}
    assert [(slot, spec["enabled"]) for slot, spec in composition["transforms"].items()] == [("lab_noise", False),
                                                                                            ("rta", False)]
    assert {"optimizer", "kl_coeff", "rng", "value", "state_dict", "config", "choices"} <= checkpoint.keys()
    assert checkpoint["env_state"]["delta_v_scale"].item() == pytest.approx(0.001)
    assert checkpoint["choices"]["team"] == "3" and checkpoint["config"]["team"]["num_deputies"] == 3
    assert [p.name for p in (run_dir / "checkpoints").iterdir()] == [CHECKPOINT_NAME]  # atomic: no temporary left


@pytest.mark.integration
def test_load_policy_reads_a_team_rebuilds_its_env_and_acts_with_the_mean(tiny_run):
    """The one ``load_policy`` reads a team run: the same return as one deputy's, a policy of the team's
    observation [B, M, n], the deterministic mean of the trained actor's Gaussian clipped to the box."""
    run_dir, _ = tiny_run
    policy = load_policy(run_dir)
    assert policy.num_deputies == 3 and policy.composition.num_deputies == 3
    env = policy.composition.build(4, seed=1)
    observation = env.reset()[GROUP, "observation"]
    action = policy(observation)
    assert action.shape == (4, 3, 3) and action.dtype == torch.float32 and not action.requires_grad
    assert torch.equal(policy(observation), action)  # deterministic
    checkpoint = load_checkpoint(run_dir)  # the mean by hand: the actor's first 3 outputs of its stored weights
    actor = team_policy_network("all", 3, checkpoint["policy"], tuple(checkpoint["hidden"]))
    actor.load_state_dict(checkpoint["state_dict"])
    with torch.no_grad():
        mean = actor(observation.float())[..., :3]
    assert torch.equal(load_policy(run_dir, clip=False)(observation), mean)
    assert torch.equal(action, mean.clamp(-1, 1))


def test_a_single_nnc_checkpoint_is_refused_by_name(tmp_path):
    single = Checkpoint(obs="none", sun_angle_obs="wrapped", hidden=[], state_dict={}, value={}, config={},
                        composition={})
    path = save_checkpoint(tmp_path / "single.pt", single.to_dict())
    with pytest.raises(ValueError, match="is not a team's checkpoint \\(it is a single deputy's NNC\\)"):
        load_team_checkpoint(path)


def test_the_evaluation_reads_a_team_checkpoint_once(tmp_path, monkeypatch):
    """``inspection.evaluate`` reads a team run's file once (one torch.load), and its policy and composition from it."""
    import shutil

    from inspection import evaluate

    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    shutil.copy(TEAM_POLICY, tmp_path / "run" / "checkpoints" / CHECKPOINT_NAME)
    loads, load = [], torch.load
    monkeypatch.setattr(torch, "load", lambda *args, **kwargs: loads.append(args) or load(*args, **kwargs))
    team = evaluate._read_run(tmp_path / "run", evaluate.EvaluationSettings())
    assert len(loads) == 1 and isinstance(team, evaluate.TeamRun) and team.composition.num_deputies == 3


def test_a_team_checkpoint_of_the_earlier_format_reads_as_the_one_format(tmp_path):
    """The shipped team (format "inspection-team-ppo", version 1) and a hand-made one of that format read with
    num_deputies and a composition from their env keywords; the single deputy's reader refuses them by name."""
    shipped = torch.load(TEAM_POLICY, weights_only=True)
    assert (shipped["format"], shipped["version"]) == ("inspection-team-ppo", 1)  # as shipped, not rewritten
    assert load_checkpoint(TEAM_POLICY)["num_deputies"] == 3
    old = {"format": "inspection-team-ppo", "version": 1, "policy": "shared", "algorithm": "ippo", "hidden": [],
           "state_dict": {}, "value": {}, "config": {}, "env": {"num_deputies": 2, "obs": "none", "sun_angle_obs": "wrapped"}}
    path = save_checkpoint(tmp_path / "old.pt", old)
    read = load_team_checkpoint(path)
    assert (read["num_deputies"], read["obs"], read["format"]) == (2, "none", "inspection-ppo")
    assert read["composition"] == {"obs": "none", "sun_angle_obs": "wrapped", "env": {"num_deputies": 2}, "transforms": {}}
    assert load_policy(TEAM_POLICY).num_deputies == 3  # the one reader takes both formats


@pytest.mark.integration
def test_resume_after_one_iteration_ends_at_the_uninterrupted_step_count(tiny_run, tmp_path):
    uninterrupted, _ = tiny_run
    run_dir = tmp_path / "run"
    stopped = run_team_train("+obs=all", "team=3", "seed=0", *TINY, "train.checkpoint_every=1",
                             "train.stop_after_iterations=1", f"hydra.run.dir={run_dir}")
    assert "stopped after iteration 1" in stopped.stdout and "done:" not in stopped.stdout
    assert f"python -m inspection.train train.resume={run_dir}" in stopped.stdout
    assert load_team_checkpoint(run_dir)["collected_steps"] == 256
    resumed = run_team_train(f"train.resume={run_dir}", "train.stop_after_iterations=null", *QUIET)
    assert "resuming" in resumed.stdout and "done: 768 steps, 3 iterations" in resumed.stdout
    ours, theirs = load_team_checkpoint(run_dir), load_team_checkpoint(uninterrupted)
    assert ours["finished"] and (ours["collected_steps"], ours["iteration"]) == (theirs["collected_steps"], theirs["iteration"])
    assert [e.step for e in scalars(run_dir).Scalars("train/kl")] == [256, 512, 768]


@pytest.mark.integration
@pytest.mark.parametrize("mode", ["off", "centralized"])
def test_a_stopped_team_run_of_the_earlier_format_resumes_with_its_filter(tmp_path, mode):
    """A team checkpoint as the earlier team entry point wrote it ("inspection-team-ppo", 1: no num_deputies, obs
    or composition; its config's filter ``rta.mode``, "off" or a mode, without ``rta.enabled``) resumes with
    ``inspection.train train.resume=``: "off" as rta=off, a mode as rta=on with that mode."""
    run_dir = tmp_path / "run"
    run_team_train("+obs=all", "team=2", "seed=0", *TINY, "rta=on", "rta.mode=centralized", "train.checkpoint_every=1",
                   "train.stop_after_iterations=1", f"hydra.run.dir={run_dir}")
    path = run_dir / "checkpoints" / "last.pt"
    old = torch.load(path, weights_only=True)
    composition = old["composition"]  # the earlier format kept the team env's keywords in "env"
    old["env"] = {**composition["env"], "obs": composition["obs"], "sun_angle_obs": composition["sun_angle_obs"]}
    for key in ("num_deputies", "obs", "sun_angle_obs", "composition"):
        del old[key]
    old["config"] = {key: value for key, value in old["config"].items() if key not in ("transforms", "lab_noise")}
    old.update(format="inspection-team-ppo", version=1)
    old["config"]["rta"] = {"mode": mode, "discrete_dt": None}
    save_checkpoint(path, old)
    resumed = run_team_train(f"train.resume={run_dir}", "train.stop_after_iterations=null", *QUIET)
    assert "resuming" in resumed.stdout and "done: 768 steps, 3 iterations" in resumed.stdout
    assert f"rta={mode}, " in resumed.stdout + resumed.stderr  # the start line
    stored = load_team_checkpoint(run_dir)["config"]["rta"]
    assert (stored["enabled"], stored["mode"]) == (mode != "off", "decentralized" if mode == "off" else mode)


@pytest.mark.integration
@pytest.mark.parametrize("override, message", [
    ("team.num_deputies=9", "error: team.num_deputies must be >= 1 and <= 8, got 9"),
    ("team.algorithm=xyz", "error: Error merging override team.algorithm=xyz: Invalid value 'xyz', expected one of "
                           "[mappo, ippo] (full_key: team.algorithm)"),
    ("seed=abc", "error: Error merging override seed=abc: Value 'abc' of type 'str' could not be converted to Integer "
                 "(full_key: seed)"),
])
def test_a_bad_value_is_one_line_and_exit_code_2_before_any_work(tmp_path, override, message):
    run_dir = tmp_path / "run"
    result = run_team_train("+obs=all", "team=3", override, f"hydra.run.dir={run_dir}", *QUIET, check=False)
    assert result.returncode == 2
    assert result.stderr.splitlines() == [message]
    assert not run_dir.exists()  # no folder left behind


@pytest.mark.integration
def test_a_sweep_trains_one_deputy_with_the_shared_policy_and_ippo(tmp_path):
    """``-m team=1,2``: a job per team into the sweep folder; M = 1 (shared policy, IPPO) trains like any team."""
    sweep = tmp_path / "multirun"
    run_team_train("-m", "+obs=none", "team=1,2", "team.algorithm=ippo", *TINY, f"hydra.sweep.dir={sweep}",
                   "hydra.sweep.subdir=${hydra.job.num}_M${team.num_deputies}")
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert [p.name for p in jobs] == ["0_M1", "1_M2"]
    one = load_team_checkpoint(jobs[0])
    assert one["finished"] and one["collected_steps"] == 768 and one["composition"]["env"]["num_deputies"] == 1
    assert (one["policy"], one["algorithm"], one["critic"]) == ("shared", "ippo", "per_deputy")
    tags = set(scalars(jobs[0]).Tags()["scalars"])
    assert {"episode/reward", "deputy_0/delta_v", "train_eval/mean/num_inspected"} <= tags
    assert "episode/min_pair_distance" not in tags  # no pairs in a team of one
    assert load_team_checkpoint(jobs[1])["composition"]["env"]["num_deputies"] == 2


# ------------------------------------------------- training under the team filter
def composed(*overrides: str):
    """conf/train.yaml for a team of 3, validated."""
    from hydra import compose, initialize_config_dir

    from inspection import schema
    from inspection.trainer import validate

    schema.register()
    with initialize_config_dir(str(REPO / "inspection" / "conf"), version_base="1.3"):
        return validate(compose("train", overrides=["+obs=all", "team='3'", "ppo=fast", "ppo.num_envs=8", *overrides]))


def toward_teammates_and_chief(td):
    """Each deputy pushed at 1e3 N toward its nearest teammate and the chief (docs/teams.md's adversary)."""
    p = td[GROUP, "position"]
    gap = p.unsqueeze(2) - p.unsqueeze(1)
    d = gap.norm(dim=-1) + torch.eye(p.shape[1], dtype=p.dtype) * 1e12
    mate = -torch.take_along_dim(gap, d.argmin(-1)[..., None, None].expand(-1, -1, 1, 3), dim=2).squeeze(2)
    td[GROUP, "action"] = (1e3 * (mate / mate.norm(dim=-1, keepdim=True) - p / p.norm(dim=-1, keepdim=True))).float()
    return td


@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_the_training_env_of_rta_on_filters_the_action_the_env_receives(mode):
    """``rta=on`` builds the learner's team env with the team filter of ``rta.mode``: under an adversary the rollout
    keeps the policy's raw actions (what PPO's ratio needs), the env moves every deputy by the filtered one (the ZOH
    of 10 s from the recorded state), and with the discrete rows no deputy is ever within 10 m of a teammate or the
    chief; ``rta=off`` builds the plain env."""
    from inspection.dynamics import step
    from inspection.team.train import Team
    from inspection.trainer import build

    learner = build(Team(composed("rta=on", f"rta.mode={mode}", "rta.discrete_dt=10"), {}), torch.device("cpu"), 0)
    data = learner.env.rollout(40, toward_teammates_and_chief, break_when_any_done=False)
    raw, applied = data[GROUP, "action"], data["next", GROUP, "action_applied"]
    pushed = toward_teammates_and_chief(data.reshape(-1).clone())[GROUP, "action"].reshape(raw.shape)
    torch.testing.assert_close(raw, pushed, rtol=0, atol=0)  # the rollout keeps the adversary's 1e3 N
    intervened = data["next", GROUP, "rta_intervened"].squeeze(-1)
    assert intervened.float().mean() > 0.5 and (applied.abs() <= 1.0).all()
    state = torch.cat([data[GROUP, "position"], data[GROUP, "velocity"]], -1)
    moved = torch.cat([data["next", GROUP, "position"], data["next", GROUP, "velocity"]], -1)
    running = ~data["next", "done"].squeeze(-1)  # a done step's next state is the reset's
    expected = step(state.reshape(-1, 6), applied.to(torch.float32).to(torch.float64).reshape(-1, 3), 10.0)
    torch.testing.assert_close(moved[running], expected.reshape(state.shape)[running], rtol=1e-9, atol=1e-6)
    p = data["next", GROUP, "position"]
    pair = (p.unsqueeze(-2) - p.unsqueeze(-3)).norm(dim=-1) + torch.eye(3, dtype=p.dtype) * 1e9
    assert pair.min() >= 10.0 and p.norm(dim=-1).min() >= 10.0
    assert not data["next", "deputy_collision"].any() and not data["next", "crash"].any()
    plain = build(Team(composed("rta=off"), {}), torch.device("cpu"), 0)
    assert ("next", GROUP, "action_applied") not in plain.env.rollout(2, toward_teammates_and_chief).keys(True)


@pytest.mark.integration
def test_a_tiny_run_under_the_filter_logs_it_and_keeps_it_in_its_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    result = run_team_train("+obs=all", "team=3", "seed=0", *TINY, "rta=on", "rta.mode=centralized", "rta.discrete_dt=10",
                            f"hydra.run.dir={run_dir}")
    assert "rta=centralized (discrete_dt=10)" in result.stderr + result.stdout
    assert "done: 768 steps, 3 iterations" in result.stdout
    checkpoint = load_team_checkpoint(run_dir)
    stored = checkpoint["config"]["rta"]
    assert stored["enabled"] and (stored["mode"], stored["discrete_dt"]) == ("centralized", 10.0)
    events = scalars(run_dir)
    assert [e.step for e in events.Scalars("train/kl")] == [256, 512, 768]


@pytest.mark.integration
@pytest.mark.parametrize("override, message", [
    ("rta.discrete_dt=10", "error: rta.discrete_dt=10.0 sets the filter's rows, but rta=off runs without a filter: "
                           "add rta=on"),
    ("rta.filter_dt=0.5", "error: rta.filter_dt=0.5 sets the filter's rate, but rta=off runs without a filter: "
                          "add rta=on"),
    ("rta=on rta.filter_dt=0.5", "error: filter_dt filters one deputy inside the env's hold; a team's filter runs "
                                 "once per step: leave it null, got rta.filter_dt=0.5 team=3"),
    ("rta.mode=sideways", "error: rta.mode must be one of [decentralized, centralized], got 'sideways'"),
    ("rta.mode=off", "error: rta.mode=off: the filter is switched off with rta=off; rta.mode is the team filter's, "
                     "one of [decentralized, centralized]"),
    ("rta.discrete_dt=-10", "error: rta.discrete_dt must be > 0 and <= 6118, got -10.0"),
])
def test_what_a_team_does_not_take_is_one_line_before_any_work(tmp_path, override, message):
    run_dir = tmp_path / "run"
    result = run_team_train("+obs=all", "team=3", *override.split(), f"hydra.run.dir={run_dir}", *QUIET, check=False)
    assert result.returncode == 2 and len(result.stderr.splitlines()) == 1, result.stderr
    assert result.stderr.startswith(message), result.stderr
    assert not run_dir.exists()
