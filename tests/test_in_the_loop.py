"""Training in the loop (docs/lab.md "Training in the loop"): ``LabInTheLoop`` flies, under one 10 s env step,
the same ticks the lab emulator flies at 50 Hz (checked against the emulator's own env: ``LabLoop`` and
``StateEstimator`` at the lab tick), restarts only the envs that are reset, and trains and evaluates through
the entry points."""

import json

import pytest
import torch
from tensordict import TensorDict

from inspection.factory import make_env
from inspection.lab.emulator import LabSetup
from inspection.lab.estimator import EstimatorParams, StateEstimator
from inspection.lab.frames import LabScale
from inspection.lab.in_the_loop import LabInTheLoop
from inspection.lab.loop import LabLoop

pytestmark = pytest.mark.integration  # the entry points, run as a user runs them (README: test tiers)

F64 = torch.float64
START = torch.tensor([[21.8, -11.3, 41.8, 0.0, 0.0, 0.0], [-30.0, 25.0, 10.0, 0.05, -0.02, 0.01]], dtype=F64)


def _reset(env, start):
    state = TensorDict({"position": start[:, :3], "velocity": start[:, 3:],
                        "sun_angle": torch.zeros(start.shape[0], 1, dtype=F64)}, batch_size=[start.shape[0]])
    return env.reset(state, set_state=True)


@pytest.mark.parametrize("estimator", [True, False])
def test_one_env_step_flies_the_ticks_the_lab_emulator_flies(estimator):
    """Same noise stream, same start, same held thrusts: after each 10 s step the state the filter reads, its
    1σ and the observation the policy gets equal the emulator's after 50 ticks of 0.2 s."""
    lab, scale, seed = LabSetup(), LabScale(65.0, 10.0), 11
    lab_transforms = [LabLoop(scale, lab, torch.Generator().manual_seed(seed), obs="none", closed=True)]
    if estimator:
        lab_transforms.append(StateEstimator(scale, lab.mocap, lab.quadrotor, EstimatorParams(), obs="none", closed=True))
    emulator_env = make_env("none", 2, env={"illumination": False, "dt": scale.space_dt, "max_steps": 1000},
                            transforms=lab_transforms, seed=0)
    loop_env = make_env("none", 2, env={"illumination": False},
                        transforms=[LabInTheLoop(estimator=estimator, lab_rta=True, seed=seed)], seed=0)
    fine, coarse = _reset(emulator_env, START), _reset(loop_env, START)
    thrusts = torch.tensor([[[0.3, -0.2, 0.1], [-1.0, 0.5, 0.0]], [[0.0, 0.0, 0.0], [0.2, 0.2, -0.7]],
                            [[-0.4, 1.0, 0.25], [0.0, -0.3, 0.3]]], dtype=F64)
    seen = "estimated" if estimator else "measured"
    for thrust in thrusts:
        for _ in range(50):
            fine["action"] = thrust
            fine = emulator_env.step(fine)["next"]
        coarse["action"] = thrust
        coarse = loop_env.step(coarse)["next"]
        torch.testing.assert_close(coarse["position"], fine["position"], rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(coarse["measured_position"], fine[f"{seen}_position"], rtol=1e-7, atol=1e-7)
        torch.testing.assert_close(coarse["measured_velocity"], fine[f"{seen}_velocity"], rtol=1e-7, atol=1e-7)
        torch.testing.assert_close(coarse["observation"], fine["observation"], rtol=1e-5, atol=1e-6)
        if estimator:
            torch.testing.assert_close(coarse["estimate_std"], fine["estimate_std"], rtol=1e-7, atol=1e-9)
    # and what the policy sees is not the truth (the loop did something)
    assert (coarse["measured_position"] - coarse["position"]).norm(dim=-1).min() > 1e-3


def test_a_partial_reset_restarts_only_the_reset_envs():
    env = make_env("none", 3, transforms=[LabInTheLoop(seed=0)], seed=0)
    td = env.reset()
    for _ in range(3):
        td["action"] = torch.full((3, 3), 0.2, dtype=torch.float32)
        td = env.step(td)["next"]
    transform = env.transform[1]
    before = [k.x.clone() for k in transform.filters], transform.vehicle.position.clone()
    reset = env.reset(TensorDict({"_reset": torch.tensor([[False], [True], [False]])}, batch_size=[3]))
    after = [k.x for k in transform.filters], transform.vehicle.position
    kept = torch.tensor([True, False, True])
    for old, new in zip(before[0], after[0]):
        torch.testing.assert_close(new[kept], old[kept], rtol=0, atol=0)
        assert not torch.allclose(new[~kept], old[~kept])
    torch.testing.assert_close(after[1][kept], before[1][kept], rtol=0, atol=0)
    # the restarted vehicle hovers at its new start, scaled to the lab
    start = transform.scale.position_to_lab(reset["position"][1])
    torch.testing.assert_close(after[1][1], start, rtol=0, atol=0)
    assert reset["estimate_std"].shape == (3, 2) and torch.isfinite(reset["estimate_std"]).all()


def test_bad_settings_are_refused_with_the_value():
    with pytest.raises(ValueError, match="whole number of lab ticks"):
        make_env("none", 1, env={"dt": 10.1}, transforms=[LabInTheLoop()]).reset()
    with pytest.raises(ValueError, match="env_dt"):
        LabInTheLoop(env_dt=-1.0)
    with pytest.raises(ValueError, match="controller_jerk_scale"):
        LabInTheLoop(estimator_params={"controller_jerk_scale": 0.0})
    with pytest.raises(RuntimeError, match="TransformedEnv"):
        LabInTheLoop()(TensorDict({}, batch_size=[]))


def test_training_and_evaluation_in_the_loop_through_the_entry_points(tmp_path):
    """``lab_noise=closed_loop`` trains through ``inspection.train``, its checkpoint rebuilds the same loop for
    the policy (the transform's own target kept), and ``inspection.evaluate`` plays it with the filter on the
    estimate."""
    import subprocess
    import sys

    from inspection.checkpoint import load_checkpoint, load_policy
    from inspection.rta.transform import SafetyFilter

    run_dir = tmp_path / "run"
    env = {"HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    train = subprocess.run([sys.executable, "-m", "inspection.train", "+obs=none", "lab_noise=closed_loop",
                            "train.total_steps=3000", "train.eval_episodes=2", f"hydra.run.dir={run_dir}",
                            "progress=false", "num_threads=1"], capture_output=True, text=True, timeout=300, env=env)
    assert train.returncode == 0, train.stdout[-2000:] + train.stderr[-2000:]
    checkpoint = load_checkpoint(run_dir)
    assert checkpoint["choices"]["lab_noise"] == "closed_loop"
    assert checkpoint["composition"]["transforms"]["lab_noise"]["_target_"] == "inspection.lab.in_the_loop.LabInTheLoop"
    policy = load_policy(run_dir)
    from inspection.evaluate import EvaluationSettings

    built = EvaluationSettings().composition(policy.composition, "on").build(2, seed=1)
    kinds = [type(t) for t in built.transform]
    assert LabInTheLoop in kinds and kinds.index(LabInTheLoop) < kinds.index(SafetyFilter)
    safety = next(t for t in built.transform if isinstance(t, SafetyFilter))
    assert (safety.position_key, safety.velocity_key) == ("measured_position", "measured_velocity")

    evaluation = subprocess.run([sys.executable, "-m", "inspection.evaluate", f"run={run_dir}", "episodes=3",
                                 "max_steps=40", "lab_noise=closed_loop", "folder=evaluation-closed_loop",
                                 "figures=false", "export=false",
                                 "progress=false", f"hydra.run.dir={tmp_path / 'eval'}"],
                                capture_output=True, text=True, timeout=300, env=env)
    assert evaluation.returncode == 0, evaluation.stdout[-2000:] + evaluation.stderr[-2000:]
    metrics = json.loads((run_dir / "evaluation-closed_loop" / "metrics.json").read_text())
    assert set(metrics["results"]) == {"off", "on"}
    assert metrics["lab_noise_eval"]["_target_"] == "inspection.lab.in_the_loop.LabInTheLoop"
    assert not (run_dir / "evaluation").exists()  # the standard evaluation's folder is not touched
    assert list(run_dir.glob("events.out.tfevents.*.evaluation-closed_loop"))

    # the standard evaluation is the paper's env, without the loop the run trained in
    standard = subprocess.run([sys.executable, "-m", "inspection.evaluate", f"run={run_dir}", "episodes=2",
                               "max_steps=20", "figures=false", "export=false", "progress=false", "rta=off",
                               f"hydra.run.dir={tmp_path / 'eval-standard'}"], capture_output=True, text=True,
                              timeout=300, env=env)
    assert standard.returncode == 0, standard.stdout[-2000:] + standard.stderr[-2000:]
    assert json.loads((run_dir / "evaluation" / "metrics.json").read_text())["lab_noise_eval"] is None


def _loop_env(seed=5):
    return make_env("none", 2, env={"illumination": False}, transforms=[LabInTheLoop(seed=seed)], seed=0)


def _step(env, td, thrust):
    td = td.clone()
    td["action"] = thrust
    return env.step(td)["next"]


def test_a_nan_action_is_refused_before_the_lab_flies():
    """A NaN (or inf) thrust is refused by the env with the envs it came from, and the loop's quadrotor, motion
    capture and filters do not move: the next good step equals that of a loop that never saw the NaN."""
    good = torch.tensor([[0.3, -0.2, 0.1], [-1.0, 0.5, 0.0]], dtype=F64)
    poisoned, clean = _loop_env(), _loop_env()
    td_p, td_c = _reset(poisoned, START), _reset(clean, START)
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"action must be finite; envs \[1\]"):
            _step(poisoned, td_p, torch.tensor([[0.1, 0.0, 0.0], [0.0, bad, 0.0]], dtype=F64))
    after_p, after_c = _step(poisoned, td_p, good), _step(clean, td_c, good)
    for key in ("position", "measured_position", "measured_velocity", "estimate_std", "observation"):
        torch.testing.assert_close(after_p[key], after_c[key], rtol=0, atol=0)


def test_a_huge_action_flies_as_the_clipped_thrust():
    """1e300 N (and -1e300) is the 1 N box's corner to the deputy and to the lab's reference: the loop
    stays finite and equals the loop given the clipped thrust itself."""
    huge = torch.tensor([[1e300, -1e300, 0.0], [-1e300, 1e300, 1e300]], dtype=F64)
    big, clipped = _loop_env(), _loop_env()
    td_b, td_c = _reset(big, START), _reset(clipped, START)
    for _ in range(3):
        td_b, td_c = _step(big, td_b, huge), _step(clipped, td_c, huge.clamp(-1.0, 1.0))
        for key in ("position", "measured_position", "measured_velocity", "estimate_std", "observation"):
            assert torch.isfinite(td_b[key]).all(), key
            torch.testing.assert_close(td_b[key], td_c[key], rtol=0, atol=0)
