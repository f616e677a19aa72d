"""The lab emulation end to end: the six experiments on short horizons, open and closed loop, LabNoise."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import experiment_config
from hydra import compose, initialize_config_dir
from hydra.errors import MissingConfigException
from omegaconf import OmegaConf
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from inspection.factory import Composition
from inspection import CONFIG_DIR
from inspection import checkpoint, networks, runs
from inspection.env import InspectionEnv
from inspection.lab import __main__ as cli
from inspection.lab import emulator
from inspection.lab.noise import LabNoise
from inspection.transforms import observation_norm

ROOT = Path(__file__).resolve().parents[1]
CONF = CONFIG_DIR


pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.integration]  # the lab entry point and its runs (README: test tiers)
_experiment = experiment_config


@pytest.fixture(scope="module")
def stand_in_policies(tmp_path_factory):
    """Untrained NNCs in the training checkpoint format, with outputs large enough to move the deputy."""
    directory = tmp_path_factory.mktemp("policies")
    torch.manual_seed(0)
    for obs in ("none", "all"):
        network = networks.policy_network(obs)
        with torch.no_grad():
            network[-1].weight.mul_(30.0)
        checkpoint.save_checkpoint(directory / f"{obs}.pt", {
            "format": checkpoint.CHECKPOINT_FORMAT, "version": checkpoint.CHECKPOINT_VERSION, "obs": obs,
            "sun_angle_obs": "wrapped", "hidden": list(networks.HIDDEN), "state_dict": network.state_dict(),
            "value": networks.value_network(obs).state_dict(), "config": {},
            "composition": Composition(obs).to_dict()})
    return directory


def _compose(*overrides):
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return compose("lab", overrides=list(overrides))


# --- the paper's findings on short horizons ----------------------------------------------------------------
def test_experiment_2_rta_holds_10_m_where_the_lqr_alone_collides():
    experiment = _experiment(2)
    with_rta = emulator.summarize(emulator.run(experiment, emulator.lqr_controller(), duration=400.0))
    alone = emulator.summarize(emulator.run({**experiment, "rta_settings": ["off"]}, emulator.lqr_controller(), duration=400.0))
    assert alone["collided"] and alone["min_distance_m"] < 1.0
    assert with_rta["min_distance_m"] >= 10.0 - 1e-6 and with_rta["final_distance_m"] < 11.0
    assert with_rta["rta_interventions"] > 0 and with_rta["rta_infeasible"] == 0
    assert with_rta["inside_aviary"]


def test_closed_loop_thrust_chatters_more_than_open_loop_on_experiment_1(stand_in_policies):
    controller = emulator.nnc_controller(checkpoint.load_policy(stand_in_policies / "none.pt"))
    experiment = _experiment(1)
    open_loop = emulator.run(experiment, controller, "open", duration=100.0)
    closed_loop = emulator.run(experiment, controller, "closed", duration=100.0)
    tv_open, tv_closed = (emulator.total_variation(r["thrust"]) for r in (open_loop, closed_loop))
    assert tv_closed > 5 * tv_open, (tv_open, tv_closed)
    # the deputy is simulated in both: same start, diverging only through what the controller saw
    assert np.array_equal(open_loop["simulated_state"][0], closed_loop["simulated_state"][0])


@pytest.mark.parametrize("experiment_id", [1, 2, 3, 4, 5, 6])
def test_each_experiment_runs_and_keeps_the_quadrotor_in_the_aviary(experiment_id, stand_in_policies, tmp_path):
    obs = _experiment(experiment_id)["obs"]
    cfg = _compose(f"+experiment='{experiment_id}'", f"policy_path={stand_in_policies / (obs + '.pt')}",
                   "duration=40", "figures=false")
    cfg = cli.validate(cfg)
    controller, sun_angle_obs = cli.make_controller(cfg)
    lab = emulator.LabSetup.from_config(OmegaConf.to_container(cfg.lab))
    experiment = OmegaConf.to_container(cfg.experiment)
    for loop in cfg.experiment.paper_loops:
        summary = cli.run_one(cfg, experiment, controller, sun_angle_obs, loop, tmp_path / loop, lab)
        on_disk = json.loads((tmp_path / loop / "summary.json").read_text())
        for key in ("points_inspected", "delta_v", "min_distance_m", "rta_interventions", "lab_rta_interventions",
                    "tracking_error_lab_cm", "tracking_error_space_m"):
            assert key in on_disk
        assert summary["ticks"] == round(40 / (experiment["time_scale"] / 50))
        assert summary["inside_aviary"] and summary["completed"]
        assert 0 < summary["tracking_error_lab_cm"] < 3.0
        recording = emulator.load_recording(tmp_path / loop / "recording.npz")
        assert int(recording["ticks"]) == summary["ticks"]
        if not emulator.filtered(experiment):
            assert summary["rta_interventions"] == 0


def test_lab_rta_stops_the_quadrotor_at_the_wall_when_the_deputy_leaves_the_aviary():
    experiment = _experiment(1)

    def push_out(state, observation):  # full thrust along +x: the scaled deputy leaves the aviary
        return torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)

    rec = emulator.run(experiment, push_out, "closed", duration=400.0)
    summary = emulator.summarize(rec)
    upper_keep_in = 1.0 - 0.15
    assert rec["reference_lab"][:, 0].max() > 1.0  # the setpoint goes through the wall
    assert summary["inside_aviary"] and rec["quadrotor_lab"][:, 0].max() < upper_keep_in + 0.03
    assert summary["lab_rta_interventions"] > 0 and summary["tracking_error_lab_max_cm"] > 10


# --- bad input, interrupted runs ---------------------------------------------------------------------------
def test_bad_input_gives_clear_errors(tmp_path):
    with pytest.raises(MissingConfigException, match="experiment/7"):
        _compose("+experiment='7'")
    with pytest.raises(ValueError, match="choose an experiment"):
        cli.validate(_compose())
    with pytest.raises(ValueError, match="experiment.position_scale must be > 0, got -65"):
        cli.validate(_compose("+experiment='1'", "experiment.position_scale=-65"))
    with pytest.raises(ValueError, match=r"duration must be > 0 and <= 1e\+06, got 1e\+300"):
        cli.validate(_compose("+experiment='1'", "duration=1e300"))
    with pytest.raises(ValueError, match="lab.quadrotor: damping must be >= 0, got -1"):
        cli.validate(_compose("+experiment='1'", "lab.quadrotor.damping=-1"))
    with pytest.raises(ValueError, match="time_scale"):
        emulator.run({**_experiment(1), "time_scale": 0.0}, emulator.lqr_controller(), duration=10.0)
    with pytest.raises(FileNotFoundError, match="needs the NNC 'best_all'"):
        cli.make_controller(_compose("+experiment='6'", f"policies.best_all={tmp_path / 'nothing.pt'}"))
    with pytest.raises(ValueError, match="loop must be one of"):
        emulator.run(_experiment(2), emulator.lqr_controller(), "sideways", duration=10.0)
    assert runs.quote_numeric_group(["+experiment=1,2,3", "loop=paper"], "experiment") == ["+experiment='1','2','3'", "loop=paper"]


def test_a_bad_config_from_the_command_line_leaves_no_folder(tmp_path):
    result = subprocess.run([sys.executable, "-m", "inspection.lab", "+experiment=1", "experiment.position_scale=-65"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode != 0 and "experiment.position_scale must be > 0, got -65" in result.stderr
    assert not [p for p in tmp_path.rglob("*") if p.is_file()] and not list((tmp_path / "outputs" / "lab").glob("*"))


def test_a_run_stopped_midway_leaves_a_readable_recording(tmp_path):
    experiment, calls = _experiment(2), {"n": 0}
    lqr = emulator.lqr_controller()

    def flaky(state, observation):
        calls["n"] += 1
        if calls["n"] > 230:
            raise KeyboardInterrupt  # as if Ctrl-C'd
        return lqr(state, observation)

    path = tmp_path / "recording.npz"
    with pytest.raises(KeyboardInterrupt):
        emulator.run(experiment, flaky, duration=200.0, recording=path, save_every=100)
    rec = emulator.load_recording(path)
    assert int(rec["ticks"]) == 230 and len(rec["thrust"]) == 230 and not bool(rec["meta_completed"])
    assert not list(tmp_path.glob("*.tmp*"))
    assert emulator.summarize(rec)["ticks"] == 230


def test_cli_writes_recording_figures_and_summary(stand_in_policies, tmp_path):
    run_dir = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "inspection.lab", "+experiment=2", "loop=paper", "duration=30",
         f"hydra.run.dir={run_dir}"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    for loop in ("open", "closed"):
        names = {p.name for p in (run_dir / loop).iterdir()}
        assert {"recording.npz", "recording_without_rta.npz", "summary.json", "trajectory.png", "trajectory.pdf",
                "inspection.png", "distance.png", "distance.pdf"} <= names
    summary = json.loads((run_dir / "summary.json").read_text())
    assert set(summary) == {"open", "closed"} and "without_rta" in summary["open"]


def test_two_lab_launches_at_once_with_different_seeds_get_a_folder_each(tmp_path):
    """Experiment 2 (the LQR, no NNC needed) twice at once, seeds 0 and 1, from default folder names."""
    processes = [subprocess.Popen([sys.executable, "-m", "inspection.lab", "+experiment=2", "duration=20",
                                   "figures=false", f"seed={seed}"], cwd=tmp_path, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True) for seed in (0, 1)]
    outputs = [p.communicate(timeout=300)[0] for p in processes]
    assert [p.returncode for p in processes] == [0, 0], outputs
    folders = sorted((tmp_path / "outputs" / "lab").glob("*/*"))
    assert len(folders) == 2, folders
    for folder in folders:
        seed = 0 if folder.name.endswith("_seed-0") else 1
        assert folder.name.endswith(f"_experiment-2_duration-20_figures-false_seed-{seed}")
        assert f"seed={seed}" in (folder / ".hydra" / "overrides.yaml").read_text()
        assert int(emulator.load_recording(folder / "recording.npz")["meta_seed"]) == seed
        assert (folder / "lab.log").is_file() and not (folder / "__main__.log").exists()
    assert {f.name[-1] for f in folders} == {"0", "1"}


def _run_in_a_terminal(args, cwd, **env) -> str:
    """Run ``python -m inspection.lab`` with stderr on a pseudo-terminal, as a user's shell would; what it drew."""
    import fcntl
    import os
    import pty
    import struct
    import termios

    main, secondary = pty.openpty()
    fcntl.ioctl(secondary, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # 24 x 120, as a terminal has
    environment = {k: v for k, v in os.environ.items() if k != "CI"} | env
    process = subprocess.Popen([sys.executable, "-m", "inspection.lab", *args], cwd=cwd, env=environment,
                               stdout=subprocess.DEVNULL, stderr=secondary)
    os.close(secondary)
    drawn = b""
    while True:
        try:
            chunk = os.read(main, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        drawn += chunk
    os.close(main)
    assert process.wait(timeout=300) == 0, drawn.decode(errors="replace")[-2000:]
    return drawn.decode(errors="replace")


def test_the_lab_shows_a_progress_bar_in_a_terminal_by_default(tmp_path):
    """(CI and pipes get log lines instead: tests/test_runs.py checks show_bar's rules, tests/test_cli.py the lines.)"""
    args = ["+experiment=2", "duration=20", "figures=false", "experiment.rta_settings=[on]"]
    assert "experiment 2 open loop: 100%" in _run_in_a_terminal(args, tmp_path)


# --- LabNoise ------------------------------------------------------------------------------------------------
def test_lab_noise_transform_composes_and_matches_the_emulated_closed_loop():
    env = TransformedEnv(InspectionEnv(batch_size=4, obs="all", seed=0), Compose(LabNoise(seed=0), *observation_norm("all")))
    check_env_specs(env)
    td = env.rollout(3)
    measured, true = td["next", "measured_position"], td["next", "position"]
    assert (measured != true).all() and ((measured - true).abs() < 3.0).all()
    assert torch.allclose(td["next", "observation"][..., :3].double(), measured / 100.0, atol=1e-6)

    # its noise is the emulator's: sensed minus simulated state of a drifting deputy (experiment 1 scales)
    def coast(state, observation):
        return torch.zeros(1, 3, dtype=torch.float64)

    rec = emulator.run(_experiment(1), coast, duration=600.0)
    lab_p = (rec["sensed_state"][500:, :3] - rec["simulated_state"][500:, :3]).std(0).mean()
    lab_v = (rec["sensed_state"][500:, 3:] - rec["simulated_state"][500:, 3:]).std(0).mean()
    state = torch.tensor(rec["simulated_state"][500:], dtype=torch.float64)
    p, v = LabNoise(seed=1).measure(state[:, :3], state[:, 3:])
    noise_p, noise_v = (p - state[:, :3]).std(0).mean(), (v - state[:, 3:]).std(0).mean()
    assert 0.6 < float(noise_p) / lab_p < 1.6, (float(noise_p), lab_p)
    assert 0.6 < float(noise_v) / lab_v < 1.6, (float(noise_v), lab_v)
    assert noise_v / 0.5 > noise_p / 100  # in the policy's units the velocity is the noisier input


# Experiments 2 and 3 as the hand-written loop gave them (seed 0), measured with that loop before the lab became
# the env + LabLoop + SafetyFilter composition: (points, ΔV m/s, min distance m, RTA interventions)
# The NNC of those measurements (experiment 3): the baseline no-sensors NNC shipped in policies/ then, kept here
# after policies/ moved to the reproduction's NNCs
HAND_WRITTEN_LOOP_NNC = ROOT / "tests" / "data" / "hand_written_loop_baseline_none.pt"
HAND_WRITTEN_LOOP = {
    300.0: {"2-open": (38, 0.811648479523213, 10.198562030151992, 1500),
            "3-open": (64, 0.7053469215950442, 15.05183627690418, 821)},
    600.0: {"2-open": (38, 0.8222870202324717, 10.000469358580974, 3000),
            "2-closed": (38, 27.06963622829232, 9.654495674563318, 2712),
            "3-open": (74, 1.7354887145780578, 15.05183627690418, 950),
            "3-closed": (38, 6.096205631315588, 14.848121390812377, 690)},
}


def _composed_lab_matches(duration: float) -> None:
    for name, expected in HAND_WRITTEN_LOOP[duration].items():
        exp, loop = name.split("-")
        experiment = experiment_config(int(exp))
        controller = (emulator.lqr_controller() if experiment["controller"] == "lqr"
                      else emulator.nnc_controller(checkpoint.load_policy(HAND_WRITTEN_LOOP_NNC)))
        s = emulator.summarize(emulator.run(experiment, controller, loop, duration=duration, seed=0))
        points, delta_v, min_distance, interventions = expected
        assert (s["points_inspected"], s["rta_interventions"]) == (points, interventions), name
        # The float sums to 1e-12 for the LQR, whose gain comes from scipy's Riccati solver (its last bits move
        # between scipy/numpy releases: 10.198562030151617 against the recorded ...992 with today's wheels).
        # The NNC runs in float32, and float32 matmuls round differently on CPUs with other SIMD kernels
        # (CI measured delta_v 0.7053469143928219 against the recorded ...215950442, 1e-8 relative): 1e-6.
        rel = 1e-12 if experiment["controller"] == "lqr" else 1e-6
        assert s["delta_v"] == pytest.approx(delta_v, rel=rel, abs=0), name
        assert s["min_distance_m"] == pytest.approx(min_distance, rel=rel, abs=0), name


def test_the_composed_lab_reproduces_the_hand_written_loop(one_thread):
    """Open loop, 300 space s: the numbers of the loop the composition replaced (counts exact, sums to 1e-12)."""
    _composed_lab_matches(300.0)


@pytest.mark.slow
def test_the_composed_lab_reproduces_the_hand_written_loop_in_both_loops(one_thread):
    """600 space s, open and closed loop (the closed loop draws its noise in the same order): the same numbers."""
    _composed_lab_matches(600.0)


def test_selected_yaml_entries_are_relative_to_the_yaml(tmp_path, monkeypatch):
    """A shipped selected.yaml names its NNCs beside it ("baseline_none.pt"): they resolve there from any
    working directory."""
    import shutil

    folder = tmp_path / "shipped"
    folder.mkdir()
    shutil.copy(ROOT / "inspection" / "policies" / "baseline_none.pt", folder / "baseline_none.pt")
    (folder / "selected.yaml").write_text("baseline_none:\n  path: baseline_none.pt\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg = _compose("+experiment='3'", f"selected={folder / 'selected.yaml'}")
    assert cli.policy_location(cfg) == ("baseline_none", folder / "baseline_none.pt")


def test_a_lab_sweep_runs_in_joblib_workers(tmp_path):
    """The reproduction's lab stage at scale=fast: a multirun through the local2 launcher, whose workers get
    Hydra's ConfigStore by cloudpickle and compose the lab's typed group there."""
    result = subprocess.run([sys.executable, "-m", "inspection.lab", "-m", "+experiment=1,2", "loop=open",
                             "duration=3.0", "progress=false", "figures=false", "hydra/launcher=local2",
                             f"hydra.sweep.dir={tmp_path}", "hydra.sweep.subdir=experiment-${experiment.id}"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    for experiment in (1, 2):
        summary = json.loads((tmp_path / f"experiment-{experiment}" / "summary.json").read_text())
        assert (summary["experiment"], summary["loop"], summary["completed"]) == (experiment, "open", True)
