"""A trained team's policy from its checkpoint: :mod:`inspection.checkpoint`'s one format with ``num_deputies`` = M
(its table), read with ``torch.load(weights_only=True)``; the slim form the lab flies is its ``slim``."""

from __future__ import annotations

from pathlib import Path

from tensordict.nn import TensorDictModule

from inspection.checkpoint import is_team, load_checkpoint
from inspection.env import InspectionEnv
from inspection.factory import UntrustedSpec, check_plain_data
from inspection.team.networks import deterministic_team_policy, team_policy_network


def env_keywords(env: InspectionEnv) -> dict:
    """The keywords that rebuild ``env`` (batch size, device and seed aside): ``InspectionEnv(**keywords)``."""
    return {"num_deputies": env.num_deputies, "obs": env.obs, "sun_angle_obs": env.sun_angle_obs,
            "reward": env.reward, "illumination": env.illumination, "crash_radius": env.crash_radius,
            "collision_distance": env.collision_distance, "max_distance": env.max_distance,
            "max_steps": env.max_steps, "dt": env.dt, "start_separation": env.start_separation}


def load_team_checkpoint(path_or_run_dir: str | Path, map_location="cpu") -> dict:
    """:func:`inspection.checkpoint.load_checkpoint` of a team's run folder, checkpoints folder or file; also a
    ``ValueError`` naming the file when it is one deputy's, an :class:`UntrustedSpec` when its env keywords hold a
    Hydra node (docs/composition.md#a-checkpoint-is-data)."""
    checkpoint = load_checkpoint(path_or_run_dir, map_location)
    if not is_team(checkpoint):
        raise ValueError(f"{checkpoint['path']!r} is not a team's checkpoint (it is a single deputy's NNC: "
                         "inspection.checkpoint.load_policy reads it)")
    try:
        check_plain_data(checkpoint["env"], "env")
    except UntrustedSpec as error:
        raise UntrustedSpec(f"{checkpoint['path']!r} was refused: its {error}") from None
    return checkpoint


def load_team_policy(path_or_run_dir: str | Path, *, clip: bool = True,
                     map_location="cpu") -> tuple[TensorDictModule, dict]:
    """The trained team of a run folder (or checkpoint file): ``(policy, keywords)``.

    ``policy`` maps a team tensordict's ``("deputies", "observation")`` [B, M, n] to ``("deputies", "action")``
    [B, M, 3] N, deterministically: each deputy's mean, clipped to [-1, 1] N (``clip=False``: raw), in eval mode
    without gradients. ``keywords`` rebuild the env it trained in: ``InspectionEnv(batch_size=[B], seed=s,
    **keywords)`` (float64 observations are cast to float32 by the policy; ``observation_norm(group=GROUP)`` does it too).
    """
    checkpoint = load_team_checkpoint(path_or_run_dir, map_location)
    keywords = dict(checkpoint["env"])
    network = team_policy_network(keywords["obs"], keywords["num_deputies"], checkpoint["policy"],
                                  tuple(checkpoint["hidden"]))
    try:
        network.load_state_dict(checkpoint["state_dict"])
    except RuntimeError as error:
        raise ValueError(f"{checkpoint['path']!r}: the policy weights do not fit the network: {error}") from error
    policy = deterministic_team_policy(network.requires_grad_(False), clip=clip).eval()
    return policy, keywords
