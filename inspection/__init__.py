"""inspection: safe autonomous spacecraft inspection with TorchRL (CW env, CBF run time assurance, PPO, lab emulation)."""

import gymnasium

__version__ = "0.1.0"

if "inspection/Inspection-v0" not in gymnasium.registry:
    gymnasium.register(id="inspection/Inspection-v0", entry_point="inspection.gym:InspectionGymEnv")
