"""The checkpoint of a trained team (``python -m inspection.team.train``), read with ``torch.load(weights_only=True)``.

| key | meaning |
|---|---|
| ``format``, ``version`` | "inspection-team-ppo", 1 (not the single NNC's "inspection-ppo": ``load_policy`` refuses it) |
| ``env`` | the ``InspectionEnv`` keywords that rebuild the team's env: ``num_deputies``, ``obs``, ``sun_angle_obs``, ``reward``, ``illumination``, ``crash_radius``, ``collision_distance``, ``max_distance``, ``max_steps``, ``dt``, ``start_separation`` |
| ``policy``, ``algorithm``, ``critic`` | shared \\| per_deputy; mappo \\| ippo; centralized \\| per_deputy (the algorithm's critic) |
| ``hidden``, ``state_dict`` | the policy (:func:`inspection.team.networks.team_policy_network`: observation -> mean, log-std per deputy) |
| ``value`` | the critic (:func:`inspection.team.networks.team_value_network`) |
| ``config``, ``choices`` | the run's resolved config and its group choices |
| ``optimizer``, ``kl_coeff``, ``collected_steps``, ``iteration``, ``total_steps``, ``finished``, ``rng``, ``env_state`` | the training state; ``env_state`` holds the act3 reward's adaptive Δv scale (``AdaptiveDeltaVScale.state_dict``) |

Written atomically by :func:`inspection.checkpoint.save_checkpoint` to ``<run>/checkpoints/last.pt``;
:func:`ship_team` writes the slim form the lab flies (:func:`slim_team`).
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule

from inspection.checkpoint import CHECKPOINT_FORMAT, TEAM_CHECKPOINT_FORMAT, checkpoint_path, load_failure, non_finite_tensors
from inspection.env import InspectionEnv
from inspection.factory import UntrustedSpec, check_plain_data
from inspection.team.networks import ALGORITHMS, deterministic_team_policy, team_policy_network

TEAM_CHECKPOINT_VERSION = 1


@dataclass
class TeamCheckpoint:
    """The team checkpoint as one typed definition (the module's table); ``to_dict`` is what is written."""

    env: dict  # InspectionEnv keywords (env_keywords)
    policy: str
    algorithm: str
    hidden: list
    state_dict: dict
    value: dict
    config: dict
    choices: dict = field(default_factory=dict)
    collected_steps: int = 0
    iteration: int = 0
    total_steps: int = 0
    finished: bool = False
    optimizer: dict | None = None
    kl_coeff: float | None = None
    rng: dict | None = None
    env_state: dict | None = None

    def to_dict(self) -> dict:
        out = {"format": TEAM_CHECKPOINT_FORMAT, "version": TEAM_CHECKPOINT_VERSION,
               "critic": ALGORITHMS[self.algorithm]}
        out.update({f.name: getattr(self, f.name) for f in fields(self)})
        return out


REQUIRED_KEYS = ("format", "version") + tuple(f.name for f in fields(TeamCheckpoint) if f.default is MISSING
                                               and f.default_factory is MISSING)


def env_keywords(env: InspectionEnv) -> dict:
    """The keywords that rebuild ``env`` (batch size, device and seed aside): ``InspectionEnv(**keywords)``."""
    return {"num_deputies": env.num_deputies, "obs": env.obs, "sun_angle_obs": env.sun_angle_obs,
            "reward": env.reward, "illumination": env.illumination, "crash_radius": env.crash_radius,
            "collision_distance": env.collision_distance, "max_distance": env.max_distance,
            "max_steps": env.max_steps, "dt": env.dt, "start_separation": env.start_separation}


def load_team_checkpoint(path_or_run_dir: str | Path, map_location="cpu") -> dict:
    """Read a team checkpoint (a run folder, its checkpoints folder or the file) with ``weights_only=True``;
    ``ValueError`` naming the file when it is empty, unreadable, not a team's, another version or not finite."""
    path = checkpoint_path(path_or_run_dir)
    if path.stat().st_size == 0:
        raise ValueError(f"{str(path)!r} is empty (0 bytes): a team checkpoint is a file inspection.team.train wrote")
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:
        raise ValueError(f"{str(path)!r} is not a readable checkpoint: corrupt, truncated or not written by "
                         f"inspection.team.train ({load_failure(error)})") from None
    found = checkpoint.get("format") if isinstance(checkpoint, dict) else None
    if found != TEAM_CHECKPOINT_FORMAT:
        single = " (it is a single deputy's NNC: inspection.checkpoint.load_policy reads it)" \
            if found == CHECKPOINT_FORMAT else ""
        raise ValueError(f"{str(path)!r} is not an {TEAM_CHECKPOINT_FORMAT} checkpoint written by "
                         f"inspection.team.train{single}")
    if checkpoint.get("version") != TEAM_CHECKPOINT_VERSION:
        raise ValueError(f"{str(path)!r}: team checkpoint version {checkpoint.get('version')!r}, this code reads "
                         f"version {TEAM_CHECKPOINT_VERSION} only")
    missing = [key for key in REQUIRED_KEYS if key not in checkpoint]
    if missing:
        raise ValueError(f"{str(path)!r}: team checkpoint lacks {missing}")
    try:  # the env keywords are data: no Hydra node among them (docs/composition.md#a-checkpoint-is-data)
        check_plain_data(checkpoint["env"], "env")
    except UntrustedSpec as error:
        raise UntrustedSpec(f"{str(path)!r} was refused: its {error}") from None
    non_finite = non_finite_tensors(checkpoint)
    if non_finite:
        raise ValueError(f"{str(path)!r} holds non-finite weights: {'; '.join(non_finite)}")
    checkpoint["path"] = str(path)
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


def slim_team(checkpoint: dict) -> dict:
    """The slim form of a team checkpoint the lab flies (``inspection/policies/team_3_all.pt``): the policy, the env
    keywords, the config and the counters; no critic (``value`` empty), optimizer, RNG or env state."""
    out = {key: value for key, value in checkpoint.items() if key != "path"}
    out.update(value={}, optimizer=None, rng=None, env_state=None)
    return out


def ship_team(run: str | Path, destination: str | Path) -> Path:
    """Write the slim checkpoint of team run ``run`` to ``destination`` (atomic); returns the path."""
    from inspection.checkpoint import save_checkpoint

    return save_checkpoint(destination, slim_team(load_team_checkpoint(run)))
