import importlib.util
import inspect
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import inspection  # noqa: F401  (registers the env)
from inspection import chief, dynamics
from inspection.env import InspectionEnv
from inspection.task import observation_entries
from inspection.gym import InspectionGymEnv

ROOT = Path(__file__).resolve().parents[1]
ZERO = np.zeros(3, dtype=np.float32)


@pytest.mark.parametrize("obs", ["none", "all"])
def test_gymnasium_make_passes_check_env(obs):
    env = gymnasium.make("inspection/Inspection-v0", obs=obs)
    check_env(env.unwrapped)
    o, info = env.reset(seed=0)
    assert o.shape == ((6,) if obs == "none" else (11,)) and o.dtype == np.float32
    o, r, terminated, truncated, info = env.step(np.zeros(3, dtype=np.float32))
    assert isinstance(r, float) and not terminated and not truncated
    assert set(info) >= {"num_inspected", "delta_v", "success"}


def test_making_and_running_the_env_leaves_torchs_global_generator_alone():
    # a library seeds torch, then builds its envs (CleanRL's order): its draws must not change
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    env = gymnasium.make("inspection/Inspection-v0", obs="all")
    env.reset()
    env.step(ZERO)
    assert torch.equal(torch.rand(3), expected)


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
    # full thrust on three axes: 3 N · dt / m of ΔV per step (docs/dynamics.md)
    metrics = info["episode_metrics"]
    assert metrics["out_of_bounds"] == 1.0 and not info["is_success"]
    assert metrics["delta_v"] == pytest.approx(metrics["length"] * 3.0 * 10.0 / dynamics.MASS)


def run_episode(env, action=ZERO, **start):
    """Steps of ``action`` (thrust [3] N) from ``start`` (position m, velocity m/s, sun_angle rad) to the episode's
    end: every step's (observation, terminated, truncated, info)."""
    env.reset(options={"sun_angle": [0.0], **start} if start else None)
    steps, done = [], False
    while not done:
        observation, _, terminated, truncated, info = env.step(action)
        steps.append((observation, terminated, truncated, info))
        done = terminated or truncated
    return steps


def test_a_dive_into_the_chief_ends_with_a_crash_and_no_success():
    env = gymnasium.make("inspection/Inspection-v0", obs="all")
    # 1 m/s straight at the chief from 35 m: 25 m, 15 m, then 5 m < the 10 m crash radius at the third step
    steps = run_episode(env, position=[35.0, 0.0, 0.0], velocity=[-1.0, 0.0, 0.0])
    points, scale = observation_entries("all")["num_inspected"]
    for observation, _, _, info in steps:  # the info's count is the one the policy sees
        assert info["num_inspected"] == round(float(observation[points][0]) / scale)
    assert [info["step_count"] for *_, info in steps] == [1, 2, 3]
    assert all("episode_metrics" not in info for *_, info in steps[:-1])
    _, terminated, truncated, info = steps[-1]
    assert terminated and not truncated
    assert info["crash"] and not info["is_success"] and not info["success"] and not info["out_of_bounds"]
    metrics = info["episode_metrics"]
    assert metrics["crash"] == 1.0 and metrics["success"] == 0.0 and metrics["length"] == 3.0
    assert metrics["delta_v"] == 0.0 and metrics["reward"] == pytest.approx(0.1 * info["num_inspected"])  # no thrust


def test_an_orbit_that_sees_every_point_ends_with_is_success():
    env = gymnasium.make("inspection/Inspection-v0", obs="all")
    # a closed CW ellipse around the chief (ẏ0 = -2n·x0) tilted by an out-of-plane drift: no thrust needed
    steps = run_episode(env, position=[100.0, 0.0, 0.0], velocity=[0.0, -2 * dynamics.MEAN_MOTION * 100.0, 0.1])
    assert not any(info["is_success"] for *_, info in steps[:-1])
    observation, terminated, truncated, info = steps[-1]
    assert terminated and not truncated and len(steps) < env.unwrapped.max_steps
    assert info["is_success"] is True and info["num_inspected"] == chief.NUM_POINTS
    assert info["episode_metrics"]["success"] == 1.0 and info["episode_metrics"]["crash"] == 0.0
    points, scale = observation_entries("all")["num_inspected"]
    assert round(float(observation[points][0]) / scale) == chief.NUM_POINTS


def test_the_time_limit_and_the_envs_own_truncation_end_the_same_step():
    env = gymnasium.make("inspection/Inspection-v0", obs="none")
    max_steps = inspect.signature(InspectionEnv.__init__).parameters["max_steps"].default
    assert env.spec.max_episode_steps == env.unwrapped.max_steps == max_steps == 1223
    # at rest 500 m along track: a CW equilibrium that sees one side of the chief, so only time ends it
    steps = run_episode(env, position=[0.0, 500.0, 0.0], velocity=[0.0, 0.0, 0.0])
    assert len(steps) == max_steps
    assert not any(terminated or truncated for _, terminated, truncated, _ in steps[:-1])
    _, terminated, truncated, info = steps[-1]
    # truncated, not terminated (a library bootstraps the value there), and by the env itself: only the
    # env's own end of episode writes episode_metrics, so a TimeLimit ending it first would leave them out
    assert truncated and not terminated
    assert info["episode_metrics"]["length"] == max_steps and not info["out_of_bounds"]
    short = gymnasium.make("inspection/Inspection-v0", obs="none", max_steps=5, max_episode_steps=5)
    steps = run_episode(short, position=[0.0, 500.0, 0.0], velocity=[0.0, 0.0, 0.0])
    assert len(steps) == 5 and steps[-1][2] and steps[-1][3]["episode_metrics"]["length"] == 5


def test_render_modes_none_and_rgb_array_are_accepted_and_any_other_is_refused_by_name():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gymnasium.make("inspection/Inspection-v0", obs="none", render_mode=None)
        drawn = gymnasium.make("inspection/Inspection-v0", obs="none", render_mode="rgb_array")
    assert env.unwrapped.render_mode is None
    assert not [w for w in caught if "render" in str(w.message)]
    drawn.reset(seed=0, options={"position": [0.0, 500.0, 0.0], "velocity": [0.0, 0.0, 0.0], "sun_angle": [0.0]})
    image = drawn.render()
    assert image.shape == (128, 128, 3) and image.dtype == np.uint8
    # the deputy 500 m along +y of 1000 m: red at the column of the centre, a quarter of the way down
    red = np.argwhere((image[..., 0] > 200) & (image[..., 1] < 80))
    assert abs(red[:, 1].mean() - 63.5) <= 1.5 and abs(red[:, 0].mean() - 31.75) <= 1.5
    # (gymnasium.make itself turns "human" into rgb_array frames in a window of its own)
    with pytest.raises(ValueError, match=r"render_mode must be one of \[None, 'rgb_array'\], got 'ansi'"):
        InspectionGymEnv(obs="none", render_mode="ansi")


def load_recipe():
    pytest.importorskip("stable_baselines3")
    spec = importlib.util.spec_from_file_location("sb3_recipe", ROOT / "benchmarks" / "sb3_recipe.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    return recipe


SB3_CLIENT = """
import importlib.util, sys, warnings
import numpy as np
spec = importlib.util.spec_from_file_location("sb3_recipe", sys.argv[1])
recipe = importlib.util.module_from_spec(spec)
spec.loader.exec_module(recipe)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    model = recipe.make_model(seed=0, n_envs=2, n_steps=64, batch_size=64, n_epochs=2)
    assert np.allclose(model.policy.log_std.detach().numpy(), [-2.3] * 3)  # std 0.1 N, not SB3's 1 N
    model.learn(total_timesteps=256)
assert model.num_timesteps == 256, model.num_timesteps
render = [str(w.message) for w in caught if "render" in str(w.message)]
assert not render, render
observation = model.get_env().reset()
action, _ = model.predict(observation, deterministic=True)
assert action.shape == (2, 3) and np.isfinite(action).all()
print("sb3 client ok")
"""


@pytest.mark.integration
def test_stable_baselines3_trains_the_recipe_through_make_vec_env_without_warnings():
    """A third-party client in a process of its own, as a user runs it (SB3 sets up its own logging and
    output streams, which a shared test process does not need to inherit)."""
    import subprocess
    import sys

    pytest.importorskip("stable_baselines3")
    out = subprocess.run([sys.executable, "-c", SB3_CLIENT, str(ROOT / "benchmarks" / "sb3_recipe.py")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "sb3 client ok" in out.stdout, out.stdout[-2000:] + out.stderr[-3000:]


def test_the_act3_reward_adapts_its_delta_v_scale_over_the_envs_own_episodes_as_training_does():
    """reward="act3": every 1500 env steps s falls by 5e-5 when the episodes since the last update inspected
    <= 80 % of the points (docs/observations_and_reward.md); the reward then charges the new s per m/s of Δv."""
    env = InspectionGymEnv(obs="none", reward="act3", max_steps=5, seed=0)
    env.curriculum.scale.fill_(0.002)
    env.reset(seed=0)
    rewards, previous = [], None
    for step in range(1502):
        _, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0, 0.0], dtype=np.float32))
        if previous is not None and step in (1498, 1501):  # mid-episode: the reward is 0.01·new points − s·Δv
            rewards.append((reward, info["num_inspected"] - previous, info["delta_v"]))
        previous = None if terminated or truncated else info["num_inspected"]
        if terminated or truncated:
            env.reset()
    assert len(rewards) == 2
    for (reward, new, delta_v), scale in zip(rewards, (0.002, 0.002 - 5e-5)):
        assert delta_v > 0.5  # a full-thrust step: 10 s at 1 N on 12 kg
        assert reward == pytest.approx(0.01 * new - scale * delta_v, rel=1e-5, abs=1e-7)
    assert float(env.curriculum.scale) == pytest.approx(0.002 - 5e-5, rel=1e-6)


@pytest.mark.parametrize("call, message", [
    (lambda e: e.step(np.zeros(4, np.float32)), r"action must have the action space's shape \(3,\), got shape \(4,\)"),
    (lambda e: e.reset(seed=2**70), r"seed must be an integer in \[0, 2\*\*64\), got 1180591620717411303424"),
    (lambda e: e.reset(options={"pos": [200.0, 0, 0]}), r"got unknown \['pos'\]"),
    (lambda e: e.reset(options={"position": [200.0, 0, 0], "velocity": [0, 0, 0]}), r"'sun_angle' is missing"),
    (lambda e: e.reset(options={"position": [1e300, 0, 0], "velocity": [0, 0, 0], "sun_angle": [0]}),
     r"position must be finite and at most 1000 m from the chief"),
    (lambda e: e.reset(options={"position": [200.0, 0, 0], "velocity": [np.nan, 0, 0], "sun_angle": [0]}),
     r"velocity must be finite and at most 10 m/s"),
])
def test_a_bad_action_seed_or_start_is_named_and_the_episode_is_untouched(call, message):
    """What the observation space cannot hold (a start past max_distance or at 10 m/s or more: docs/gymnasium.md), an
    unknown or missing start key, a seed torch cannot take, an action of the wrong size: one error naming it."""
    env = gymnasium.make("inspection/Inspection-v0", obs="all").unwrapped
    observation, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        call(env)
    assert np.array_equal(env._td["observation"][0].numpy(), observation)

