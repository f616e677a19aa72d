"""The team env through PettingZoo's parallel API, checked with PettingZoo's own tests."""

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

from inspection.constants import GROUP
from inspection.team.pettingzoo import InspectionParallelEnv


@pytest.mark.parametrize("M,obs", [(1, "none"), (2, "all"), (3, "all")])
def test_pettingzoo_parallel_api(M, obs):
    parallel_api_test(InspectionParallelEnv(num_deputies=M, obs=obs), num_cycles=200)


def test_pettingzoo_seeding_is_reproducible():
    parallel_seed_test(lambda: InspectionParallelEnv(num_deputies=2, obs="all"), num_cycles=50)


def test_an_episode_ends_for_every_agent_together_and_observations_stay_in_their_space():
    env = InspectionParallelEnv(num_deputies=3, obs="all", max_steps=30)
    observations, infos = env.reset(seed=0)
    assert sorted(observations) == ["deputy_0", "deputy_1", "deputy_2"]
    rng = np.random.default_rng(0)
    for t in range(30):
        actions = {a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
        assert all(env.observation_space(a).contains(o) for a, o in observations.items())
        assert len(set(rewards.values())) == 1  # the paper reward is the team's, the same for every deputy
        if any(terminations.values()) or any(truncations.values()):
            break
    assert env.agents == [] and len(set(terminations.values())) == 1 and len(set(truncations.values())) == 1
    assert infos["deputy_0"]["step_count"] == t + 1
    with pytest.raises(RuntimeError, match="reset"):
        env.step(actions)


def test_a_missing_agent_action_is_named():
    env = InspectionParallelEnv(num_deputies=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="deputy_1"):
        env.step({"deputy_0": np.zeros(3, dtype=np.float32)})


def test_an_unknown_agent_or_a_wrong_shape_is_named_and_the_team_does_not_move():
    env = InspectionParallelEnv(num_deputies=2)
    env.reset(seed=0)
    before = env._td[GROUP, "position"].clone()
    zero = np.zeros(3, dtype=np.float32)
    with pytest.raises(ValueError, match=r"missing \[\], unknown \['deputy_7'\]"):
        env.step({"deputy_0": zero, "deputy_1": zero, "deputy_7": zero})
    with pytest.raises(ValueError, match=r"shape \(3,\), got \{'deputy_1': \(4,\)\}"):
        env.step({"deputy_0": zero, "deputy_1": np.zeros(4, dtype=np.float32)})
    assert torch.equal(env._td[GROUP, "position"], before)

