"""inspection.collect.rollouts with the plain-tensor sampling policy (networks.SamplingPolicy) against torchrl's
Collector with the torchrl actor: the same batches, key by key, bit for bit, dtype for dtype (the Collector and the
actor are the independent implementation), through episode ends and auto-resets (one at a batch's last step, so
the next batch starts from a reset), for one deputy as training composes it (the loop steps the base env and does
the door in bulk), with the safety filter on the action path (the loop steps the whole env), and for a team."""

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector

from inspection.collect import bulk_door, rollouts
from inspection.factory import Composition, make_env
from inspection.networks import SamplingPolicy, policy_network, stochastic_actor
from inspection.team.networks import team_actor, team_policy_network

FILTER = {"_target_": "inspection.rta.transform.SafetyFilter", "enabled": True}


def single():
    env = Composition("all", env={"max_steps": 20}, transforms={"rta": FILTER}).build(8, seed=0)
    network = policy_network("all", init_log_std=-1.0)
    return env, stochastic_actor(network, env.action_spec), SamplingPolicy(network)


def plain():
    env = Composition("all", env={"max_steps": 16}).build(8, seed=0)
    network = policy_network("all", init_log_std=-1.0)
    return env, stochastic_actor(network, env.action_spec), SamplingPolicy(network)


def team():
    env = make_env("none", 4, env={"num_deputies": 2, "max_steps": 20}, device="cpu", seed=0)
    network = team_policy_network("none", 2, init_log_std=-1.0)
    return env, team_actor(network), SamplingPolicy(network, group="deputies")


def batches(make, lean: bool, frames: int, total: int) -> list:
    """The batches of ``rollouts`` with the plain-tensor sampling policy (``lean``) or of torchrl's Collector with
    the torchrl actor, from the same seeds."""
    torch.manual_seed(0)
    env, actor, sampling = make()
    if lean:
        return list(rollouts(env, sampling, frames, total))
    collector = Collector(env, actor, frames_per_batch=frames, total_frames=total)
    out = [data.exclude("collector") for data in collector]
    collector.shutdown()
    return out


@pytest.mark.parametrize("make, frames, door", [(plain, 64, True), (single, 64, False), (team, 32, True)],
                         ids=["single", "single-filtered", "team"])
def test_the_lean_loop_gives_the_collectors_batches(make, frames, door):
    assert (bulk_door(make()[0]) is not None) == door
    theirs, ours = batches(make, False, frames, 4 * frames), batches(make, True, frames, 4 * frames)
    assert len(ours) == len(theirs) == 4
    assert any(bool(d["next", "done"].any()) for d in ours)  # episodes end and reset within the batches
    if make is plain:  # 16-step episodes, 8 steps a batch: the second batch ends on a reset
        assert bool(ours[1]["next", "done"][:, -1].all()) and bool(ours[2]["is_init"][:, 0].all())
    for mine, reference in zip(ours, theirs):
        assert mine.batch_size == reference.batch_size
        assert set(mine.keys(True, True)) == set(reference.keys(True, True))
        for key in reference.keys(True):  # nested tensordicts keep their own batch sizes (a team's [B, T, N])
            if isinstance(reference[key], TensorDictBase):
                assert mine[key].batch_size == reference[key].batch_size, key
        for key in reference.keys(True, True):
            assert mine[key].dtype == reference[key].dtype, key
            assert torch.equal(mine[key], reference[key]), key


def test_a_batch_that_is_no_whole_number_of_env_steps_is_refused():
    env, _, actor = single()
    with pytest.raises(ValueError, match="frames_per_batch \\(60\\) must be a multiple"):
        next(rollouts(env, actor, 60, 120))


def _throughput_benchmark():
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "train_throughput.py"
    sys.path.insert(0, str(path.parent))  # it imports its neighbours
    spec = importlib.util.spec_from_file_location("train_throughput_under_test", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("seed, same", [(0, True), (1, False)])
def test_the_benchmarks_replay_takes_the_loops_steps_one_behind(seed, same):
    """benchmarks/train_throughput.py times collection against an env replaying the loop's actions, interleaved:
    from the loop's env seed the replay ends where the loop's batch ends (through resets, across batches); from
    another seed it does not (so the check that guards the benchmark can fail)."""
    bench = _throughput_benchmark()
    torch.manual_seed(0)
    env, _, sampling = plain()
    policy = bench.Interleaved(sampling, [])
    batches = rollouts(env, policy, 64, 3 * 64)
    replay = bench.Replay(Composition("all", env={"max_steps": 16}).build(8, seed=seed).base_env)
    policy.replays = [replay]
    collected = list(batches)
    policy.catch_up()
    data = collected[-1]
    assert any(bool(d["next", "done"].any()) for d in collected)  # through a reset
    assert torch.equal(replay.td["position"], data["next", "position"][:, -1]) == same
    assert replay.seconds > 0
    assert "action_log_prob" in data.keys()  # the wrapper passes on the policy's per-batch work: the same loop is timed
