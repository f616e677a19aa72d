"""The sixdof task (docs/tasks.md) of the one env against independent computations: the translational task's env, a
camera check in plain numpy with scipy's rotations, the reward by hand, the observation from typed-in scales, the
action's boxes, the starts, and training and evaluation through the entry points."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from tensordict import TensorDict

from inspection import dynamics
from inspection.chief import inspection_points
from inspection.env import InspectionEnv

REPO = Path(__file__).resolve().parents[1]
F64 = torch.float64
IDENTITY = [0.0, 0.0, 0.0, 1.0]
R, EPS = 10.0, 1e-5  # the chief's radius and the lighting test's lift (docs/chief.md)


def start(env, position, velocity, sun_angle, quaternion=None, angular_velocity=None, priority=None):
    B = env.batch_size[0]
    given = {"position": torch.as_tensor(np.asarray(position), dtype=F64).reshape(B, 3),
             "velocity": torch.as_tensor(np.asarray(velocity), dtype=F64).reshape(B, 3),
             "sun_angle": torch.as_tensor(np.asarray(sun_angle), dtype=F64).reshape(B, 1)}
    for key, value, size in (("quaternion", quaternion, 4), ("angular_velocity", angular_velocity, 3),
                             ("priority", priority, 3)):
        if value is not None:
            given[key] = torch.as_tensor(np.asarray(value), dtype=F64).reshape(B, size)
    return env.reset(TensorDict(given, batch_size=[B]))


def camera_by_hand(position, q, sun_angle, points):
    """[B, P]: within 30° of the boresight (angle by atan2), the line of sight leaving the sphere outward at the
    point, and the Sun ray from the point lifted ε not hitting the sphere (a ray-sphere intersection)."""
    axis = Rotation.from_quat(q).apply([1.0, 0.0, 0.0])
    sight = points[None] - position[:, None]
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(sight, axis[:, None]), axis=-1),
                                  (sight * axis[:, None]).sum(-1)))
    visible = ((position[:, None] - points[None]) * points[None]).sum(-1) >= 0
    sun = np.stack([np.cos(sun_angle), -np.sin(sun_angle), np.zeros_like(sun_angle)], -1)
    origin = points * (1 + EPS / R)
    along = (origin[None] * sun[:, None]).sum(-1)
    discriminant = along**2 - ((origin**2).sum(-1) - R**2)[None]
    hits = (discriminant >= 0) & (-along + np.sqrt(np.maximum(discriminant, 0)) > 0)
    return (angle <= 30.0) & visible & ~hits, visible & ~hits


def test_with_q_held_at_identity_and_no_torque_the_translation_is_the_inspection_tasks_bit_for_bit():
    B, steps = 16, 40
    g = torch.Generator().manual_seed(0)
    position = torch.tensor([[60.0, 10.0, -20.0]] * B, dtype=F64) + 5 * torch.randn(B, 3, generator=g, dtype=F64)
    velocity = 0.05 * torch.randn(B, 3, generator=g, dtype=F64)
    plain, six = InspectionEnv(B, obs="none", seed=0), InspectionEnv(B, obs="none", task="sixdof", seed=0)
    a = start(plain, position, velocity, torch.zeros(B, 1))
    b = start(six, position, velocity, torch.zeros(B, 1), [IDENTITY] * B, torch.zeros(B, 3))
    for _ in range(steps):
        thrust = 0.6 * torch.randn(B, 3, generator=g)  # float32 as a policy's, some past the 1 N box
        a["action"] = thrust
        b["action"] = torch.cat([thrust, torch.zeros(B, 3)], -1)
        b["quaternion"] = torch.tensor([IDENTITY] * B, dtype=F64)  # held: reset before each step
        a, b = plain.step(a)["next"], six.step(b)["next"]
        assert torch.equal(a["position"], b["position"]) and torch.equal(a["velocity"], b["velocity"])
        assert torch.equal(a["delta_v"], b["delta_v"])
        assert torch.equal(b["angular_velocity"], torch.zeros(B, 3, dtype=F64))


def test_the_body_thrust_is_turned_into_hill_by_the_attitude():
    rng = np.random.default_rng(1)
    B = 32
    turn = Rotation.random(B, random_state=rng)
    position, velocity = rng.normal(size=(B, 3)) * 60, rng.normal(size=(B, 3)) * 0.1
    env = InspectionEnv(B, obs="none", task="sixdof", seed=0)
    td = start(env, position, velocity, np.zeros(B), turn.as_quat(), np.zeros((B, 3)))
    thrust = rng.uniform(-1, 1, (B, 3))
    td["action"] = torch.tensor(np.concatenate([thrust, np.zeros((B, 3))], -1), dtype=torch.float32)
    out = env.step(td)["next"]
    hill = torch.tensor(turn.apply(thrust.astype(np.float32).astype(np.float64)))
    expected = dynamics.step(torch.tensor(np.concatenate([position, velocity], -1)), hill, 10.0)
    assert (torch.cat([out["position"], out["velocity"]], -1) - expected).abs().max() < 1e-12


def test_the_camera_inspects_what_numpy_geometry_says_over_a_rollout():
    B, steps = 64, 60
    env = InspectionEnv(B, obs="none", task="sixdof", seed=3)
    g = torch.Generator().manual_seed(3)
    td = env.reset()
    points = inspection_points().numpy()

    def seen(td):
        return camera_by_hand(td["position"].numpy(), td["quaternion"].numpy(), td["sun_angle"][:, 0].numpy(), points)

    camera, without = seen(td)
    inspected = camera
    assert np.array_equal(td["inspected"].numpy(), inspected)
    blind = 0
    for _ in range(steps):  # turning hard: full torque about a random axis, a little thrust
        td["action"] = torch.cat([0.05 * torch.randn(B, 3, generator=g), 1e-3 * torch.randn(B, 3, generator=g).sign()], -1)
        td = env.step(td)["next"].exclude("reward", "done", "terminated", "truncated")
        camera, without = seen(td)
        blind += (without & ~camera & ~inspected).sum()
        inspected = inspected | camera
        assert np.array_equal(td["inspected"].numpy(), inspected)
        np.testing.assert_allclose(td["inspected_weight"].numpy()[:, 0],
                                   np.where(inspected, td["weights"].numpy(), 0).sum(-1), rtol=1e-13, atol=1e-15)
    assert inspected.sum(-1).mean() > 5 and blind > 100  # the camera mattered: points in sight but not in view


def test_the_reward_by_hand():
    """ΔW − 0.005 per m/s of thrust Δv + 0.001 while t ≤ 3000 s + 0.0005·exp(−(f − 1)²/0.15) + 1 at W ≥ 0.95
    − 1 on a crash − 1 out of bounds; row 1 leaves the 1000 m bound and row 2 crashes at its first step."""
    B = 3
    env = InspectionEnv(B, obs="none", task="sixdof", seed=0)
    q = Rotation.random(B, random_state=np.random.default_rng(4)).as_quat()
    q[0] = Rotation.align_vectors([[60.0, -20.0, -10.0]], [[1.0, 0.0, 0.0]])[0].as_quat()  # row 0 looks at the chief
    td = start(env, [[-60.0, 20.0, 10.0], [995.0, 0.0, 0.0], [0.0, 10.5, 0.0]],
               [[0.1, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, -0.5, 0.0]], [[1.0]] * B, q,
               [[0.01, -0.005, 0.0]] * B, [[0.0, 0.0, 1.0]] * B)
    actions = [[[1.0, -0.5, 0.0, 1e-3, 0.0, -1e-3]] * B, [[0.0, 0.0, 3.0, 0.0, 5e-3, 0.0]] * B,
               [[-0.25, 0.25, 0.25, -1e-4, 1e-4, 0.0]] * B]
    thrust_sum = [1.5, 1.0, 0.75]  # Σ|u| N after the 1 N box: torques are not charged
    weights = td["weights"].numpy()
    W_before = np.zeros(B)  # W seen at reset is paid at the first step
    for k, action in enumerate(actions):
        td["action"] = torch.tensor(action, dtype=torch.float32)
        out = env.step(td)["next"]
        p = out["position"].numpy()
        W = np.where(out["inspected"].numpy(), weights, 0).sum(-1)
        distance = np.linalg.norm(p, axis=-1)
        f = (Rotation.from_quat(out["quaternion"].numpy()).apply([1.0, 0.0, 0.0]) * -p).sum(-1) / distance
        expected = (W - W_before - 0.005 * thrust_sum[k] / 12.0 * 10.0 + 0.001 + 0.0005 * np.exp(-(f - 1) ** 2 / 0.15)
                    + (W >= 0.95) - (distance < 10.0) - (distance > 1000.0))
        np.testing.assert_allclose(out["reward"].numpy()[:, 0], expected, rtol=0, atol=1e-14)
        if k == 0:
            assert out["out_of_bounds"][:, 0].tolist() == [False, True, False]
            assert out["crash"][:, 0].tolist() == [False, False, True] and W[0] > 0
        W_before = W
        td = out.exclude("reward", "done", "terminated", "truncated")


def test_the_live_bonus_ends_at_3000_s():
    """The same path with and without the term: their rewards differ by 0.001 at t = 1000, 2000, 3000 s, not 4000."""
    envs = [InspectionEnv(1, obs="none", task="sixdof", seed=0, dt=1000.0, reward=reward)
            for reward in ("sixdof", {"new_point": 0.0, "new_weight": 1.0, "delta_v": 5e-3, "success": 1.0, "crash": 1.0,
                                      "out_of_bounds": 1.0, "facing": 5e-4})]
    tds = [start(env, [[-60.0, 0.0, 0.0]], [[0.0] * 3], [[0.0]], [IDENTITY], [[0.0] * 3]) for env in envs]
    gap = []
    for _ in range(4):
        rewards = []
        for i, env in enumerate(envs):
            tds[i]["action"] = torch.zeros(1, 6)
            out = env.step(tds[i])["next"]
            rewards.append(out["reward"].item())
            tds[i] = out.exclude("reward", "done", "terminated", "truncated")
        gap.append(rewards[0] - rewards[1])
    np.testing.assert_allclose(gap, [1e-3, 1e-3, 1e-3, 0.0], rtol=0, atol=1e-15)


def test_the_observation_layout():
    env = InspectionEnv(1, obs="all", task="sixdof", seed=0)
    p, v, theta = [-60.0, 20.0, 10.0], [0.1, -0.2, 0.05], 4.0
    q, w, priority = [0.5, -0.5, 0.5, 0.5], [0.01, -0.02, 0.03], [0.0, 0.6, 0.8]
    td = start(env, [p], [v], [[theta]], [q], [w], [priority])
    obs = td["observation"][0].numpy()
    assert obs.shape == (22,)
    rate_limit = 2 * math.pi / 180  # rad/s
    expected = np.concatenate([np.array(p) / 100, np.array(v) * 2, [td["num_inspected"].item() / 100],
                               [(theta - 2 * math.pi) / math.pi], td["cluster_direction"][0].numpy(),
                               np.array(w) / rate_limit, q, priority, [td["inspected_weight"].item()]])
    np.testing.assert_allclose(obs, expected, rtol=1e-14, atol=1e-15)
    assert abs(np.linalg.norm(obs[8:11]) - 1) < 1e-12  # the cluster direction is a unit vector here
    none = start(InspectionEnv(1, obs="none", task="sixdof", seed=0), [p], [v], [[theta]], [q], [w], [priority])
    np.testing.assert_allclose(none["observation"][0].numpy(),
                               np.concatenate([expected[:6], expected[11:]]), rtol=1e-14, atol=1e-15)


def test_a_given_start_is_kept_normalised_and_a_drawn_one_is_uniform():
    env = InspectionEnv(1, obs="none", task="sixdof", seed=0)
    td = start(env, [[-60.0, 0, 0]], [[0.0] * 3], [[0.0]], [[0.0, 0.0, 2.0, 2.0]], [[0.02, 0.0, -0.01]])
    np.testing.assert_allclose(td["quaternion"][0].numpy(), [0, 0, math.sqrt(0.5), math.sqrt(0.5)], rtol=1e-15)
    assert td["angular_velocity"][0].tolist() == [0.02, 0.0, -0.01]
    with pytest.raises(ValueError, match="quaternion must be nonzero"):
        start(env, [[-60.0, 0, 0]], [[0.0] * 3], [[0.0]], [[0.0] * 4])
    many = InspectionEnv(20_000, obs="none", task="sixdof", seed=1).reset()
    axis = Rotation.from_quat(many["quaternion"].numpy()).apply([1.0, 0.0, 0.0])
    theta = many["sun_angle"].numpy()[:, 0]
    toward_sun = axis @ np.eye(3)[0] * np.cos(theta) - axis @ np.eye(3)[1] * np.sin(theta)  # b·ŝ, ŝ = [cos, -sin, 0]
    # uniform on SO(3) less the Sun's 30.5° cone: b·ŝ uniform on [-1, cos 30.5°] (Archimedes), b's mean 0 over θ
    c = math.cos(math.radians(30.5))
    assert toward_sun.max() <= c and toward_sun.min() < -0.999 and np.abs(axis.mean(0)).max() < 0.02
    assert abs(toward_sun.mean() - (c - 1) / 2) < 0.01 and abs(toward_sun.var() - (1 + c) ** 2 / 12) < 0.01
    rate = many["angular_velocity"].numpy()
    # U[-0.01, 0.01] per axis: within the box, reaching both ends, mean 0 and mean |ω| 0.005
    assert np.abs(rate).max() <= 0.01 and rate.min() < -0.0099 and rate.max() > 0.0099
    assert np.abs(rate.mean(0)).max() < 1e-4 and abs(np.abs(rate).mean() - 0.005) < 1e-4


@pytest.mark.parametrize("huge", [1e300, -1e300])
def test_a_huge_command_is_clipped_to_the_boxes_and_nan_is_refused(huge):
    B = 4
    env = InspectionEnv(B, obs="none", task="sixdof", seed=0)
    td = env.reset()
    signs = torch.tensor([[1, -1, 1, -1, 1, -1]] * B, dtype=F64) * math.copysign(1, huge)
    boxed, wild = td.clone(), td.clone()
    boxed["action"] = signs * torch.tensor([1.0] * 3 + [1e-3] * 3, dtype=F64)
    wild["action"] = signs * abs(huge)
    a, b = env.step(boxed)["next"], env.step(wild)["next"]
    for key in ("position", "velocity", "quaternion", "angular_velocity", "reward", "delta_v"):
        assert torch.equal(a[key], b[key]), key
    nan = td.clone()
    nan["action"] = torch.zeros(B, 6)
    nan["action"][2, 4] = float("nan")
    with pytest.raises(ValueError, match=r"action must be finite; envs \[2\] got NaN or inf"):
        env.step(nan)
    with pytest.raises(ValueError, match=r"action must have shape \[4, 6\] \(N, then N·m\), got \[4, 3\]"):
        env.step(td.set("action", torch.zeros(B, 3)))


def test_what_the_task_cannot_do_is_refused_by_name():
    with pytest.raises(ValueError, match="reward term facing pays pointing the camera"):
        InspectionEnv(1, task="weighted", reward="sixdof")


@pytest.mark.integration
def test_training_on_the_sixdof_task_writes_a_checkpoint_that_evaluates(tmp_path):
    from inspection.checkpoint import load_checkpoint, load_policy

    run_dir = tmp_path / "run"
    from conftest import evaluate_briefly, train_one_iteration

    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    train = train_one_iteration("sixdof", run_dir, REPO)
    assert train.returncode == 0, train.stdout[-2000:] + train.stderr[-3000:]
    checkpoint = load_checkpoint(run_dir)
    assert checkpoint["finished"] and checkpoint["iteration"] == 1 and checkpoint["obs"] == "sixdof_all"
    policy = load_policy(run_dir)
    assert policy.observation_size == 22 and policy.composition.env["task"] == "sixdof"
    assert policy(torch.zeros(2, 22)).shape == (2, 6)  # thrust and torque
    evaluate_briefly(run_dir, tmp_path / "eval", REPO, env)


@pytest.mark.parametrize("obs, size", [("none", 17), ("all", 22)])
def test_sixdof_inspection_v0_passes_gymnasiums_and_sb3s_checkers(obs, size):
    import warnings

    import gymnasium
    import gymnasium.utils.env_checker

    import inspection  # noqa: F401  (registers the gymnasium envs)

    env = gymnasium.make("inspection/SixDofInspection-v0", obs=obs)
    gymnasium.utils.env_checker.check_env(env.unwrapped)
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3.check_env(env.unwrapped, warn=True)
    # the one advice: the torque box is N·m, not [-1, 1] (gymnasium.wrappers.RescaleAction gives that)
    assert [str(w.message)[:40] for w in caught] == ["We recommend you to use a symmetric and "]
    space, action = env.observation_space, env.action_space
    assert space.shape == (size,) and np.isfinite(space.low).all() and np.isfinite(space.high).all()
    assert action.shape == (6,) and (action.high == np.float32([1, 1, 1, 1e-3, 1e-3, 1e-3])).all()
    o, info = env.reset(seed=0, options={"position": [60.0, 0.0, 0.0], "velocity": [0.0] * 3, "sun_angle": [0.5],
                                         "quaternion": [0.0, 0.0, 1.0, 0.0], "angular_velocity": [0.0, 0.0, 0.01]})
    assert space.contains(o) and o[-11:-8] == pytest.approx([0, 0, 0.01 / (math.pi / 90)]) and info["num_inspected"] > 0
    o, r, terminated, truncated, info = env.step(np.zeros(6, dtype=np.float32))
    assert space.contains(o) and info["is_success"] is False and "inspected_weight" in info


@pytest.mark.parametrize("init_log_std", [0.0, -2.3])
def test_one_initial_std_is_the_same_fraction_of_the_thrust_and_the_torque_box(init_log_std):
    from inspection.networks import policy_network
    from inspection.team.networks import team_policy_network

    for network in (policy_network("sixdof_all", init_log_std=init_log_std),
                    team_policy_network("sixdof_all", 3, init_log_std=init_log_std).networks[0]):
        std = network[-1].bias[6:].detach().double().exp()
        box = torch.tensor([1.0] * 3 + [0.001] * 3, dtype=torch.float64)  # N, N·m (SPEC §11)
        assert torch.allclose(std / box, torch.full((6,), math.exp(init_log_std), dtype=torch.float64), rtol=1e-6)
