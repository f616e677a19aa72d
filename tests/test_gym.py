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


@pytest.mark.parametrize("obs, sun_angle_obs", [("none", "wrapped"), ("all", "wrapped"), ("all", "unwrapped")])
def test_the_observation_space_is_finite_and_holds_a_full_thrust_escape(obs, sun_angle_obs, recwarn):
    env = gymnasium.make("inspection/Inspection-v0", obs=obs, sun_angle_obs=sun_angle_obs)
    check_env(env.unwrapped)
    assert not [w for w in recwarn if "infinity" in str(w.message)]
    space = env.observation_space
    assert np.isfinite(space.low).all() and np.isfinite(space.high).all()
    # the fastest way out: full thrust on every axis until the episode ends out of bounds
    o, _ = env.reset(seed=3)
    terminated = truncated = False
    while not (terminated or truncated):
        assert space.contains(o), o
        o, _, terminated, truncated, info = env.step(np.ones(3, dtype=np.float32))
    assert space.contains(o) and info["out_of_bounds"]
