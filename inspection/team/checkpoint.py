"""A trained team's policy from its checkpoint: :mod:`inspection.checkpoint`'s one format with ``num_deputies`` = M
(its table) and the team env's composition, read with ``torch.load(weights_only=True)``; the slim form the lab flies
is its ``slim``."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from tensordict.nn import TensorDictModule

from inspection.checkpoint import is_team, load_checkpoint, stored_composition
from inspection.factory import Composition
from inspection.team.networks import deterministic_team_policy, team_policy_network


def load_team_checkpoint(path_or_run_dir: str | Path, map_location="cpu") -> dict:
    """:func:`inspection.checkpoint.load_checkpoint` of a team's run folder, checkpoints folder or file; also a
    ``ValueError`` naming the file when it is one deputy's."""
    checkpoint = load_checkpoint(path_or_run_dir, map_location)
    if not is_team(checkpoint):
        raise ValueError(f"{checkpoint['path']!r} is not a team's checkpoint (it is a single deputy's NNC: "
                         "inspection.checkpoint.load_policy reads it)")
    return checkpoint


def read_team_policy(checkpoint: Mapping, *, clip: bool = True,
                     trusted: bool = False) -> tuple[TensorDictModule, Composition]:
    """The team of a loaded team checkpoint: ``(policy, composition)``.

    ``policy`` maps a team tensordict's ``("deputies", "observation")`` [B, M, n] to ``("deputies", "action")``
    [B, M, a] (thrust N, the sixdof task's torque N·m), deterministically: each deputy's mean, clipped to [-1, 1]
    (``clip=False``: raw), in eval mode without gradients. ``composition`` is the env it trained in (``composition.build(B, seed=s)``), checked unless
    ``trusted`` (:func:`inspection.checkpoint.stored_composition`: a file's transform slots and env keywords are data).
    """
    composition = stored_composition(checkpoint, trusted)
    network = team_policy_network(composition.obs, composition.num_deputies, checkpoint["policy"],
                                  tuple(checkpoint["hidden"]))
    try:
        network.load_state_dict(checkpoint["state_dict"])
    except RuntimeError as error:
        raise ValueError(f"{checkpoint['path']!r}: the policy weights do not fit the network: {error}") from error
    return deterministic_team_policy(network.requires_grad_(False), clip=clip).eval(), composition


def load_team_policy(path_or_run_dir: str | Path, *, clip: bool = True, map_location="cpu",
                     trusted: bool = False) -> tuple[TensorDictModule, dict]:
    """The trained team of a run folder (or checkpoint file): ``(policy, keywords)``, :func:`read_team_policy`'s
    policy and the keywords that rebuild its base env, ``InspectionEnv(batch_size=[B], seed=s, **keywords)``
    (float64 observations are cast to float32 by the policy; ``observation_norm(group=GROUP)`` does it too)."""
    policy, composition = read_team_policy(load_team_checkpoint(path_or_run_dir, map_location), clip=clip,
                                           trusted=trusted)
    return policy, {"obs": composition.obs, "sun_angle_obs": composition.sun_angle_obs, **composition.env}
