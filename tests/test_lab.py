"""Lab building blocks: scaling, quadrotor tracking, lab RTA, motion capture, experiment configs."""

import dataclasses
import enum
import math
import re

import pytest
import torch
from conftest import experiment_config

from inspection import CONFIG_DIR
from inspection import dynamics
from inspection.lab import quadrotor
from inspection.lab.frames import LabScale
from inspection.lab.lab_rta import LabRTA, LabRTAParams, lab_rta_filter
from inspection.lab.mocap import MocapParams, MotionCapture

CONF = CONFIG_DIR
F64 = torch.float64


pytestmark = pytest.mark.usefixtures("one_thread")
_experiment = experiment_config


# --- frames -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("position_scale,time_scale", [(65, 10), (300, 20), (65, 15), (100, 20), (0.37, 3.1)])
def test_scaling_round_trip(position_scale, time_scale):
    scale = LabScale(position_scale, time_scale, origin=(0.3, -0.2, 1.5))
    state = torch.randn(1000, 6, dtype=F64, generator=torch.Generator().manual_seed(0)) * 300
    lab = scale.state_to_lab(state)
    assert torch.allclose(lab[:, :3], state[:, :3] / position_scale + torch.tensor([0.3, -0.2, 1.5], dtype=F64))
    assert (scale.state_to_space(lab) - state).abs().max() < 1e-12
    acc = state[:, 3:] * 1e-3
    assert (scale.acceleration_to_space(scale.acceleration_to_lab(acc)) - acc).abs().max() < 1e-12
    assert abs(scale.time_to_space(scale.time_to_lab(1234.5)) - 1234.5) < 1e-12


def test_lab_velocity_and_acceleration_are_derivatives_of_scaled_motion():
    """v_lab, a_lab from the formulas equal differences of p_lab over lab time, for a CW trajectory."""
    scale = LabScale(65, 10)
    A, _ = dynamics.cw_matrices()
    x0 = torch.tensor([21.8, -11.3, 41.8, 0.3, -0.2, 0.1], dtype=F64)
    h_space = 0.01
    xs = torch.stack([dynamics.step(x0, torch.zeros(3, dtype=F64), h_space * k) if k else x0 for k in (0, 1, 2)])
    p_lab = scale.position_to_lab(xs[:, :3])
    h_lab = scale.time_to_lab(h_space)
    v_fd = (p_lab[2] - p_lab[0]) / (2 * h_lab)
    a_fd = (p_lab[2] - 2 * p_lab[1] + p_lab[0]) / h_lab**2
    assert torch.allclose(v_fd, scale.velocity_to_lab(xs[1, 3:]), atol=1e-9)
    a_space = (A @ xs[1])[3:]
    assert torch.allclose(a_fd, scale.acceleration_to_lab(a_space), rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("experiment", [1, 2, 3, 4, 5, 6])
def test_a_lab_tick_advances_space_time_by_time_scale_over_50(experiment):
    cfg = _experiment(experiment)
    scale = LabScale(cfg["position_scale"], cfg["time_scale"])
    assert scale.space_dt == pytest.approx(cfg["time_scale"] / 50, rel=1e-15)
    assert scale.time_to_space(scale.lab_dt) == pytest.approx(cfg["time_scale"] / 50, rel=1e-15)
    # 50 ticks of the deputy = one lab second = S_t space seconds of the same dynamics
    x = torch.tensor(cfg["initial_state"], dtype=F64)
    u = torch.tensor([0.3, -0.5, 0.2], dtype=F64)
    y = x
    for _ in range(50):
        y = dynamics.step(y, u, scale.space_dt)
    assert (y - dynamics.step(x, u, cfg["time_scale"])).abs().max() < 1e-9


@pytest.mark.parametrize("bad", [0, -65, 0.0, float("nan"), float("inf")])
def test_nonpositive_scale_raises(bad):
    with pytest.raises(ValueError, match="position_scale"):
        LabScale(bad, 10)
    with pytest.raises(ValueError, match="time_scale"):
        LabScale(65, bad)
    with pytest.raises(ValueError, match=re.escape(repr(bad))):
        LabScale(bad, 10)


# --- quadrotor ----------------------------------------------------------------------------------------
def _track_circle(feedback="onboard", seconds=20.0, seed=0, radius=0.7, speed=1.0, params=quadrotor.QuadrotorParams()):
    """Mean and max tracking error (m) of a horizontal circle, the position loop, lab RTA and plant."""
    gen = torch.Generator().manual_seed(seed)
    dt, w = 0.02, speed / radius
    centre = torch.tensor([0.0, 0.0, 1.5], dtype=F64)

    def reference(t):
        c, s = math.cos(w * t), math.sin(w * t)
        return (centre + radius * torch.tensor([c, s, 0.0], dtype=F64),
                speed * torch.tensor([-s, c, 0.0], dtype=F64),
                speed * w * torch.tensor([-c, -s, 0.0], dtype=F64))

    p0, v0, _ = reference(0.0)
    state = quadrotor.hover(p0, v0)
    mocap = MotionCapture(MocapParams(), dt, gen)
    mocap.reset(p0, v0)
    rta = LabRTA()
    errors = []
    for k in range(int(seconds / dt)):
        p_ref, v_ref, a_ref = reference(k * dt)
        p_m, v_m = mocap.measure(state.position, state.velocity)
        p_fb, v_fb = (p_m, v_m) if feedback == "measured" else (state.position, state.velocity)
        command = quadrotor.tracking_acceleration(p_fb, v_fb, p_ref, v_ref, a_ref, params)
        errors.append(float((state.position - p_ref).norm()))
        state = quadrotor.step(state, rta(p_fb, v_fb, command)["acceleration"], dt, params, gen)
    errors = torch.tensor(errors[50:])  # after the first second
    return float(errors.mean()), float(errors.max())


def test_quadrotor_tracks_a_circle_at_1_m_per_s_within_2_cm():
    mean, peak = _track_circle()
    assert 1e-3 < mean < 0.02, mean  # the model is neither perfect nor off the paper's proxy
    assert peak < 0.05


def test_quadrotor_tracking_degrades_without_feedforward_and_with_raw_mocap():
    """The check can fail: a sluggish loop or late, noisy feedback tracks worse."""
    mean, _ = _track_circle()
    slow, _ = _track_circle(params=quadrotor.QuadrotorParams(natural_frequency=1.5))
    raw, _ = _track_circle(feedback="measured")
    assert slow > 0.02 > mean
    assert raw > mean


def test_tilt_and_vertical_limits():
    params = quadrotor.QuadrotorParams(max_tilt=math.radians(20), max_vertical_acceleration=3.0)
    a = quadrotor.realizable_acceleration(torch.tensor([[30.0, 40.0, 10.0], [0.1, 0.0, -0.2]], dtype=F64), params)
    assert a[0, 2] == 3.0
    assert float(a[0, :2].norm()) == pytest.approx((9.81 + 3.0) * math.tan(math.radians(20)))
    assert float(a[0, 0] / a[0, 1]) == pytest.approx(0.75)
    assert torch.equal(a[1], torch.tensor([0.1, 0.0, -0.2], dtype=F64))


# --- lab RTA ---------------------------------------------------------------------------------------
def _fly_into_walls(use_rta, ticks=400, batch=64):
    """Quadrotors chasing a reference that runs 4 m out from the centre at 1.5 m/s, random directions."""
    gen = torch.Generator().manual_seed(1)
    start = torch.zeros(batch, 3, dtype=F64)
    start[:, 2] = 1.5
    direction = torch.randn(batch, 3, dtype=F64, generator=gen)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    state, rta, dt = quadrotor.hover(start), LabRTA(), 0.02
    low = torch.full((3,), math.inf, dtype=F64)
    high = -low
    for k in range(ticks):
        t = k * dt
        moving = t < 4.0 / 1.5
        ref = start + direction * min(1.5 * t, 4.0)
        command = quadrotor.tracking_acceleration(state.position, state.velocity, ref,
                                                  direction * 1.5 * moving, torch.zeros_like(ref))
        if use_rta:
            command = rta(state.position, state.velocity, command)["acceleration"]
        state = quadrotor.step(state, command, dt, generator=gen)
        low = torch.minimum(low, state.position.min(0).values)
        high = torch.maximum(high, state.position.max(0).values)
    return low, high, rta


def test_lab_rta_keeps_quadrotor_commanded_into_walls_inside_the_aviary():
    params = LabRTAParams()
    walls_lo, walls_hi = torch.tensor(params.lower, dtype=F64), torch.tensor(params.upper, dtype=F64)
    low, high, rta = _fly_into_walls(use_rta=True)
    assert (low > walls_lo).all() and (high < walls_hi).all(), (low, high)
    # inside the keep-in box up to the overshoot of the attitude lag and gusts
    keep_lo, keep_hi = params.keep_in(low)
    assert (low > keep_lo - 0.03).all() and (high < keep_hi + 0.03).all(), (low, high)
    assert rta.interventions > 0
    low, high, _ = _fly_into_walls(use_rta=False)
    assert (low < walls_lo).any() or (high > walls_hi).any()  # without it they hit the walls


def test_lab_rta_passes_safe_commands_and_counts():
    rta = LabRTA()
    p = torch.tensor([[0.0, 0.0, 1.5], [0.84, 0.0, 1.5]], dtype=F64)
    v = torch.tensor([[0.05, 0.0, 0.0], [0.5, 0.0, 0.0]], dtype=F64)
    a = torch.tensor([[0.3, -0.2, 0.1], [0.3, 0.0, 0.0]], dtype=F64)
    out = rta(p, v, a)
    assert torch.equal(out["acceleration"][0], a[0]) and not out["intervened"][0]
    assert out["intervened"][1] and out["acceleration"][1, 0] == -2.0  # at the keep-in edge: brake hard
    assert rta.interventions == 1
    too_hard = rta(p[:1], v[:1], torch.tensor([[5.0, -5.0, 0.0]], dtype=F64))
    assert torch.equal(too_hard["acceleration"][0], torch.tensor([2.0, -2.0, 0.0], dtype=F64))
    assert rta.interventions == 2


def test_lab_rta_is_finite_on_and_outside_the_boundary():
    params = LabRTAParams()
    p = torch.tensor([[0.85, 0.0, 1.5], [-0.85, -0.85, 0.15], [1.2, 0.0, 3.5], [0.85, 0.0, 1.5]], dtype=F64)
    v = torch.tensor([[0.0, 0.0, 0.0], [-0.3, 0.2, 0.0], [1.0, 0.0, 1.0], [-0.2, 0.0, 0.0]], dtype=F64)
    out = lab_rta_filter(p, v, torch.zeros_like(p), params)
    assert torch.isfinite(out["acceleration"]).all() and torch.isfinite(out["h"]).all()
    assert out["infeasible"][2] and torch.equal(out["acceleration"][2], torch.tensor([-2.0, 0.0, -2.0], dtype=F64))
    assert out["acceleration"][1, 0] > 0 and out["acceleration"][1, 2] >= 0
    assert not out["intervened"][3]  # moving away from the wall


# --- motion capture ---------------------------------------------------------------------------------
def test_mocap_noise_latency_and_velocity_from_differences():
    params = MocapParams(latency_ticks=2)
    mocap = MotionCapture(params, dt=0.02, generator=torch.Generator().manual_seed(2))
    n = 4000
    still = torch.full((n, 3), 0.5, dtype=F64)
    mocap.reset(still)
    p_m, v_m = mocap.measure(still, torch.zeros_like(still))
    position_std, velocity_std = float((p_m - still).std()), float(v_m.std())
    assert position_std == pytest.approx(0.15e-3, rel=0.05)
    assert velocity_std == pytest.approx(math.sqrt(2) * 0.15e-3 / 0.02, rel=0.05)
    assert velocity_std > position_std / 0.02  # differences amplify the noise by ~1/dt

    quiet = MotionCapture(MocapParams(position_std=0.0, position_std_per_speed=0.0, latency_ticks=2), dt=0.02)
    quiet.reset(torch.zeros(3, dtype=F64))
    measured = []
    for k in range(6):  # a ramp at 1 m/s
        p = torch.tensor([0.02 * k, 0.0, 0.0], dtype=F64)
        measured.append(quiet.measure(p, torch.tensor([1.0, 0.0, 0.0], dtype=F64)))
    assert [round(float(m[0][0]), 6) for m in measured] == [0.0, 0.0, 0.0, 0.02, 0.04, 0.06]
    assert float(measured[-1][1][0]) == pytest.approx(1.0)  # differences give the (late) velocity

    moving = MotionCapture(MocapParams(), dt=0.02, generator=torch.Generator().manual_seed(3))
    fast = torch.tensor([[1.0, 0.0, 0.0]], dtype=F64).expand(n, 3)
    moving.reset(still, fast)
    p_fast, _ = moving.measure(still, fast)
    dynamic = float((p_fast - still).norm(dim=-1).mean())
    assert 3 * 0.15e-3 < dynamic < 2e-3  # < 2 mm dynamic error at 1 m/s, well above static


def test_mocap_take_restarts_the_masked_vehicles_from_another_system():
    """``take``: vehicle 0 continues from the other system (its latency buffer and last measurement), vehicle 1 from
    its own. Noiseless, latency 1 tick: the first measurement is each buffer's start, the next the new position,
    whose velocity differences against that start (hand values)."""
    quiet = MocapParams(position_std=0.0, position_std_per_speed=0.0, latency_ticks=1)
    own, other = MotionCapture(quiet, dt=0.02), MotionCapture(quiet, dt=0.02)
    own.reset(torch.tensor([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], dtype=F64))
    other.reset(torch.tensor([[5.0, 0.0, 0.0], [6.0, 0.0, 0.0]], dtype=F64))
    own.take(other, torch.tensor([True, False]))
    now, still = torch.full((2, 3), 9.0, dtype=F64), torch.zeros(2, 3, dtype=F64)
    position, velocity = own.measure(now, still)
    assert position[:, 0].tolist() == [5.0, 2.0] and velocity.abs().max() == 0.0
    position, velocity = own.measure(now, still)
    assert position[:, 0].tolist() == [9.0, 9.0]
    assert velocity[:, 0].tolist() == pytest.approx([(9.0 - 5.0) / 0.02, (9.0 - 2.0) / 0.02])


# --- experiment configs -------------------------------------------------------------------------------
def test_experiment_configs_match_the_paper_table():
    table = {1: ("nnc", "baseline_none", False, False, 65, 10), 2: ("lqr", None, True, False, 65, 10),
             3: ("nnc", "baseline_none", True, False, 65, 10), 4: ("nnc", "baseline_all", False, True, 300, 20),
             5: ("nnc", "best_none", True, True, 65, 15), 6: ("nnc", "best_all", True, True, 100, 20)}
    for i, row in table.items():
        cfg = _experiment(i)
        assert (cfg["controller"], cfg["policy"], cfg["rta_settings"][0] == "on", cfg["illumination"],
                cfg["position_scale"], cfg["time_scale"]) == row
        assert cfg["obs"] == ("all" if i in (4, 6) else "none")
        assert cfg["initial_state"] == [21.8, -11.3, 41.8, 0.0, 0.0, 0.0] and cfg["sun_angle"] == 3.42


def test_an_experiment_read_without_hydra_is_the_one_hydra_composes():
    """``emulator.experiment_config`` (the robustness study's and the tests' reader) composes an experiment's
    defaults (the shared start, conf/experiment/_common.yaml) as ``+experiment=N`` does."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from inspection.lab import schema as lab_schema
    from inspection.lab.emulator import experiment_config

    lab_schema.register()  # as the lab's entry point does before Hydra composes (else this test passes only after one)
    with initialize_config_dir(str(CONF), version_base="1.3"):
        for i in range(1, 7):
            composed = OmegaConf.to_container(compose("lab", overrides=[f"+experiment='{i}'"]).experiment)
            assert experiment_config(i) == composed


def test_the_lab_schemas_pickle_by_reference():
    """Hydra's joblib and Slurm launchers send the ConfigStore to their workers by cloudpickle, which sends a class
    by value unless a module holds it under its name; by value, the mirrored schemas' MISSING defaults come back
    as other objects and the workers cannot compose the lab group."""
    import pickle

    from inspection.lab import schema

    mirrored = [schema.LabSchema, schema.EstimatorSchema]
    nested = [f.type for cls in mirrored for f in dataclasses.fields(cls) if dataclasses.is_dataclass(f.type)]
    assert len(nested) >= 3  # the lab's rta, quadrotor and mocap blocks
    nested += [f.type for cls in nested for f in dataclasses.fields(cls) if dataclasses.is_dataclass(f.type)]
    assert schema.SeparationParamsSchema in nested  # the lab RTA's separation of a team's quadrotors
    for cls in [*mirrored, *nested, schema.LabConfig, schema.Loop, schema.LoopSetting,
                schema.Controller]:
        assert pickle.loads(pickle.dumps(cls)) is cls


def test_the_schemas_of_every_entry_point_pickle_by_reference():
    """As the lab's: the entry points' schemas (one deputy's and a team's) and their choice enums come back as themselves."""
    import pickle

    from inspection import schema

    for cls in [*schema.ENTRY_POINTS.values(), *(v for v in vars(schema).values()
                                                 if isinstance(v, type) and issubclass(v, enum.Enum))]:
        assert pickle.loads(pickle.dumps(cls)) is cls, cls
