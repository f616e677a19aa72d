"""``lab_noise=on`` on a team (docs/teams.md, "Training a team"; docs/lab.md): each deputy's measured state drawn
on its own, a team of one the single deputy's bit for bit, and a team run that trains with it."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from inspection.constants import GROUP
from inspection.factory import make_env
from tests.conftest import train_one_iteration

REPO = Path(__file__).resolve().parents[1]
NOISE = {"_target_": "inspection.lab.noise.LabNoise", "seed": 7}

# conf/lab_noise/on.yaml and the motion capture's published proxies (docs/lab.md), written out by hand
S_P, S_T, RATE = 65.0, 10.0, 50.0
TRACK_P, TRACK_V = 5.3e-3, 9.1e-3  # lab m, lab m/s per axis
MOCAP_STATIC, MOCAP_PER_SPEED = 0.15e-3, 1e-3  # lab m, lab m per lab m/s
DT = S_T / RATE  # one tick in space s: the latency (one tick) and the velocity's difference


def test_a_team_of_one_is_the_single_deputy_bit_for_bit():
    single = make_env("all", 8, env={}, transforms={"lab_noise": NOISE}, seed=3)
    team = make_env("all", 8, env={"num_deputies": 1}, transforms={"lab_noise": NOISE}, seed=3)
    a, b = single.reset(), team.reset()
    action = torch.rand(8, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    for step in range(4):
        for key in ("measured_position", "measured_velocity", "position", "observation"):
            assert torch.equal(a[key], b[GROUP, key][:, 0]), (step, key)
        a = single.step(a.set("action", action.to(single.full_action_spec["action"].dtype)))["next"]
        b = team.step(b.set((GROUP, "action"), action.unsqueeze(1).to(team.full_action_spec[GROUP, "action"].dtype)))["next"]


def test_a_team_of_two_draws_each_deputy_with_the_configured_sigmas():
    env = make_env("all", 512, env={"num_deputies": 2}, transforms={"lab_noise": NOISE}, seed=0)
    z_position, z_velocity, raw = [], [], []
    for _ in range(6):
        out = env.reset()[GROUP]
        p, v = out["position"], out["velocity"]  # [B, 2, 3] the truth
        speed_lab = (v * S_T / S_P).norm(dim=-1, keepdim=True)
        mocap = S_P * (MOCAP_STATIC + MOCAP_PER_SPEED * speed_lab)
        position_std = torch.sqrt((S_P * TRACK_P) ** 2 + mocap ** 2)
        velocity_std = torch.sqrt((S_P / S_T * TRACK_V) ** 2 + 2 * (mocap / DT) ** 2)
        error = out["measured_position"] - (p - v * DT)  # latency of one tick, to first order
        z_position.append(error / position_std)
        z_velocity.append((out["measured_velocity"] - v) / velocity_std)
        raw.append(error)
        # the deputy's own entries of its observation are the measured ones; a teammate's stay the simulation's
        observation = out["observation"].double()
        assert torch.allclose(observation[..., 0:3], out["measured_position"] / 100, atol=1e-6)
        assert torch.allclose(observation[..., 11:14], (p.flip(1) - p) / 100, atol=1e-6)
    for z in (torch.cat(z_position), torch.cat(z_velocity)):  # [6 B, 2, 3]
        n = z.shape[0] * 3
        for deputy in range(2):
            sample = z[:, deputy].flatten()
            assert abs(sample.mean().item()) < 4 / math.sqrt(n), deputy
            assert abs(sample.std().item() - 1) < 0.05, (deputy, sample.std().item())
    error = torch.cat(raw)
    correlation = torch.corrcoef(torch.stack([error[:, 0].flatten(), error[:, 1].flatten()]))[0, 1]
    assert abs(correlation.item()) < 4 / math.sqrt(error[:, 0].numel()), correlation  # drawn per deputy


@pytest.mark.integration
def test_a_team_trains_with_lab_noise(tmp_path):
    run = tmp_path / "run"
    result = train_one_iteration("paper", run, REPO, "team=2", "lab_noise=on")
    assert result.returncode == 0, result.stderr[-3000:]
    stored = torch.load(run / "checkpoints" / "last.pt", weights_only=True)["composition"]
    assert stored["env"]["num_deputies"] == 2
    assert stored["transforms"]["lab_noise"]["_target_"] == "inspection.lab.noise.LabNoise"
    assert stored["transforms"]["lab_noise"]["enabled"]
