import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import inspection  # noqa: F401  (registers the env)


@pytest.mark.parametrize("obs", ["none", "all"])
def test_gymnasium_make_passes_check_env(obs):
    env = gymnasium.make("inspection/Inspection-v0", obs=obs)
    check_env(env.unwrapped)
    o, info = env.reset(seed=0)
    assert o.shape == ((6,) if obs == "none" else (11,)) and o.dtype == np.float32
    o, r, terminated, truncated, info = env.step(np.zeros(3, dtype=np.float32))
    assert isinstance(r, float) and not terminated and not truncated
    assert set(info) >= {"num_inspected", "delta_v", "success"}


def test_seeded_resets_repeat():
    env = gymnasium.make("inspection/Inspection-v0", obs="all")
    a, _ = env.reset(seed=7)
    b, _ = env.reset(seed=7)
    assert np.array_equal(a, b)
