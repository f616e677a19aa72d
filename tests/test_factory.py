"""The env a train config composes (inspection.factory): transforms compose in the right order."""

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from inspection import CONFIG_DIR, schema
from inspection.factory import Composition
from inspection.rta.cbf import barrier_values


def make_env(obs: str, num_envs: int, *overrides: str, seed: int = 0):
    """The env of ``python -m inspection.train +obs=<obs> <overrides>``, built from its composition."""
    schema.register()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[f"+obs={obs}", *overrides])
    composition = Composition(obs, "wrapped", OmegaConf.to_container(cfg.env, resolve=True),
                              OmegaConf.to_container(cfg.transforms, resolve=True))
    return composition.build(num_envs, seed=seed)


def test_with_lab_noise_the_filter_protects_the_measured_state():
    env = make_env("all", 8, "rta=on", "lab_noise=on")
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
    env = make_env("none", 8, "rta=on")
    td = env.reset()
    td["action"] = torch.zeros(8, 3)
    out = env.step(td)
    true = torch.cat([td["position"], td["velocity"]], -1)
    assert torch.allclose(out["next", "h"], barrier_values(true), atol=1e-12)


def test_a_composition_replaces_one_slot_and_keeps_the_others():
    noise = {"_target_": "inspection.lab.noise.LabNoise", "seed": 0}
    stored = Composition("none", "wrapped", {"crash_radius": 12.0},
                         {"lab_noise": noise, "rta": {"_target_": "inspection.rta.transform.SafetyFilter", "enabled": False}})
    replaced = stored.replace({"max_steps": 5}, rta={"_target_": "inspection.rta.transform.SafetyFilter"})
    assert replaced.transforms["lab_noise"] == noise and list(replaced.transforms) == ["lab_noise", "rta"]
    assert replaced.env == {"crash_radius": 12.0, "max_steps": 5}
    assert stored.transforms["rta"]["enabled"] is False  # the stored one is untouched
    names = [type(t).__name__ for t in replaced.build(2).transform]
    assert names.index("LabNoise") < names.index("SafetyFilter")
    assert Composition.from_dict(replaced.to_dict()) == replaced
