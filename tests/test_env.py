import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from inspection.task import AdaptiveDeltaVScale
from inspection.env import InspectionEnv
from inspection.transforms import observation_norm

N = 0.001027
A_MAX = 1 / 12 - 3 * N**2 * 1000 - 2 * N * 1


def start(B, position, velocity, sun_angle=0.0):
    return TensorDict(
        {
            "position": torch.tensor([position] * B, dtype=torch.float64),
            "velocity": torch.tensor([velocity] * B, dtype=torch.float64),
            "sun_angle": torch.full((B, 1), sun_angle, dtype=torch.float64),
        },
        batch_size=[B],
    )


@pytest.mark.parametrize("B", [1, 64])
@pytest.mark.parametrize("obs", ["none", "all"])
@pytest.mark.parametrize("normalize", [False, True])
def test_check_env_specs(B, obs, normalize):
    env = InspectionEnv(batch_size=[B], obs=obs, seed=0)
    if normalize:
        env = TransformedEnv(env, observation_norm(obs))
    check_env_specs(env, seed=0)
    td = env.reset()
    size = 6 if obs == "none" else 11
    assert td["observation"].shape == (B, size)
    assert td["observation"].dtype == (torch.float32 if normalize else torch.float64)
    assert td["position"].dtype == torch.float64 and td["velocity"].dtype == torch.float64


@pytest.mark.parametrize("door", [False, True])
def test_the_observation_is_the_spec_vector(door):
    env = InspectionEnv(batch_size=[8], obs="all", seed=3)
    if door:
        env = TransformedEnv(env, observation_norm("all"))
    td = env.rand_step(env.reset())["next"]
    assert td["observation"].dtype == (torch.float32 if door else torch.float64)
    o = td["observation"].double()
    assert torch.allclose(o[:, :3], td["position"] / 100, atol=1e-6)
    assert torch.allclose(o[:, 3:6], td["velocity"] * 2, atol=1e-6)
    assert torch.allclose(o[:, 6:7], td["num_inspected"].double() / 100, atol=1e-6)
    wrapped = (td["sun_angle"] + math.pi) % (2 * math.pi) - math.pi
    assert torch.allclose(o[:, 7:8], wrapped / math.pi, atol=1e-6)
    assert o[:, 7].abs().max() <= 1
    assert torch.allclose(o[:, 8:], td["cluster_direction"], atol=1e-6)
    unwrapped = TransformedEnv(
        InspectionEnv(batch_size=[8], obs="all", sun_angle_obs="unwrapped", seed=3), observation_norm("all", "unwrapped")
    )
    td = unwrapped.reset()
    assert torch.allclose(td["observation"][:, 7:8].double(), td["sun_angle"], atol=1e-6)


def test_reset_to_a_given_state_is_exact():
    env = InspectionEnv(batch_size=[2], obs="all")
    given = start(2, [21.8, -11.3, 41.8], [0.01, 0.0, -0.02], 3.42)
    td = env.reset(given)
    assert torch.equal(td["position"], given["position"])
    assert torch.equal(td["velocity"], given["velocity"])
    assert torch.equal(td["sun_angle"], given["sun_angle"])
    assert (td["step_count"] == 0).all() and (td["delta_v"] == 0).all()


def test_episode_rewards_sum_to_the_table_3_reward():
    B = 16
    env = InspectionEnv(batch_size=[B], obs="all", seed=5)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    initially = td["num_inspected"].clone()
    assert (initially > 0).any()  # points seen at reset are paid at the first step
    total_reward = torch.zeros(B, 1, dtype=torch.float64)
    total_dv = torch.zeros(B, 1, dtype=torch.float64)
    for _ in range(60):
        action = (torch.rand(B, 3, generator=gen) * 2.4 - 1.2) * 0.05
        td["action"] = action
        td = env.step(td)["next"]
        total_reward += td["reward"]
        total_dv += action.double().clamp(-1, 1).abs().sum(-1, keepdim=True) / 12 * 10
    assert torch.allclose(td["episode_delta_v"], total_dv, atol=1e-9)
    expected = 0.1 * td["num_inspected"].double() - 0.1 * total_dv
    assert torch.allclose(total_reward, expected, atol=1e-9)
    assert torch.allclose(td["episode_reward"], expected, atol=1e-9)


def test_reward_terms_given_as_a_mapping():
    """Terms of the caller's: the episode's return is their formula over its points, Δv and ends (an independent
    sum over the steps), and the paper's terms spelled out give the named reward bit for bit."""
    B, terms = 16, {"new_point": 0.3, "delta_v": 0.05, "success": 2.0, "crash": 7.0}
    rewards = {}
    for reward in ("paper", {"new_point": 0.1, "delta_v": 0.1}, terms):
        env = InspectionEnv(batch_size=[B], obs="none", reward=reward, seed=5)
        gen = torch.Generator().manual_seed(0)
        td = start(B, [0.0, 0, 0], [-0.05, 0, 0])
        td["position"][:, 0] = 11.0 + torch.arange(B, dtype=torch.float64)  # the nearest crash within the 8 steps
        td = env.reset(td)
        steps, crashes, dv = [], torch.zeros(B, 1), torch.zeros(B, 1, dtype=torch.float64)
        points, ended = td["num_inspected"], torch.zeros(B, 1, dtype=torch.bool)
        for _ in range(8):
            td["action"] = (torch.rand(B, 3, generator=gen) - 0.5) * 0.4
            out = env.step(td)["next"]
            alive = ~ended  # a crashed deputy may fly on through the chief: its episode ended at the crash
            steps.append(out["reward"] * alive)
            crashes += (out["crash"] & alive).double()
            dv += out["delta_v"] * alive
            points = torch.where(alive, out["num_inspected"], points)  # n_p when the episode ended
            ended = ended | out["done"]
            td = out
        rewards[str(reward)] = torch.stack(steps)
        if reward is terms:
            # episodes ended by a crash or not: the return holds n_p, ΔV and the crash penalty
            expected = 0.3 * points.double() - 0.05 * dv - 7.0 * crashes
            assert crashes.sum() > 0 and torch.allclose(rewards[str(reward)].sum(0), expected, atol=1e-9)
    assert torch.equal(rewards["paper"], rewards[str({"new_point": 0.1, "delta_v": 0.1})])


def test_the_adaptive_scale_resumes_from_its_state():
    """A scale restored from another's state_dict mid-period adapts as the original goes on (the checkpoint's
    promise); a state holding only the scale (older checkpoints) restores the scale."""
    scale, twin = AdaptiveDeltaVScale(), AdaptiveDeltaVScale()
    done, good = torch.ones(500, 1, dtype=torch.bool), torch.full((500, 1), 95)
    scale.update(done, good, 500)
    scale.update(done, good, 500)  # 1000 of the 1500 steps of a period
    twin.load_state_dict(scale.state_dict())
    for each in (scale, twin):
        each.update(done, good, 500)
    assert twin.scale.item() == scale.scale.item() == pytest.approx(1e-3 + 5e-5)
    fresh = AdaptiveDeltaVScale()
    fresh.load_state_dict({"delta_v_scale": torch.tensor(0.05, dtype=torch.float64)})
    assert fresh.per_env(1).item() == 0.05


def test_act3_preset_radii():
    env = InspectionEnv(batch_size=[1], obs="none", reward="act3", crash_radius=15.0, max_distance=800.0)
    td = env.reset(start(1, [16.0, 0, 0], [-0.2, 0, 0]))
    td["action"] = torch.zeros(1, 3)
    out = env.step(td)["next"]
    assert out["crash"].item() and out["reward"].item() == pytest.approx(-1.0 + 0.01 * out["num_inspected"].item())


def test_act3_adaptive_delta_v_scale():
    scale = AdaptiveDeltaVScale()
    done = torch.ones(500, 1, dtype=torch.bool)
    good = torch.full((500, 1), 95)
    bad = torch.full((500, 1), 50)
    for _ in range(3):  # 1500 env steps: one update, up
        scale.update(done, good, 500)
    assert scale.scale.item() == pytest.approx(1e-3 + 5e-5)
    for _ in range(6):  # two updates down, clamped at the minimum
        scale.update(done, bad, 500)
    assert scale.scale.item() == pytest.approx(1e-3)
    for _ in range(3):  # nothing finished: no change
        scale.update(~done, good, 500)
    assert scale.scale.item() == pytest.approx(1e-3)


def independent_barriers(p, v):
    d = p.norm(dim=-1)
    vr = (p * v).sum(-1) / d
    h1 = torch.sqrt(2 * A_MAX * (d - 10)) + vr
    h2 = torch.sqrt(2 * A_MAX * (1000 - d)) - vr
    h3 = 0.2 + 2 * N * torch.sqrt(d**2 + 1e-5) - torch.sqrt((v * v).sum(-1) + 1e-5)
    return torch.stack([h1, h2, h3, 1 - v[:, 0] ** 2, 1 - v[:, 1] ** 2, 1 - v[:, 2] ** 2], -1)


def test_1e5_rejection_draws_are_safe_and_follow_the_spec_distribution():
    env = InspectionEnv(batch_size=[1], obs="none", seed=11)
    p, v, theta = env.sample_initial_states(100_000)
    assert (independent_barriers(p, v) >= 0).all()
    r, speed = p.norm(dim=-1), v.norm(dim=-1)
    assert r.min() >= 50 and r.max() <= 100 and speed.max() <= 0.3
    assert theta.min() >= 0 and theta.max() < 2 * math.pi
    # Uniform radius, uniform elevation angle (not uniform on the sphere).
    assert abs(r.mean().item() - 75) < 0.5
    elevation = torch.asin(p[:, 2] / r)
    assert abs((elevation.abs() < math.pi / 4).double().mean().item() - 0.5) < 0.01


def test_partial_reset_keeps_the_running_envs():
    env = InspectionEnv(batch_size=[3], obs="all", seed=2)
    td = env.reset()
    td["action"] = torch.zeros(3, 3)
    td = env.step(td)["next"]
    before = td.clone()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    out = env.reset(td)
    for key in ("position", "velocity", "sun_angle", "inspected", "step_count", "cluster_centers"):
        assert torch.equal(out[key][[0, 2]], before[key][[0, 2]]), key
    assert out["step_count"][1].item() == 0
    assert not torch.equal(out["position"][1], before["position"][1])


def test_cluster_direction_is_a_unit_vector_toward_an_uninspected_lit_point_cluster():
    env = InspectionEnv(batch_size=[32], obs="all", seed=4)
    td = env.reset()
    for _ in range(5):
        td["action"] = torch.zeros(32, 3)
        td = env.step(td)["next"]
        d = td["cluster_direction"]
        assert torch.allclose(d.norm(dim=-1), torch.ones(32, dtype=torch.float64))
        # Some uninspected lit point lies within 90 degrees of the direction.
        from inspection.chief import inspection_points, lit

        pts = inspection_points() / 10
        eligible = ~td["inspected"] & lit(td["sun_angle"], inspection_points())
        best = ((d @ pts.T).masked_fill(~eligible, -2)).max(-1).values
        assert (best > 0).all()


def test_inspected_points_are_the_union_of_the_lit_points_each_state_saw_by_hand():
    """With illumination, a point counts once it is on the deputy's side of the horizon (n·c >= r) and its Sun ray,
    from the point lifted 1e-5 m along n, misses the chief (n·s >= -sqrt(2 r e + e^2) / (r + e)): rebuilt here with
    numpy from the states the env reports, at the reset and after each step. A deputy on the night side sees almost
    nothing lit, so an env that ignored the lighting fails here."""
    env = InspectionEnv(batch_size=[4], obs="all", illumination=True)
    positions = [[-200.0, 0, 0], [0, 200.0, 0], [150.0, 0, 150.0], [0, 0, -200.0]]
    td = env.reset(TensorDict({"position": torch.tensor(positions, dtype=torch.float64),
                               "velocity": torch.zeros(4, 3, dtype=torch.float64),
                               "sun_angle": torch.tensor([[0.0], [0.5], [2.0], [4.0]], dtype=torch.float64)}, [4]),
                   set_state=True)
    normals = env.points.numpy() / 10.0
    r, eps = 10.0, 1e-5
    threshold = -np.sqrt(2 * r * eps + eps**2) / (r + eps)
    seen = np.zeros((4, 99), dtype=bool)
    seen_dark = np.zeros((4, 99), dtype=bool)
    for step in range(4):
        c, theta = td["position"].numpy(), td["sun_angle"].numpy()[:, 0]
        sun = np.stack([np.cos(theta), -np.sin(theta), np.zeros(4)], -1)
        visible = c @ normals.T >= r
        seen |= visible & (sun @ normals.T >= threshold)
        seen_dark |= visible
        assert np.array_equal(td["inspected"].numpy(), seen), step
        td["action"] = torch.zeros(4, 3)
        td = env.step(td)["next"]
    assert seen[0].sum() < seen_dark[0].sum() - 20  # the night side: the lighting decides


def test_all_points_inspected_gives_zero_cluster_direction_and_success():
    env = InspectionEnv(batch_size=[1], obs="all", illumination=False)
    td = env.reset(start(1, [60.0, 0, 0], [0.0, 0.0, 0.0]))
    td["inspected"] = torch.ones(1, 99, dtype=torch.bool)
    td["action"] = torch.zeros(1, 3)
    out = env.step(td)["next"]
    assert out["success"].item() and out["terminated"].item()
    assert torch.equal(out["cluster_direction"], torch.zeros(1, 3, dtype=torch.float64))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"obs": "al"}, "obs must be one of \\['none', 'all'\\], got 'al'"),
        ({"reward": "dense"}, "reward must be one of"),
        ({"reward": {"new_point": 0.1}}, "new_point and delta_v required"),
        ({"reward": {"new_point": 0.1, "delta_v": float("nan")}}, "delta_v must be a finite number"),
        ({"reward": {"new_point": 0.1, "delta_v": 0.1, "bonus": 1}}, "reward terms are"),
        ({"batch_size": [0]}, "batch_size"),
        ({"batch_size": [2, 3]}, "batch_size"),
        ({"dt": -1.0}, "dt"),
        ({"dt": 1e300}, "dt must be at most one orbit \\(6118 s\\), got 1e\\+300"),
        ({"dt": 7000.0}, "dt must be at most one orbit"),
        ({"max_steps": 0}, "max_steps"),
        ({"crash_radius": 20.0, "max_distance": 10.0}, "max_distance"),
        ({"sun_angle_obs": "degrees"}, "sun_angle_obs"),
    ],
)
def test_bad_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        InspectionEnv(**kwargs)


def test_nan_action_is_rejected_and_the_state_is_kept():
    env = InspectionEnv(batch_size=[2], obs="none")
    td = env.reset()
    position = td["position"].clone()
    td["action"] = torch.tensor([[0.0, float("nan"), 0.0], [0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="finite"):
        env.step(td)
    assert torch.equal(td["position"], position)


def test_wrong_action_shape_and_bad_start_state():
    env = InspectionEnv(batch_size=[2], obs="none")
    td = env.reset()
    td["action"] = torch.zeros(2, 2)
    with pytest.raises((ValueError, RuntimeError)):
        env.step(td)
    with pytest.raises(ValueError, match="position must have shape"):
        env.reset(TensorDict({"position": torch.zeros(2, 2), "velocity": torch.zeros(2, 3), "sun_angle": torch.zeros(2, 1)}, [2]))
    with pytest.raises(ValueError, match="velocity must be finite"):
        bad = start(2, [60.0, 0, 0], [float("nan"), 0, 0])
        env.reset(bad)


def test_actions_are_clipped_to_one_newton():
    env = InspectionEnv(batch_size=[1], obs="none")
    td = env.reset(start(1, [0.0, 500.0, 0.0], [0.0, 0.0, 0.0]))
    td["action"] = torch.tensor([[5.0, -3.0, 0.5]])
    out = env.step(td)["next"]
    assert out["delta_v"].item() == pytest.approx(2.5 / 12 * 10)


def test_a_transformed_env_starts_at_a_given_state_too():
    env = TransformedEnv(InspectionEnv(batch_size=[2], obs="all"), observation_norm("all"))
    given = start(2, [21.8, -11.3, 41.8], [0.0, 0.0, 0.0], 3.42)
    td = env.reset(given)
    assert torch.equal(td["position"], given["position"]) and torch.equal(td["sun_angle"], given["sun_angle"])
    assert torch.allclose(td["observation"][:, :3].double(), given["position"] / 100, atol=1e-6)
    fresh = env.reset(given.clone(), set_state=False)
    assert not torch.equal(fresh["position"], given["position"])


def test_auto_resets_renew_only_the_finished_envs():
    env = InspectionEnv(batch_size=[2], obs="all")
    td = env.reset(TensorDict({
        "position": torch.tensor([[15.0, 0, 0], [60.0, 0, 0]], dtype=torch.float64),
        "velocity": torch.tensor([[-1.0, 0, 0], [0.0, 0, 0]], dtype=torch.float64),
        "sun_angle": torch.zeros(2, 1, dtype=torch.float64)}, batch_size=[2]))
    td["action"] = torch.zeros(2, 3)
    stepped, td = env.step_and_maybe_reset(td)
    assert stepped["next", "crash"][0].item() and not stepped["next", "done"][1].item()
    assert torch.equal(td["position"][1], stepped["next", "position"][1])  # running env kept
    assert td["step_count"][0].item() == 0 and 50 <= td["position"][0].norm().item() <= 100  # crashed env renewed
    assert td["step_count"][1].item() == 1


def test_sensor_cache_matches_a_full_recompute_on_long_rollouts():
    """The sensor skips the Lloyd pass of envs whose eligible set did not change since a call that left
    their centres an exact fixed point. On 600 steps x 128 envs of random thrust with resets, every
    step's centres and cluster direction are bitwise those of k-means rerun on every env from the last
    step's centres (the path without the cache), and the cache is in use for most env-steps."""
    from inspection import chief

    B = 128
    env = InspectionEnv(batch_size=[B], obs="all", seed=3)
    td = env.reset()
    g = torch.Generator().manual_seed(4)
    skipped = 0
    for _ in range(600):
        td["action"] = 2 * torch.rand(B, 3, generator=g) - 1
        out, td_next = env.step_and_maybe_reset(td)
        nxt = out["next"]
        eligible = ~nxt["inspected"] & chief.lit(nxt["sun_angle"], env.points)
        fresh = torch.zeros(B, dtype=torch.bool)
        centers, active, _ = chief.kmeans(env.points, eligible, td["cluster_centers"].clone(), fresh)
        assert torch.equal(centers, nxt["cluster_centers"])
        assert torch.equal(chief.nearest_cluster_direction(nxt["position"], centers, active), nxt["cluster_direction"])
        skipped += int((td["cluster_settled"][:, 0] & (td["cluster_eligible"] == eligible).all(-1)).sum())
        td = td_next
    assert skipped > 0.4 * 600 * B


@pytest.mark.parametrize("batch_size", [2.5, True, [0], "4", [2, 3]])
def test_bad_batch_sizes_are_clear_errors(batch_size):
    with pytest.raises(ValueError, match=r"batch_size must be an integer B >= 1 or \[B\], got"):
        InspectionEnv(batch_size=batch_size)
