"""A team in the lab (inspection/lab/emulator.py, lab_rta.py): the collision course, the aviary, the lab separation,
and M = 1 against the single lab loop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from inspection.controllers import lqr_control
from inspection.lab.emulator import experiment_config, inside_aviary, lab_env, run_team
from inspection.lab.lab_rta import LabRTAParams, SeparationParams, lab_rta_filter, separation_barriers, team_lab_rta_filter
from inspection.lab.setup import LabSetup
from inspection.env import GROUP

pytestmark = pytest.mark.integration  # lab runs of the team (README: test tiers)

F64 = torch.float64


def course(**overrides):
    return {**experiment_config("collision_course"), **overrides}


# a short course: 30 m apart along-track, closing at 0.3 m/s each; the LQRs alone meet within 60 s
SHORT = dict(initial_position=[[0.0, -15.0, 20.0], [0.0, 15.0, 20.0]],
             initial_velocity=[[0.0, 0.3, 0.0], [0.0, -0.3, 0.0]], duration=60.0)


@pytest.fixture(scope="module")
def short_runs():
    return {name: run_team(course(**SHORT), name) for name in ("off", "decentralized", "centralized")}


def test_the_lqrs_alone_collide(short_runs):
    assert short_runs["off"]["pair_distance"].min() < 5.0  # m: deep inside the 10 m pair sphere


@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_the_team_filter_holds_ten_metres(short_runs, mode):
    run = short_runs[mode]
    assert run["pair_distance"].min() >= 10.0 - 1e-2  # the decentralized leak is mm (docs/teams.md)
    assert run["pair_distance"].min() < 15.0  # the course presses the pair together (the full one to 10.0 m)
    assert run["rta_interventions"] > 0


@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_the_closed_loop_filters_the_measured_state(mode):
    """The closed loop: the LQRs and the team filter read each deputy's motion-capture state, not the simulated one;
    on the short course the filter still holds the simulated pair >= 10 m where the LQRs alone meet (the full
    course's leak on the raw motion capture is in results/lab_collision_course_closed.json)."""
    off = run_team(course(**SHORT), "off", loop="closed")
    on = run_team(course(**SHORT), mode, loop="closed")
    assert off["pair_distance"].min() < 5.0 and on["pair_distance"].min() >= 10.0
    assert on["rta_interventions"] > 0 and inside_aviary(on["quadrotor_lab"])
    open_loop = run_team(course(**SHORT), mode)
    assert not np.array_equal(on["position"], open_loop["position"])  # the measured state steered it
    with pytest.raises(ValueError, match="loop must be one of"):
        run_team(course(**SHORT), mode, loop="sideways")


def test_every_quadrotor_stays_inside_the_aviary(short_runs):
    for run in short_runs.values():
        assert inside_aviary(run["quadrotor_lab"])
        assert np.isfinite(run["quadrotor_lab"]).all()


def test_the_lab_separation_keeps_colliding_deputies_quadrotors_apart(short_runs):
    # the deputies collide in space; their quadrotors stop near d_sep instead (gusts push them a few mm in)
    run = short_runs["off"]
    assert run["quadrotor_pair_distance"].min() > SeparationParams().distance - 0.02
    assert run["lab_rta_interventions"] > 0


def test_three_deputies_in_a_ring():
    ring = dict(initial_position=[[0.0, -15.0, 20.0], [0.0, 15.0, 20.0], [0.0, 0.0, 46.0]],
                initial_velocity=[[0.0] * 3] * 3, duration=40.0)
    off = run_team(course(**ring), "off")
    on = run_team(course(**ring), "centralized")
    assert off["pair_distance"].min() < 10.0
    assert on["pair_distance"].min() >= 10.0 - 1e-2
    assert inside_aviary(off["quadrotor_lab"]) and inside_aviary(on["quadrotor_lab"])


def test_separation_filter_against_the_analytic_rows():
    walls, params = LabRTAParams(), SeparationParams()
    # two vehicles 0.3 m apart on x, closing at 1 m/s: h = sqrt(2 (0.3 - 0.12)) - 1 < 0
    position = torch.tensor([[[-0.15, 0.0, 1.5], [0.15, 0.0, 1.5]]], dtype=F64)
    velocity = torch.tensor([[[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0]]], dtype=F64)
    h = separation_barriers(position, velocity, params)
    assert h[0, 0, 1].item() == pytest.approx(np.sqrt(2 * 0.18) - 1.0)
    assert h[0, 0, 0].item() == np.inf
    out = team_lab_rta_filter(position, velocity, torch.zeros(1, 2, 3, dtype=F64), walls, params)
    # vehicle 0's row: n = -x, n.a_0 >= 0.5 (-alpha h - a_b d_dot / sqrt(2 a_b (d - d_sep))), d_dot = -1
    bound = 0.5 * (-params.alpha * h[0, 0, 1].item() + 1.0 / np.sqrt(2 * 0.18))
    assert out["acceleration"][0, 0, 0].item() == pytest.approx(-bound)
    assert out["acceleration"][0, 1, 0].item() == pytest.approx(bound)
    assert out["intervened"].all()
    # far apart: the walls' filter alone
    position = torch.tensor([[[-0.5, 0.0, 1.5], [0.5, 0.0, 1.5]]], dtype=F64)
    command = torch.randn(1, 2, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    alone = lab_rta_filter(position, torch.zeros_like(position), command, walls)
    both = team_lab_rta_filter(position, torch.zeros_like(position), command, walls, params)
    torch.testing.assert_close(both["acceleration"], alone["acceleration"], rtol=0, atol=0)


def test_the_separation_is_a_setting_of_the_lab_rta():
    """``lab.lab_rta.separation.distance=0.2`` reaches the team's rows, checked against the row of d_sep = 0.2 m
    by hand: two vehicles 0.3 m apart closing at 0.5 m/s, h = sqrt(2 a_b (0.3 - 0.2)) - 0.5."""
    walls = LabSetup.from_config({"lab_rta": {"separation": {"distance": 0.2}}}).lab_rta
    assert walls.separation == SeparationParams(distance=0.2)
    position = torch.tensor([[[-0.15, 0.0, 1.5], [0.15, 0.0, 1.5]]], dtype=F64)
    velocity = torch.tensor([[[0.25, 0.0, 0.0], [-0.25, 0.0, 0.0]]], dtype=F64)
    out = team_lab_rta_filter(position, velocity, torch.zeros(1, 2, 3, dtype=F64), walls)
    h = np.sqrt(2 * 0.1) - 0.5
    bound = 0.5 * (-walls.separation.alpha * h + 0.5 / np.sqrt(2 * 0.1))  # n.a_0 >= bound, n = -x
    assert 0 < bound < min(walls.max_acceleration)  # inside the acceleration box: the row alone decides
    assert out["acceleration"][0, 0, 0].item() == pytest.approx(-bound)
    assert out["acceleration"][0, 1, 0].item() == pytest.approx(bound)
    with pytest.raises(ValueError, match="separation distance must be a positive number"):
        LabSetup.from_config({"lab_rta": {"separation": {"distance": -1.0}}})


def test_at_a_wall_the_pair_rows_and_the_walls_hold_together():
    """Vehicle 0 near the +x wall and moving to it, vehicle 1 closing along the wall: the pair's row for vehicle 0
    pushes partly into the wall. Projecting the pair rows first and clipping at the walls after loses that row
    (the hazard of results/lab_trained_team_open.json); the team projection keeps the pair's whole row (vehicle 1
    takes what vehicle 0 cannot) and the walls, checked against the rows as separation_barriers and the walls
    define them."""
    from inspection.lab.lab_rta import acceleration_bounds
    from inspection.lab.lab_rta import _pair_rows

    walls, params = LabRTAParams(), SeparationParams()
    position = torch.tensor([[[0.84, 0.0, 1.5], [0.80, 0.14, 1.5]]], dtype=F64)
    velocity = torch.tensor([[[0.05, 0.0, 0.0], [0.0, -0.3, 0.0]]], dtype=F64)
    command = torch.zeros(1, 2, 3, dtype=F64)
    _, n, bound = _pair_rows(position, velocity, params)
    rows = lambda a: torch.stack([(n[0, 0, 1] * a[0, 0]).sum() - bound[0, 0, 1],  # noqa: E731
                                  (n[0, 1, 0] * a[0, 1]).sum() - bound[0, 1, 0]])
    limits = acceleration_bounds(position, velocity, walls)
    # the old order: each row's projection, then the walls' clip
    old = command.clone()
    for j in range(2):
        shortfall = (bound[..., j] - (n[..., j, :] * old).sum(-1)).clamp_min(0.0)
        old = old + shortfall.unsqueeze(-1) * n[..., j, :]
    old = lab_rta_filter(position, velocity, old, walls)["acceleration"]
    assert rows(old)[0] < -1e-3  # it loses vehicle 0's pair row
    out = team_lab_rta_filter(position, velocity, command, walls, params)["acceleration"]
    assert rows(out).sum() >= -1e-9  # the two halves together: n_01.(a_0 - a_1) >= 2 bound_01
    assert (out >= limits["bottom"] - 1e-12).all() and (out <= limits["top"] + 1e-12).all()
    assert torch.isclose(old[0, 0, 0], limits["top"][0, 0, 0])  # the wall clipped vehicle 0's x, losing the row


def test_the_team_projection_is_the_joint_qp_against_cvxpy():
    """Three quadrotors close together in the aviary, random states and commands: where the team's QP is feasible
    the filter's answer is its optimum, min sum ||a_i - a_des,i||^2 over every pair's whole row and every vehicle's
    wall bounds, rebuilt here from the barrier formulas of the module doc and solved by cvxpy."""
    cp = pytest.importorskip("cvxpy")
    from inspection.lab.lab_rta import acceleration_bounds

    walls, params = LabRTAParams(), SeparationParams()
    g = torch.Generator().manual_seed(11)
    checked = 0
    for _ in range(40):
        centre = torch.tensor([0.0, 0.0, 1.5], dtype=F64) + 0.4 * (torch.rand(3, dtype=F64, generator=g) - 0.5)
        position = (centre + 0.25 * (torch.rand(3, 3, dtype=F64, generator=g) - 0.5)).unsqueeze(0)
        velocity = 0.4 * (torch.rand(1, 3, 3, dtype=F64, generator=g) - 0.5)
        desired = 2.0 * (torch.rand(1, 3, 3, dtype=F64, generator=g) - 0.5)
        out = team_lab_rta_filter(position, velocity, desired, walls, params)["acceleration"][0]
        limits = acceleration_bounds(position, velocity, walls)
        a = cp.Variable((3, 3))
        rows = []
        for i in range(3):
            for j in range(i + 1, 3):
                dp, dv = (position[0, i] - position[0, j]).numpy(), (velocity[0, i] - velocity[0, j]).numpy()
                d = np.linalg.norm(dp)
                n, d_dot = dp / d, dp @ dv / d
                gap = d - params.distance
                h = np.sign(gap) * np.sqrt(2 * params.braking_acceleration * abs(gap)) + d_dot
                rate = params.braking_acceleration * d_dot / np.sqrt(2 * params.braking_acceleration * abs(gap)) \
                    + (dv @ dv - d_dot**2) / d
                rows.append(n @ (a[i] - a[j]) + rate >= -params.alpha * h)
        box = [a >= limits["bottom"][0].numpy(), a <= limits["top"][0].numpy()]
        problem = cp.Problem(cp.Minimize(cp.sum_squares(a - desired[0].numpy())), rows + box)
        problem.solve(solver=cp.CLARABEL)
        if problem.status != "optimal":
            continue
        checked += 1
        np.testing.assert_allclose(out.numpy(), a.value, atol=2e-5)
    assert checked >= 20


def test_one_deputy_is_the_single_lab_loop_bit_for_bit():
    experiment = {**experiment_config(2), "rta_settings": ["off"]}
    lab, duration, seed = LabSetup(), 20.0, 3
    env, td, _, scale, ticks = lab_env(experiment, "open", lab, duration, seed)
    x0 = experiment["initial_state"]
    team, tt, _, _, _ = lab_env({**experiment, "initial_position": [x0[:3]], "initial_velocity": [x0[3:]]}, "open",
                                lab, duration, seed)
    for _ in range(ticks):
        for key in ("quadrotor_lab", "measured_position", "measured_velocity"):
            torch.testing.assert_close(tt[GROUP, key][:, 0], td[key], rtol=0, atol=0)
        u = lqr_control(torch.cat([td["position"], td["velocity"]], -1))
        td["action"] = u.float()
        tt[GROUP, "action"] = u.float().unsqueeze(1)
        td, tt = env.step(td)["next"], team.step(tt)["next"]
    for key in ("lab_reference", "lab_acceleration", "quadrotor_lab"):
        torch.testing.assert_close(tt[GROUP, key][:, 0], td[key], rtol=0, atol=0)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_the_full_collision_course(mode):
    off, on = run_team(course(), "off"), run_team(course(), mode)
    assert off["pair_distance"].min() < 1.0
    assert on["pair_distance"].min() >= 10.0 - 1e-2
    assert inside_aviary(off["quadrotor_lab"]) and inside_aviary(on["quadrotor_lab"])


# ------------------------------------------------------------------ a trained team
def trained_course(**overrides):
    return {**experiment_config("trained_team"), **overrides}


TEAM_POLICY = Path(__file__).resolve().parents[1] / "inspection" / "policies" / "team_3_all.pt"


@pytest.fixture(scope="module")
def trained_runs():
    """The shipped team of 3 for 120 space s (600 ticks), filter off and centralized."""
    return {name: run_team(trained_course(duration=120.0), name, policy_path=TEAM_POLICY)
            for name in ("off", "centralized")}


def test_the_shipped_team_is_a_slim_team_of_three_that_sees_everything():
    from inspection.team.checkpoint import load_team_checkpoint

    checkpoint = load_team_checkpoint(TEAM_POLICY)
    assert checkpoint["env"]["num_deputies"] == 3 and checkpoint["env"]["obs"] == "all"
    assert checkpoint["env"]["illumination"] and checkpoint["optimizer"] is None and checkpoint["value"] == {}
    assert checkpoint["finished"]


@pytest.mark.parametrize("name", ["off", "centralized"])
def test_a_trained_team_inspects_in_the_lab(trained_runs, name):
    run = trained_runs[name]
    points = run["num_inspected"]
    assert np.all(np.diff(points) >= 0) and points[-1] > points[0]  # the team's set only grows, and grows
    assert run["chief_distance"].min() > 10.0  # no crash
    assert inside_aviary(run["quadrotor_lab"])


def test_the_filtered_trained_team_keeps_its_pairs_apart(trained_runs):
    run = trained_runs["centralized"]
    assert run["pair_distance"].min() >= 10.0 - 1e-6
    assert run["pair_distance"][0] > 10.0


def test_a_team_policy_of_another_size_is_refused():
    two = trained_course(initial_position=[[50.0, 0.0, 25.0], [-25.0, 45.0, -20.0]],
                         initial_velocity=[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], duration=1.0)
    with pytest.raises(ValueError, match="is a team of 3 deputies; the course starts 2"):
        run_team(two, "off", policy_path=TEAM_POLICY)


def test_the_trained_team_course_through_its_entry_point(tmp_path):
    import json
    import subprocess
    import sys

    results = tmp_path / "lab_trained_team"
    out = subprocess.run([sys.executable, "-m", "inspection.lab", "+experiment=trained_team", "duration=20",
                          "experiment.rta_settings=[decentralized]", f"results={results}", f"hydra.run.dir={tmp_path / 'run'}",
                          "progress=false", "progress_every=0.01"],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    # it speaks while it flies: progress lines, the last one at 100 %
    lines = [line for line in (out.stdout + out.stderr).splitlines() if "trained_team open loop, filter decentralized" in line]
    assert len(lines) >= 2 and "100/100 ticks (100 %)" in lines[-1], lines
    data = json.loads(results.with_suffix(".json").read_text())
    row = data["runs"]["decentralized"]
    assert row["min_pair_distance_m"] >= 10.0 - 1e-2 and row["points_inspected"] > 0
    assert data["course"]["policy"] == "team_3_all.pt"
    assert results.with_suffix(".png").is_file()


@pytest.mark.parametrize("overrides, suffix", [([], ""), (["estimator.enabled=true"], "_estimator"),
                                               (["estimator.enabled=true", "robust=true"], "_robust"),
                                               (["estimator.enabled=true", "robust=true", "rta.robust_sigmas=1.5"],
                                                "_robust_1.5sigma")])
def test_the_default_results_name_says_what_the_filter_read(overrides, suffix):
    # a run on the estimate must not overwrite the raw motion capture's file (the names the docs link to)
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from inspection import CONFIG_DIR
    from inspection.lab.schema import register
    from inspection.runs import register_resolvers

    register()
    register_resolvers()
    with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("lab", overrides=["+experiment=collision_course", "loop=closed", *overrides])
    assert OmegaConf.to_container(cfg, resolve=True)["results"] == f"lab_collision_course_closed{suffix}"


def test_the_team_lab_writes_into_its_run_folder_not_into_results(tmp_path):
    """Run from a clone, the default results name went to results/ and overwrote a tracked file: now a bare name
    goes into the run's folder, and the folder it prints; results/ is written only when ``results=`` says so."""
    import subprocess
    import sys

    tracked = tmp_path / "results" / "lab_collision_course_open.json"
    tracked.parent.mkdir()
    tracked.write_text("tracked")
    run = tmp_path / "run"
    out = subprocess.run([sys.executable, "-m", "inspection.lab", "+experiment=collision_course",
                          "duration=20", "experiment.rta_settings=[off]", "figures=false", f"hydra.run.dir={run}", "progress=false"],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert tracked.read_text() == "tracked" and sorted(tracked.parent.iterdir()) == [tracked]
    written = run / "lab_collision_course_open.json"
    assert written.is_file() and f"wrote {written}" in out.stdout


def test_the_old_team_lab_command_names_the_new_one(tmp_path):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "inspection.lab.team", "+team_experiment=collision_course"],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 2 and out.stdout == "" and not list(tmp_path.iterdir())
    assert out.stderr.strip().splitlines() == ["error: a team flies in the lab with: python -m inspection.lab "
                                               "+experiment=collision_course|trained_team (docs/teams.md)"]
