"""The training/evaluation env of inspection.factory.policy_env: transforms compose in the right order."""

import torch

from inspection.factory import policy_env as make_env
from inspection.rta.cbf import barrier_values


def test_with_lab_noise_the_filter_protects_the_measured_state():
    env = make_env("all", 8, rta=True, lab_noise=True, seed=0)
    td = env.reset()
    td["action"] = torch.zeros(8, 3)
    out = env.step(td)
    measured = torch.cat([td["measured_position"], td["measured_velocity"]], -1)
    true = torch.cat([td["position"], td["velocity"]], -1)
    assert not torch.allclose(measured, true)
    # h of a step is taken at the state the filter read: the measured one.
    assert torch.allclose(out["next", "h"], barrier_values(measured), atol=1e-12)
    assert not torch.allclose(out["next", "h"], barrier_values(true), atol=1e-6)
    # The policy sees the measured state too, normalized.
    assert torch.allclose(td["observation"][:, :3].double(), td["measured_position"] / 100, atol=1e-5)


def test_without_lab_noise_the_filter_protects_the_true_state():
    env = make_env("none", 8, rta=True, seed=0)
    td = env.reset()
    td["action"] = torch.zeros(8, 3)
    out = env.step(td)
    true = torch.cat([td["position"], td["velocity"]], -1)
    assert torch.allclose(out["next", "h"], barrier_values(true), atol=1e-12)
