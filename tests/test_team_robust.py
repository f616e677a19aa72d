"""The team filter's robust margin and the team's lab estimator (docs/teams.md "Robust margin"): the rows protect
the worst case of each deputy's state error, the estimator runs one Kalman filter per vehicle, and the closed-loop
lab wires both."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from inspection.controllers import lqr_control
from inspection.env import GROUP, InspectionEnv
from inspection.lab.emulator import experiment_config, lab_env, run_team
from inspection.lab.estimator import EstimatorParams, MocapKalman
from inspection.lab.frames import LabScale
from inspection.lab.setup import LabSetup
from inspection.rta.filter import InspectionRTA
from inspection.rta.team import MODES, TeamRTA, teammates
from inspection.rta.transform import SafetyFilter

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]
R = 10.0


def random_team(N: int, M: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    scale = torch.tensor([40.0, 40.0, 40.0, 0.4, 0.4, 0.4], dtype=F64)
    states = torch.randn(N, M, 6, dtype=F64, generator=g) * scale
    states[..., :3] += 30.0 * torch.sign(states[..., :3])  # keep off the chief
    return states, torch.randn(N, M, 3, dtype=F64, generator=g)


# ------------------------------------------------------------------ the filter
@pytest.mark.parametrize("discrete_dt", [None, 10.0])
@pytest.mark.parametrize("mode", MODES)
def test_zero_margins_are_the_nominal_filter_bit_for_bit(mode, discrete_dt):
    states, u = random_team(40, 3)
    rta = TeamRTA(mode, discrete_dt=discrete_dt)
    nominal, zero = rta(states, u), rta(states, u, torch.zeros(40, 3, 2, dtype=F64))
    assert torch.equal(nominal["action"], zero["action"]) and torch.equal(nominal["h"], zero["h"])
    assert not torch.equal(nominal["action"], rta(states, u, torch.full((40, 3, 2), 2.0, dtype=F64))["action"])


@pytest.mark.parametrize("mode", MODES)
def test_one_deputy_with_margins_is_the_single_filter_at_its_worst_case(mode):
    """M = 1: the single filter at p' = p̂ − δ_p p̂/|p̂|, v' = v̂ − δ_v p̂/|p̂| (docs/filter.md), written out here."""
    states, u = random_team(50, 1, seed=1)
    delta = torch.rand(50, 1, 2, dtype=F64, generator=torch.Generator().manual_seed(2)) * torch.tensor([3.0, 0.2], dtype=F64)
    p, v = states[:, 0, :3], states[:, 0, 3:]
    n = p / p.norm(dim=-1, keepdim=True)
    worst = torch.cat([p - delta[:, 0, :1] * n, v - delta[:, 0, 1:] * n], -1)
    single = InspectionRTA()(worst, u[:, 0])
    torch.testing.assert_close(TeamRTA(mode)(states, u, delta)["action"][:, 0], single["action"], rtol=1e-12, atol=1e-12)


def test_the_pair_rows_read_the_worst_case_relative_state():
    """Each pair's relative state as the rows read it: Δp' = Δp − (δ_p,i + δ_p,j) n, Δv' = Δv − (δ_v,i + δ_v,j) n
    with n = Δp/|Δp| (closer by both errors, closing faster by both), antisymmetric in i, j."""
    N, M = 30, 4
    states, _ = random_team(N, M, seed=3)
    delta = torch.rand(N, M, 2, dtype=F64, generator=torch.Generator().manual_seed(4)) * torch.tensor([2.0, 0.1], dtype=F64)
    own, others = TeamRTA("centralized").protected_states(states, delta)
    slots = teammates(M)
    for i in range(M):
        for k, j in enumerate(slots[i].tolist()):
            dp, dv = states[:, i, :3] - states[:, j, :3], states[:, i, 3:] - states[:, j, 3:]
            n = dp / dp.norm(dim=-1, keepdim=True)
            dp_worst = dp - (delta[:, i, :1] + delta[:, j, :1]) * n
            dv_worst = dv - (delta[:, i, 1:] + delta[:, j, 1:]) * n
            torch.testing.assert_close(own[:, i] - others[:, i, k], torch.cat([dp_worst, dv_worst], -1),
                                       rtol=1e-12, atol=1e-9)
    gap = (own[:, :, None, :3] - others[..., :3]).norm(dim=-1)
    true_gap = (states[:, :, None, :3] - states[:, slots, :3]).norm(dim=-1)
    pair_delta = delta[:, :, None, 0] + delta[:, slots, 0]
    torch.testing.assert_close(gap, true_gap - pair_delta, rtol=1e-12, atol=1e-9)


def test_bad_margins_are_refused_before_any_work():
    states, u = random_team(4, 2)
    rta = TeamRTA("centralized")
    for bad, match in ((torch.zeros(4, 2, 3, dtype=F64), r"margins must be a tensor of shape \[N, M, 2\]"),
                       (torch.zeros(4, 2, 2), "margins must be float64"),
                       (torch.full((4, 2, 2), -1.0, dtype=F64), r"finite and >= 0 .*teams \[0, 1, 2, 3\]"),
                       (torch.full((4, 2, 2), float("nan"), dtype=F64), "finite and >= 0"),
                       ([[0.0, 0.0]], r"got list")):
        with pytest.raises(ValueError, match=match):
            rta(states, u, bad)
    huge = rta(states, u, torch.full((4, 2, 2), 1e300, dtype=F64))  # a margin that swallows everything: still a box answer
    assert torch.isfinite(huge["action"]).all() and (huge["action"].abs() <= 1.0).all()
    empty = rta(states[:0], u[:0], torch.zeros(0, 2, 2, dtype=F64))
    assert empty["action"].shape == (0, 2, 3)


def closed_loop_module():
    spec = importlib.util.spec_from_file_location("team_filter_closed_loop", ROOT / "benchmarks" / "team_filter_closed_loop.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_with_a_lying_estimate_the_margin_holds_the_true_pairs():
    """12 teams of 3, 400 steps of 0.2 s under the adversary, the filter reading an estimate 0.5 m and 0.05 m/s off
    (every deputy looks farther from its teammate and the chief than it is, lying_estimate): the nominal filter
    lets true pairs inside 10 m, the robust margin of that size does not (either mode)."""
    torch.set_num_threads(1)
    sim = closed_loop_module().simulate
    error = (0.5, 0.05)
    fooled = sim(3, "decentralized", teams=12, steps=400, error=error)
    assert fooled["min_pair_distance"] < R - 0.3, fooled  # the lie is 2 x 0.5 m per pair at most
    for mode in MODES:
        held = sim(3, mode, teams=12, steps=400, error=error, robust=True)
        assert held["min_pair_distance"] >= R and held["min_chief_distance"] >= R, (mode, held)


# ------------------------------------------------------------------ the transform
def test_the_team_transform_adds_sigmas_of_the_groups_std_to_its_margins():
    env = InspectionEnv(batch_size=5, num_deputies=3, seed=0)
    td = env.reset()
    std = torch.rand(5, 3, 2, dtype=F64, generator=torch.Generator().manual_seed(5))
    td[GROUP, "estimate_std"] = std
    u = torch.randn(5, 3, 3, generator=torch.Generator().manual_seed(6))
    td[GROUP, "action"] = u
    states = torch.cat([td[GROUP, "position"], td[GROUP, "velocity"]], -1)
    f = SafetyFilter(mode="centralized", robust_position_margin=0.2, robust_velocity_margin=0.01,
                     robust_std_key="estimate_std", robust_sigmas=2.0)
    applied = f._inv_call(td.clone())[GROUP, "action_applied"]
    expected = TeamRTA("centralized")(states, u.to(F64), torch.tensor([0.2, 0.01], dtype=F64) + 2.0 * std)["action"]
    torch.testing.assert_close(applied, expected, rtol=0, atol=0)
    missing = td.clone()
    del missing[GROUP, "estimate_std"]
    with pytest.raises(KeyError, match="estimate_std"):
        f._inv_call(missing)
    for kwargs, match in (({"robust_position_margin": -1.0}, "robust_position_margin must be a finite number >= 0"),
                          ({"robust_sigmas": float("inf")}, "robust_sigmas must be a finite number >= 0"),
                          ({"mode": "sideways"}, "mode must be one of")):
        with pytest.raises(ValueError, match=match):
            SafetyFilter(**{"mode": "centralized", **kwargs})


# ------------------------------------------------------------------ the lab
@pytest.mark.integration
def test_the_team_estimator_is_one_kalman_filter_per_vehicle_and_m1_the_single_one():
    """M = 1 with the estimator: the single lab's estimate bit for bit; M = 2: each vehicle's estimate is a Kalman
    filter run on that vehicle's measurements alone."""
    experiment = {**experiment_config(2), "rta_settings": ["off"]}
    lab, seed, params = LabSetup(), 3, EstimatorParams()
    env, td, _, scale, ticks = lab_env(experiment, "closed", lab, 6.0, seed, estimator=params)
    x0 = experiment["initial_state"]
    team, tt, _, _, _ = lab_env({**experiment, "initial_position": [x0[:3]], "initial_velocity": [x0[3:]]}, "closed",
                                lab, 6.0, seed, estimator=params)
    for _ in range(ticks):
        for key in ("estimated_position", "estimated_velocity", "estimate_std", "smoothed_position"):
            torch.testing.assert_close(tt[GROUP, key][:, 0], td[key], rtol=0, atol=0)
        u = lqr_control(torch.cat([td["smoothed_position"], td["smoothed_velocity"]], -1))
        td["action"], tt[GROUP, "action"] = u.float(), u.float().unsqueeze(1)
        td, tt = env.step(td)["next"], team.step(tt)["next"]

    course = {**experiment_config("collision_course"), "rta_settings": ["off"], "sun_angle": 0.0}
    scale = LabScale(course["position_scale"], course["time_scale"], lab.origin, lab.rate_hz)
    team, tt, _, _, _ = lab_env(course, "closed", lab, 40 * scale.space_dt, 0, estimator=params)
    kalmans = [MocapKalman(lab.mocap, scale.lab_dt, params.density(lab.quadrotor)) for _ in range(2)]
    for i, k in enumerate(kalmans):
        k.reset(tt[GROUP, "sensed_lab"][:, i, :3])
    for _ in range(40):
        tt[GROUP, "action"] = torch.tensor([[[0.0, 0.5, 0.0], [0.0, -0.5, 0.0]]])
        tt = team.step(tt)["next"]
        for i, k in enumerate(kalmans):
            position, velocity, _ = k.update(tt[GROUP, "sensed_lab"][:, i, :3])
            space = scale.state_to_space(torch.cat([position, velocity], -1))
            torch.testing.assert_close(tt[GROUP, "estimated_position"][:, i], space[:, :3], rtol=1e-12, atol=1e-12)
            torch.testing.assert_close(tt[GROUP, "estimated_velocity"][:, i], space[:, 3:], rtol=1e-12, atol=1e-12)


def short_course(**overrides):
    course = experiment_config("collision_course")
    return {**course, "initial_position": [[0.0, -15.0, 20.0], [0.0, 15.0, 20.0]],
            "initial_velocity": [[0.0, 0.3, 0.0], [0.0, -0.3, 0.0]], "duration": 60.0, **overrides}


@pytest.mark.integration
def test_the_closed_loop_with_the_estimator_and_the_margin_holds_the_pair():
    """The short course in the closed loop, the LQRs on the smoothed estimate and the centralized filter on the
    Kalman estimate with a margin of 3σ: the simulated pair stays >= 10 m; the LQRs alone collide."""
    params = EstimatorParams()
    off = run_team(short_course(), "off", loop="closed", estimator=params)
    on = run_team(short_course(), "centralized", loop="closed", estimator=params, robust=True)
    assert off["pair_distance"].min() < 5.0
    assert on["pair_distance"].min() >= R and on["rta_interventions"] > 0
    with pytest.raises(ValueError, match="robust=true widens the filter's margin"):
        run_team(short_course(), "centralized", loop="closed", robust=True)
    with pytest.raises(ValueError, match="filter_reads=estimate"):
        run_team(short_course(), "centralized", loop="closed", robust=True,
                             estimator=EstimatorParams(filter_reads="smoothed"))


def test_the_lab_margin_is_robust_sigmas_times_each_estimate_sigma():
    """robust_sigmas reaches the team filter: its margins are that many of each deputy's estimate σ (the
    estimator's ``estimate_std``), checked against the σ the lab env wrote on the same tick."""
    from inspection.lab.setup import LabSetup

    lab, course = LabSetup(), {**short_course(), "rta_settings": ["centralized"]}
    env, *_ = lab_env(course, "closed", lab, 10 * course["time_scale"] / lab.rate_hz, 0, estimator=EstimatorParams(),
                      rta_options={"robust_std_key": "estimate_std", "robust_sigmas": 1.5})
    team_filter = next(t for t in env.transform if isinstance(t, SafetyFilter))
    td = env.rollout(3, break_when_any_done=False)
    std = td["next", GROUP, "estimate_std"][:, -1]
    torch.testing.assert_close(team_filter._margins(td["next"][:, -1], (1, 2)), 1.5 * std.to(torch.float64),
                               rtol=0, atol=0)


@pytest.mark.integration
@pytest.mark.parametrize("overrides, message", [
    (["robust=true"], "robust=true widens the filter's margin by the estimator's sigma: add estimator.enabled=true"),
    (["estimator.enabled=true", "robust=true", "rta.robust_sigmas=0"], "rta.robust_sigmas must be > 0"),
    (["estimator.enabled=true", "robust=true", "robust_sigmas=1"], "robust_sigmas is spelled rta.robust_sigmas now"),
])
def test_the_entry_point_refuses_robust_without_the_estimator(tmp_path, overrides, message):
    done = subprocess.run([sys.executable, "-m", "inspection.lab", "+experiment=collision_course",
                           "loop=closed", *overrides, f"hydra.run.dir={tmp_path / 'run'}",
                           f"results={tmp_path / 'x'}"], capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode != 0
    assert message in done.stderr, done.stderr[-800:]
    assert not (tmp_path / "x.json").exists() and not (tmp_path / "run").exists()
