"""The closed loop's state estimator and the filter's robust margin (docs/lab.md "State estimation", docs/filter.md
"Robust margin"): the estimate inside its own 3σ, the true state kept safe under an adversarial bounded error,
a zero margin that changes nothing."""

import numpy as np
import pytest
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from inspection.controllers import lqr_control
from inspection.factory import make_env
from inspection.lab import emulator
from inspection.lab.estimator import EstimatorParams, MocapKalman
from inspection.lab.mocap import MocapParams
from inspection.rta.robust import worst_case_state
from inspection.rta.transform import SafetyFilter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT_2 = emulator.experiment_config(2)


# ------------------------------------------------------------------ estimator
@pytest.fixture(scope="module")
def closed_loop_with_estimator():
    return emulator.run(EXPERIMENT_2, emulator.lqr_controller(), "closed", duration=300.0, seed=3,
                        estimator=EstimatorParams())


def test_the_estimate_is_inside_its_own_three_sigma_on_99_percent_of_ticks(closed_loop_with_estimator):
    rec = closed_loop_with_estimator
    scale, origin = float(rec["meta_position_scale"]), np.asarray(rec["meta_origin"])
    true_position = (rec["quadrotor_lab"][:, :3] - origin) * scale  # the vehicle, in space units
    true_velocity = rec["quadrotor_lab"][:, 3:] * scale / float(rec["meta_time_scale"])
    estimate, std = rec["estimated_state"], rec["estimate_std"]
    assert np.isfinite(estimate).all() and (std > 0).all()
    position_inside = (np.abs(estimate[:, :3] - true_position) <= 3 * std[:, :1]).all(-1).mean()
    velocity_inside = (np.abs(estimate[:, 3:] - true_velocity) <= 3 * std[:, 1:]).all(-1).mean()
    assert position_inside >= 0.99 and velocity_inside >= 0.99, (position_inside, velocity_inside)
    # and it beats the finite-difference velocity the paper's closed loop used
    raw = np.sqrt(((rec["sensed_state"][:, 3:] - true_velocity) ** 2).mean())
    ours = np.sqrt(((estimate[:, 3:] - true_velocity) ** 2).mean())
    assert ours < raw / 1.5, (ours, raw)


def test_a_still_vehicle_converges_to_the_noise_floor():
    """Constant position, white noise of 0.15 mm: the position 1σ falls below the raw noise, the estimate
    stays within 3σ of the truth and the velocity near 0."""
    mocap = MocapParams(position_std_per_speed=0.0)
    kalman = MocapKalman(mocap, 0.02, jerk_density=1e-3)  # a calm vehicle: the filter averages
    generator = torch.Generator().manual_seed(0)
    truth = torch.tensor([[0.3, -0.2, 1.5]], dtype=torch.float64).expand(64, 3)
    kalman.reset(truth)
    for _ in range(500):
        measured = truth + mocap.position_std * torch.randn(truth.shape, dtype=torch.float64, generator=generator)
        position, velocity, std = kalman.update(measured)
    assert (std[:, 0] < mocap.position_std).all()
    assert ((position - truth).abs() <= 3 * std[:, :1]).float().mean() >= 0.95
    assert ((velocity.abs() <= 3 * std[:, 1:]).float().mean()) >= 0.95


def test_estimator_settings_are_checked():
    with pytest.raises(ValueError, match="jerk_density must be None or > 0, got -1"):
        EstimatorParams(jerk_density=-1)
    with pytest.raises(ValueError, match="jerk_factor must be > 0"):
        EstimatorParams(jerk_factor=0.0)


# -------------------------------------------------------------- robust margin
def test_the_worst_case_state_is_closer_and_closing_faster_by_the_margins():
    generator = torch.Generator().manual_seed(1)
    state = torch.randn(1000, 6, dtype=torch.float64, generator=generator) * torch.tensor([40.0] * 3 + [0.5] * 3)
    state[:, :3] += 15.0 * state[:, :3] / state[:, :3].norm(dim=-1, keepdim=True)  # at least 15 m out
    worst = worst_case_state(state, 2.0, 0.1)
    d, d_worst = state[:, :3].norm(dim=-1), worst[:, :3].norm(dim=-1)
    torch.testing.assert_close(d_worst, d - 2.0)
    radial = (state[:, :3] * state[:, 3:]).sum(-1) / d
    radial_worst = (worst[:, :3] * worst[:, 3:]).sum(-1) / d_worst
    torch.testing.assert_close(radial_worst, radial - 0.1)
    assert torch.equal(worst_case_state(state, 0.0, 0.0), state)  # no margin: the state itself, bit for bit
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="robust margins must be finite and >= 0"):
            worst_case_state(state, bad)
    with pytest.raises(ValueError, match="robust_position_margin must be a finite number >= 0, got -0.5"):
        SafetyFilter(robust_position_margin=-0.5)


class AdversarialEstimate(Transform):
    """Writes ``estimated_position`` / ``estimated_velocity``: the true state plus an error of norm at most
    (δ_p, δ_v), chosen to fool the filter: radially outward (it believes the deputy farther and opening),
    or, with ``mode="flip"``, outward and inward by turns, or ``"random"``, any direction in the ball."""

    def __init__(self, position_error: float, velocity_error: float, mode: str = "outward", seed: int = 0):
        super().__init__(in_keys=[], out_keys=["estimated_position", "estimated_velocity"])
        self.errors, self.mode, self.calls = (position_error, velocity_error), mode, 0
        self.generator = torch.Generator().manual_seed(seed)

    def _write(self, out: TensorDictBase) -> TensorDictBase:
        p, v = out["position"], out["velocity"]
        direction = p / p.norm(dim=-1, keepdim=True)
        if self.mode == "flip":
            direction = direction * (1.0 if self.calls % 2 == 0 else -1.0)
        elif self.mode == "random":
            direction = torch.randn(p.shape, dtype=p.dtype, generator=self.generator)
            direction = direction / direction.norm(dim=-1, keepdim=True)
        self.calls += 1
        out.set("estimated_position", p + self.errors[0] * direction)
        out.set("estimated_velocity", v + self.errors[1] * direction)
        return out

    def _reset(self, tensordict, tensordict_reset):
        return self._write(tensordict_reset)

    def _step(self, tensordict, next_tensordict):
        return self._write(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in ("estimated_position", "estimated_velocity"):
            observation_spec[key] = Unbounded(shape=(*observation_spec.shape, 3), dtype=torch.float64)
        return observation_spec


def closest_approach(margin: tuple[float, float], error: tuple[float, float], mode: str, steps: int = 2500) -> float:
    """The LQR of experiment 2 driving 16 deputies to the chief, 0.2 s steps, the filter reading an
    adversarial estimate: the true deputies' minimum distance (m)."""
    env = make_env("none", 16, env={"dt": 0.2, "max_steps": steps + 1, "illumination": False},
                   transforms=[AdversarialEstimate(*error, mode=mode),
                               SafetyFilter(position_key="estimated_position", velocity_key="estimated_velocity",
                                            robust_position_margin=margin[0], robust_velocity_margin=margin[1])],
                   seed=0)
    generator = torch.Generator().manual_seed(7)
    direction = torch.randn(16, 3, dtype=torch.float64, generator=generator)
    start = 40.0 * direction / direction.norm(dim=-1, keepdim=True)
    from tensordict import TensorDict

    td = env.reset(TensorDict({"position": start, "velocity": torch.zeros(16, 3, dtype=torch.float64),
                               "sun_angle": torch.zeros(16, 1, dtype=torch.float64)}, batch_size=[16]), set_state=True)
    closest = float("inf")
    for _ in range(steps):
        td["action"] = lqr_control(torch.cat([td["estimated_position"], td["estimated_velocity"]], -1))
        td = env.step(td)["next"]
        closest = min(closest, float(td["position"].norm(dim=-1).min()))
    return closest


@pytest.mark.integration
@pytest.mark.parametrize("mode", ["outward", "flip", "random"])
def test_the_margin_keeps_the_true_state_safe_under_an_adversarial_bounded_error(mode):
    error = (1.0, 0.05)  # m, m/s: the bound the margin assumes, and what the adversary uses to the full
    assert closest_approach(error, error, mode) >= 10.0 - 1e-3


@pytest.mark.integration
def test_without_the_margin_the_same_adversary_gets_in():
    assert closest_approach((0.0, 0.0), (1.0, 0.05), "outward") < 9.5


def test_a_zero_margin_reproduces_the_nominal_lab_run_bit_for_bit():
    nominal = emulator.run(EXPERIMENT_2, emulator.lqr_controller(), "closed", duration=40.0, seed=1)
    zero = emulator.run(EXPERIMENT_2, emulator.lqr_controller(), "closed", duration=40.0, seed=1,
                        rta_options={"robust_position_margin": 0.0, "robust_velocity_margin": 0.0})
    for key in ("simulated_state", "thrust", "quadrotor_lab", "h"):
        assert np.array_equal(nominal[key], zero[key]), key


@pytest.mark.integration
def test_the_robustness_study_runs_every_setting_and_refuses_bad_arguments(tmp_path):
    import json
    import subprocess
    import sys

    out = tmp_path / "study"
    done = subprocess.run([sys.executable, "-m", "inspection.lab.robustness", "--vehicles", "2", "--duration", "4",
                           "--out", str(out)], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads((out / "robustness.json").read_text())
    settings = [(r["experiment"], r["setting"]) for r in result["rows"]]
    # experiment 2 in its six settings, 3 in four, 1 (no filter) in the three that are not filter-only
    assert len(settings) == 6 + 4 + 3 and all(r["vehicles"] == 2 for r in result["rows"])
    assert (1, "closed + estimator, filter on smoothed + discrete") not in settings
    assert (3, "closed + estimator, filter on smoothed + discrete") in settings
    # every row's true-vehicle distance is a real distance from the start (~48 m) after 4 s
    assert all(40.0 < r["min_quadrotor_distance_m"] < 60.0 for r in result["rows"])
    for name in ("robustness.md", "distance_experiment_2.png", "thrust_experiment_1.png", "thrust_experiment_3.png"):
        assert (out / name).is_file(), name
    for bad, message in ((["--vehicles", "0"], "--vehicles must be >= 1, got 0"),
                         (["--duration", "-1"], "--duration must be a positive number"),
                         (["--robust-margin", "nan"], "--robust-margin must be >= 0 m")):
        refused = subprocess.run([sys.executable, "-m", "inspection.lab.robustness", *bad, "--out", str(tmp_path / "x")],
                                 cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.integration
def test_the_nnc_comparison_flies_every_nnc_on_the_same_noise_draws(tmp_path):
    """The shipped NNC under two names (one by path): the same noise draws give the same numbers, row for row."""
    import json
    import subprocess
    import sys

    out = tmp_path / "compare"
    args = [sys.executable, "-m", "inspection.lab.robustness", "--vehicles", "2", "--duration", "6", "--out", str(out),
            "--nnc", "shipped=shipped", "--nnc", f"again={ROOT / 'inspection' / 'policies' / 'baseline_none.pt'}",
            "--settings", "open", "closed + estimator"]
    done = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads((out / "robustness.json").read_text())
    rows = {(r["experiment"], r["setting"], r["nnc"]): r for r in result["rows"]}
    assert len(rows) == 2 * 2 * 2
    for (number, setting, nnc), row in rows.items():
        if nnc == "again":
            twin = rows[(number, setting, "shipped")]
            for key in ("min_quadrotor_distance_m", "delta_v", "thrust_total_variation", "points_inspected"):
                assert row[key] == twin[key], (number, setting, key)
    assert (out / "thrust_experiment_3.png").is_file() and "| shipped |" in (out / "robustness.md").read_text()
    for bad, message in ((["--nnc", "x"], "--nnc takes NAME=PATH"), (["--nnc", f"x={tmp_path}"], "no checkpoint there"),
                         (["--settings", "open"], "give --nnc too")):
        refused = subprocess.run([sys.executable, "-m", "inspection.lab.robustness", *bad, "--out", str(tmp_path / "y")],
                                 cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr
    assert not (tmp_path / "y").exists()


def test_the_filter_on_the_smoothed_estimate_reads_it_and_refuses_the_robust_margin():
    smoothed = EstimatorParams(filter_reads="smoothed")
    env, td, seen, _, _ = emulator.lab_env(EXPERIMENT_2, "closed", emulator.LabSetup(), 10.0, 0, "wrapped", {},
                                          smoothed, 1)
    safety = next(t for t in env.transform if isinstance(t, SafetyFilter))
    assert (safety.position_key, safety.velocity_key) == ("smoothed_position", "smoothed_velocity")
    assert seen == ("smoothed_position", "smoothed_velocity")  # the controller's, as before
    with pytest.raises(ValueError, match="filter_reads"):
        EstimatorParams(filter_reads="raw")
    with pytest.raises(ValueError, match="no honest σ"):
        emulator.run(EXPERIMENT_2, emulator.lqr_controller(), "closed", duration=1.0, estimator=smoothed,
                     rta_options={"robust_std_key": "estimate_std"})


# ------------------------------------------------------------------ the lab study's claims (slow)
@pytest.mark.slow
def test_experiment_3_with_the_filter_on_the_smoothed_estimate_keeps_its_points_and_stops_the_chatter():
    """docs/lab.md "State estimation" with the shipped NNC, on 10 noise draws: the paper's closed loop loses
    points and its thrust chatters; the filter on the controller's smoothed estimate with discrete rows at the
    tick keeps the points within 5 of the open loop and the total variation 10x below the paper's closed loop."""
    from inspection.lab.robustness import controller_of, options

    config = emulator.experiment_config(3)
    controller, sun_angle_obs = controller_of(config)
    runs = {setting: emulator.run_vehicles(config, controller, vehicles=10, duration=3000.0, seed=1,
                                           sun_angle_obs=sun_angle_obs, **options(setting, 0.0))
            for setting in ("open", "closed (the paper's)", "closed + estimator, filter on smoothed + discrete")}
    points = {s: float(r["points_inspected"].mean()) for s, r in runs.items()}
    variation = {s: float(r["thrust_total_variation"].mean()) for s, r in runs.items()}
    assert points["closed (the paper's)"] < points["open"] - 10, points  # the loss this setting removes
    assert points["closed + estimator, filter on smoothed + discrete"] >= points["open"] - 5, points
    assert variation["closed + estimator, filter on smoothed + discrete"] * 10 <= variation["closed (the paper's)"], variation
