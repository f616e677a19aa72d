"""``lab_noise=closed_loop`` on a team (docs/lab.md, "Training in the loop"): ``LabInTheLoop`` flies the B·M
quadrotors as one batch; a team of one is the single deputy bit for bit, each deputy's measured state follows its own
vehicle with noise of its own, a partial reset restarts only the reset envs' vehicles, and a team run trains and
evaluates in the loop."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from inspection.constants import GROUP
from inspection.factory import make_env
from inspection.lab.in_the_loop import LabInTheLoop
from tests.conftest import train_one_iteration

REPO = Path(__file__).resolve().parents[1]
F64 = torch.float64
LOOP = {"_target_": "inspection.lab.in_the_loop.LabInTheLoop", "seed": 7}
# conf/lab_noise/closed_loop.yaml's filter, on the estimate and its 1σ (the robust margin)
RTA = {"_target_": "inspection.rta.transform.SafetyFilter", "position_key": "measured_position",
       "velocity_key": "measured_velocity", "robust_std_key": "estimate_std"}
# docs/lab.md's proxies, written out by hand: S_p, the motion capture's static std and the quadrotor's tracking std
# in its gusts (lab m per axis)
S_P, MOCAP_STATIC, TRACK_P = 65.0, 0.15e-3, 5.3e-3


def test_a_team_of_one_is_the_single_deputy_bit_for_bit():
    single = make_env("all", 6, env={}, transforms={"lab_noise": LOOP, "rta": RTA}, seed=3)
    team = make_env("all", 6, env={"num_deputies": 1}, transforms={"lab_noise": LOOP, "rta": RTA}, seed=3)
    a, b = single.reset(), team.reset()
    action = torch.rand(6, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    keys = ("measured_position", "measured_velocity", "estimate_std", "position", "observation")
    for step in range(4):
        for key in keys + (("action_applied", "h") if step else ()):
            assert torch.equal(a[key], b[GROUP, key][:, 0]), (step, key)
        a = single.step(a.set("action", action.to(single.full_action_spec["action"].dtype)))["next"]
        b = team.step(b.set((GROUP, "action"), action.unsqueeze(1).to(team.full_action_spec[GROUP, "action"].dtype)))["next"]


def _far_apart(B: int, generator: torch.Generator) -> torch.Tensor:
    """Starts [B, 2, 3] m: deputy 0 near x = +300 m, deputy 1 near x = -300 m."""
    start = 20 * torch.randn(B, 2, 3, generator=generator, dtype=F64)
    start[:, 0, 0] += 300.0
    start[:, 1, 0] -= 300.0
    return start


def _reset_at(env, position: torch.Tensor):
    B = position.shape[0]
    group = TensorDict({"position": position, "velocity": torch.zeros_like(position)}, batch_size=position.shape[:2])
    return env.reset(TensorDict({GROUP: group, "sun_angle": torch.zeros(B, 1, dtype=F64)}, batch_size=[B]),
                     set_state=True)


def test_each_deputy_is_measured_from_its_own_vehicle_with_noise_of_its_own():
    B = 256
    env = make_env("none", B, env={"num_deputies": 2, "illumination": False}, transforms={"lab_noise": LOOP}, seed=0)
    generator = torch.Generator().manual_seed(1)
    td = _reset_at(env, _far_apart(B, generator))
    # at a start the quadrotor hovers on its reference: the measurement's error is the motion capture's alone
    z = (td[GROUP, "measured_position"] - td[GROUP, "position"]) / (S_P * MOCAP_STATIC)
    for deputy in range(2):
        assert abs(z[:, deputy].std().item() - 1) < 0.1, (deputy, z[:, deputy].std().item())
    errors = []
    for _ in range(5):
        td[GROUP, "action"] = torch.rand(B, 2, 3, generator=generator) * 2 - 1
        td = env.step(td)["next"]
        out = td[GROUP]
        error = out["measured_position"] - out["position"]  # [B, 2, 3] m, the deputies 600 m apart
        errors.append(error)
        # within the quadrotor's tracking in its gusts (scaled to space), per deputy and axis
        rms = error.square().mean(0).sqrt() / (S_P * TRACK_P)
        assert ((rms > 0.5) & (rms < 2)).all(), rms
        assert error.abs().max() < 10 * S_P * TRACK_P
        # the deputy's own entries of its observation are the loop's (the controller's estimate); a teammate's
        # relative ones stay the simulation's
        observation = out["observation"].double()
        assert (observation[..., 0:3] * 100 - out["position"]).abs().max() < 10 * S_P * TRACK_P
        torch.testing.assert_close(observation[..., 6:9], (out["position"].flip(1) - out["position"]) / 100,
                                   rtol=0, atol=1e-5)
    error = torch.stack(errors)  # [steps, B, 2, 3]
    correlation = torch.corrcoef(torch.stack([error[:, :, 0].flatten(), error[:, :, 1].flatten()]))[0, 1]
    assert abs(correlation.item()) < 4 / math.sqrt(error[:, :, 0].numel()), correlation  # flown per deputy


@pytest.mark.parametrize("flag", ["_reset", (GROUP, "_reset")])
def test_a_partial_reset_restarts_only_the_reset_envs_vehicles(flag):
    env = make_env("none", 3, env={"num_deputies": 2}, transforms=[LabInTheLoop(seed=0)], seed=0)
    td = env.reset()
    for _ in range(3):
        td[GROUP, "action"] = torch.full((3, 2, 3), 0.2)
        td = env.step(td)["next"]
    transform = next(t for t in env.transform if isinstance(t, LabInTheLoop))
    before = [k.x.clone() for k in transform.filters], transform.vehicle.position.clone()
    shape = (3, 1) if flag == "_reset" else (3, 2, 1)
    flags = torch.zeros(shape, dtype=torch.bool)
    flags[1] = True
    reset = env.reset(TensorDict({flag: flags}, batch_size=[3]))
    after = [k.x for k in transform.filters], transform.vehicle.position
    kept = torch.tensor([True, True, False, False, True, True])  # the flat batch: env b's deputies at 2b, 2b + 1
    for old, new in zip(before[0], after[0]):
        torch.testing.assert_close(new[kept], old[kept], rtol=0, atol=0)
        assert not torch.allclose(new[~kept], old[~kept])
    torch.testing.assert_close(after[1][kept], before[1][kept], rtol=0, atol=0)
    # env 1's two quadrotors hover at its deputies' new starts, scaled to the lab
    start = transform.scale.position_to_lab(reset[GROUP, "position"][1])
    torch.testing.assert_close(after[1][~kept], start, rtol=0, atol=0)
    assert reset[GROUP, "estimate_std"].shape == (3, 2, 2) and torch.isfinite(reset[GROUP, "estimate_std"]).all()


@pytest.mark.integration
def test_a_team_trains_and_evaluates_in_the_loop(tmp_path):
    run = tmp_path / "run"
    result = train_one_iteration("paper", run, REPO, "team=2", "lab_noise=closed_loop", "rta=on")
    assert result.returncode == 0, result.stderr[-3000:]
    stored = torch.load(run / "checkpoints" / "last.pt", weights_only=True)["composition"]
    assert stored["env"]["num_deputies"] == 2
    assert stored["transforms"]["lab_noise"]["_target_"] == "inspection.lab.in_the_loop.LabInTheLoop"
    assert (stored["transforms"]["rta"]["position_key"], stored["transforms"]["rta"]["velocity_key"]) == (
        "measured_position", "measured_velocity")
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "inspection.evaluate", f"run={run}", "episodes=2", "max_steps=8", "lab_noise=closed_loop",
         "rta_settings=[off,on]", "figures=false", "export=false", "progress=false", f"hydra.run.dir={tmp_path / 'eval'}"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    metrics = json.loads((run / "team_evaluation" / "metrics.json").read_text())
    assert set(metrics["settings"]) == {"off", "decentralized"}
    filtered = metrics["composition_eval"]["decentralized"]["transforms"]  # in the loop, the filter on its estimate
    assert filtered["lab_noise"]["_target_"] == "inspection.lab.in_the_loop.LabInTheLoop"
    assert (filtered["rta"]["position_key"], filtered["rta"]["velocity_key"]) == ("measured_position", "measured_velocity")
