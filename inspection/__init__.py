"""inspection: safe autonomous spacecraft inspection with TorchRL (CW env, CBF run time assurance, PPO, lab emulation)."""

from pathlib import Path

import gymnasium

from inspection.constants import EPISODE_STEPS

__version__ = "0.1.0"

# Package data, so a wheel carries them: the Hydra configs and the shipped NNCs (nothing looks for a repository).
CONFIG_DIR = Path(__file__).resolve().parent / "conf"
POLICIES_DIR = Path(__file__).resolve().parent / "policies"

if "inspection/Inspection-v0" not in gymnasium.registry:
    # max_episode_steps = InspectionEnv's max_steps: TimeLimit and the env's own truncation end the same step
    gymnasium.register(id="inspection/Inspection-v0", entry_point="inspection.gym:InspectionGymEnv",
                       max_episode_steps=EPISODE_STEPS)
if "inspection/WeightedInspection-v0" not in gymnasium.registry:  # the weighted task (docs/tasks.md)
    gymnasium.register(id="inspection/WeightedInspection-v0", entry_point="inspection.gym:InspectionGymEnv",
                       max_episode_steps=EPISODE_STEPS, kwargs={"task": "weighted"})
if "inspection/SixDofInspection-v0" not in gymnasium.registry:  # the sixdof task (docs/tasks.md)
    gymnasium.register(id="inspection/SixDofInspection-v0", entry_point="inspection.gym:InspectionGymEnv",
                       max_episode_steps=EPISODE_STEPS, kwargs={"task": "sixdof"})
