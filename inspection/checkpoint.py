"""The one checkpoint format of a trained NNC, one deputy's or a team's: :class:`Checkpoint`, read and written.

A team's earlier formats read as this one; why a checkpoint is data: docs/composition.md#a-checkpoint-is-data.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

import torch

from inspection.constants import OFF_POLICY_LEARNERS
from inspection.task import OBS_VARIANTS, action_size, check_choice
from inspection.factory import Composition, UntrustedSpec
from inspection.networks import DeterministicPolicy, policy_network, squashed
from inspection.transforms import observation_scale

CHECKPOINT_FORMAT = "inspection-ppo"
TEAM_CHECKPOINT_FORMAT = "inspection-team-ppo"  # a team's before the one format (version 1): still read
CHECKPOINT_VERSION = 2
CHECKPOINT_NAME = "last.pt"


@dataclass
class Checkpoint:
    """The checkpoint format: required fields every checkpoint holds (a slim one too), optional the training state."""

    obs: str  # the observation variant
    sun_angle_obs: str
    hidden: list
    state_dict: dict  # the actor MLP: observation -> mean, log-std
    value: dict  # the critic MLP ({} in a slim checkpoint)
    config: dict  # the run's resolved config
    composition: dict  # the env it trained in (inspection.factory.Composition.to_dict; a team's with num_deputies)
    choices: dict = field(default_factory=dict)  # the run's config group choices
    collected_steps: int = 0
    iteration: int = 0
    total_steps: int = 0
    finished: bool = False
    optimizer: dict | None = None
    kl_coeff: float | None = None
    rng: dict | None = None
    env_state: dict | None = None  # the trainer's act3 Δv curriculum (AdaptiveDeltaVScale.state_dict)
    lagrangian: dict | None = None  # learn=lagrangian: inspection.lagrangian.Lagrangian.state_dict
    replay: dict | None = None  # learn.learner=sac | td3: the replay buffer, oldest first (inspection.sac)
    num_deputies: int | None = None  # None: one deputy; else a team's, with the three fields below
    policy: str | None = None  # shared | per_deputy
    algorithm: str | None = None  # mappo | ippo
    critic: str | None = None  # centralized | per_deputy

    def to_dict(self) -> dict:
        """What ``torch.save`` writes: format, version, ``observation_scale`` and every field."""
        out = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
               "observation_scale": observation_scale(self.obs, self.sun_angle_obs)}
        out.update({f.name: getattr(self, f.name) for f in fields(self)})
        return out


def save_checkpoint(path: str | Path, checkpoint: Mapping) -> Path:
    """Write ``checkpoint`` to ``path`` atomically (:func:`inspection.runs.atomic_write`); returns ``path``."""
    from inspection.runs import atomic_write

    return atomic_write(path, lambda file: torch.save(dict(checkpoint), file))


def _unresolvable(path: Path) -> str | None:
    """Why ``path`` does not resolve (a symbolic link loop or a dangling link on it), else None."""
    for part in (*reversed(path.parents), path):  # from the root: past a loop, lstat fails and is_symlink is False
        if not part.is_symlink():
            continue
        try:
            part.stat()
        except OSError as error:
            if error.errno == errno.ELOOP:
                why = f"{str(part)!r} is a symbolic link loop"
            elif error.errno == errno.ENOENT:
                why = f"{str(part)!r} is a symbolic link to {os.readlink(part)!r}, which does not exist"
            else:
                continue
            where = "" if part == path else f"{str(path)!r} cannot be resolved: "
            return f"{where}{why}; give a run folder or a checkpoint file"
    return None


def checkpoint_path(path_or_run_dir: str | Path) -> Path:
    """The checkpoint file of a run folder, a checkpoints folder or a file; ``FileNotFoundError`` if none."""
    path = Path(path_or_run_dir)
    if path.is_file():
        return path
    for candidate in (path / "checkpoints" / CHECKPOINT_NAME, path / CHECKPOINT_NAME):
        if candidate.is_file():
            return candidate
    if not path.exists():
        raise FileNotFoundError(_unresolvable(path) or f"no such run folder or checkpoint: {str(path)!r}")
    for candidate in (path, path / "checkpoints" / CHECKPOINT_NAME, path / CHECKPOINT_NAME):
        if candidate.suffix == ".pt" and candidate.is_dir():
            raise FileNotFoundError(f"{str(candidate)!r} is a folder, not a checkpoint file: give a run folder or "
                                    f"a {CHECKPOINT_NAME} that inspection.train wrote")
    raise FileNotFoundError(
        f"no checkpoint in {str(path)!r}: looked for checkpoints/{CHECKPOINT_NAME} and {CHECKPOINT_NAME} "
        "(a run writes its first one after train.checkpoint_every iterations)"
    )


def find_runs(root: str | Path) -> list[Path]:
    """Run folders (each holding ``checkpoints/last.pt``) at or under ``root``, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"run must be a run folder or a sweep folder, got {str(root)!r}, which is not a folder")
    if (root / "checkpoints" / CHECKPOINT_NAME).is_file():
        return [root]
    runs = sorted(p.parent.parent for p in root.rglob(f"checkpoints/{CHECKPOINT_NAME}"))
    if not runs:
        raise FileNotFoundError(f"no trained NNC under {str(root)!r}: no */checkpoints/{CHECKPOINT_NAME} found")
    return runs


REQUIRED_KEYS = ("format", "version") + tuple(f.name for f in fields(Checkpoint) if f.default is MISSING
                                               and f.default_factory is MISSING)


def load_failure(error: Exception) -> str:
    """torch.load's error in one line, less its advice to load with weights_only=False."""
    text = str(error)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    lines = [line.strip() for line in text.splitlines() if line.strip() and "weights_only" not in line]
    return f"{type(error).__name__}: {lines[0]}" if lines else type(error).__name__


def is_team(checkpoint) -> bool:
    """Whether a loaded checkpoint (or any object) is a team's, of either format."""
    return isinstance(checkpoint, Mapping) and (checkpoint.get("num_deputies") is not None
                                                or checkpoint.get("format") == TEAM_CHECKPOINT_FORMAT)


def _upgraded(checkpoint):
    """A team checkpoint of an earlier format in this one; anything else as it is."""
    env = checkpoint.get("env") if isinstance(checkpoint, dict) else None
    if not (is_team(checkpoint) and isinstance(env, dict) and checkpoint.get("composition") is None):
        return checkpoint
    if checkpoint.get("format") == TEAM_CHECKPOINT_FORMAT and checkpoint.get("version") == 1:
        checkpoint = {**checkpoint, "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                      "num_deputies": env.get("num_deputies")}
    config = dict(checkpoint.get("config") or {})
    rta = config.get("rta")
    if isinstance(rta, dict) and "enabled" not in rta:  # its rta.mode: off | a filter mode, now rta=off|on + mode
        mode = rta.get("mode", "off")
        config["rta"] = {**rta, "enabled": mode != "off", "mode": "decentralized" if mode == "off" else mode}
    if isinstance(config.get("rta"), dict) and "transforms" not in config:  # the filter's slot, as train.yaml has it
        config["transforms"] = {"rta": config["rta"]}
    composition = {"obs": env.get("obs"), "sun_angle_obs": env.get("sun_angle_obs", "wrapped"), "transforms": {},
                   "env": {k: v for k, v in env.items() if k not in ("obs", "sun_angle_obs")}}
    return {**checkpoint, "composition": composition, "config": config,
            "obs": composition["obs"], "sun_angle_obs": composition["sun_angle_obs"]}


def load_checkpoint(path_or_run_dir: str | Path, map_location="cpu") -> dict:
    """The checkpoint dict (with ``path``) by ``torch.load(weights_only=True)``; a one-line ``ValueError`` if none."""
    path = checkpoint_path(path_or_run_dir)
    if path.stat().st_size == 0:
        raise ValueError(f"{str(path)!r} is empty (0 bytes): a checkpoint is a file inspection.train wrote (atomically: "
                         "never empty)")
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:
        # torch's own message advises weights_only=False, which would run whatever code the file holds
        raise ValueError(f"{str(path)!r} is not a readable checkpoint: corrupt, truncated or not written by "
                         f"inspection.train ({load_failure(error)})") from None
    checkpoint = _upgraded(checkpoint)
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{str(path)!r} is not an {CHECKPOINT_FORMAT} checkpoint written by inspection.train")
    if checkpoint.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{str(path)!r}: checkpoint version {checkpoint.get('version')!r}, this code reads version "
                         f"{CHECKPOINT_VERSION} only (retrain, or train with the version of inspection that wrote it)")
    missing = [key for key in REQUIRED_KEYS if key not in checkpoint]
    if missing:
        raise ValueError(f"{str(path)!r}: checkpoint lacks {missing}")
    non_finite = non_finite_tensors(checkpoint)
    if non_finite:  # refused here, not as a NaN action mid-run that names no file
        raise ValueError(f"{str(path)!r} holds non-finite weights: {'; '.join(non_finite)}. The weights must be finite: "
                         "take an earlier checkpoint of the run, or retrain it")
    checkpoint["path"] = str(path)
    return checkpoint


def read_each(runs, read, log) -> tuple[list, list[str]]:
    """``([(run, read(run)), ...], refusals)``, each refusal (``ValueError``, ``OSError``) one line on ``log``; the
    first is raised when all are refused."""
    read_runs, errors = [], []
    for run in runs:
        try:
            read_runs.append((run, read(run)))
        except (ValueError, OSError) as error:
            errors.append(error)
    if errors and not read_runs:
        raise errors[0]  # the entry point's one line
    for error in errors:
        log.warning("refused, not evaluated: %s", error)
    return read_runs, [str(error) for error in errors]


def non_finite_tensors(checkpoint: Mapping) -> list[str]:
    """The actor's and critic's non-finite tensors with counts: ``state_dict['0.weight']: 1 NaN of 64 values``."""
    found = []
    for part in ("state_dict", "value"):
        for name, tensor in (checkpoint.get(part) or {}).items():
            if torch.is_tensor(tensor) and tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
                counts = {"NaN": int(tensor.isnan().sum()), "infinite": int(tensor.isinf().sum())}
                found.append(f"{part}[{name!r}]: " + ", ".join(f"{n} {kind}" for kind, n in counts.items() if n)
                             + f" of {tensor.numel()} values")
    return found


def stored_composition(checkpoint: Mapping, trusted: bool = False) -> Composition:
    """A loaded checkpoint's composition, checked unless ``trusted`` (``UntrustedSpec`` names file and slot)."""
    try:
        return Composition.from_dict(checkpoint["composition"], trusted=trusted)
    except UntrustedSpec as error:
        raise UntrustedSpec(f"{checkpoint['path']!r} was refused, nothing built: its stored composition's {error}. "
                            "Evaluate it only if you trust the file: trust=true (Python: trusted=True)") from None


def load_policy(path_or_run_dir: str | Path, obs: str | None = None, *, clip: bool = True,
                map_location="cpu", trusted: bool = False) -> DeterministicPolicy:
    """:func:`read_policy` of :func:`load_checkpoint`: a run's NNC; ``FileNotFoundError`` without a checkpoint."""
    return read_policy(load_checkpoint(path_or_run_dir, map_location), obs, clip=clip, trusted=trusted)


def read_policy(checkpoint: Mapping, obs: str | None = None, *, clip: bool = True,
                trusted: bool = False) -> DeterministicPolicy:
    """A loaded checkpoint's NNC as a :class:`DeterministicPolicy` in eval mode; ``ValueError`` for a variant other
    than ``obs``, misfit weights, or an untrusted composition."""
    variant = checkpoint["obs"]
    if obs is not None:
        check_choice("obs", obs, OBS_VARIANTS)
        if obs != variant:
            raise ValueError(f"{checkpoint['path']!r} is an NNC for obs={variant!r}, asked for obs={obs!r}")
    expected = observation_scale(variant, checkpoint["sun_angle_obs"])
    stored = checkpoint.get("observation_scale")
    if stored is not None and (stored.shape != expected.shape or not torch.allclose(stored.double(), expected)):
        raise ValueError(f"{checkpoint['path']!r} was trained with an observation normalization this code does not "
                         "produce; retrain or fix inspection.transforms")
    composition = stored_composition(checkpoint, trusted)
    if is_team(checkpoint):  # lazily: a deputy's run never loads the team's networks
        from inspection.team.networks import team_policy_network

        network = team_policy_network(variant, composition.num_deputies, checkpoint["policy"],
                                      tuple(checkpoint["hidden"]))
    else:
        network = policy_network(variant, tuple(checkpoint["hidden"]))
        if ((checkpoint["config"] or {}).get("learn") or {}).get("learner") in OFF_POLICY_LEARNERS:  # box·tanh(loc)
            network = squashed(network, action_size(variant))
    network.requires_grad_(False)
    try:
        network.load_state_dict(checkpoint["state_dict"])
    except RuntimeError as error:
        raise ValueError(f"{checkpoint['path']!r}: the policy weights do not fit the network: {error}") from error
    metadata = {key: checkpoint.get(key) for key in ("path", "collected_steps", "iteration", "finished", "choices")}
    return DeterministicPolicy(network.eval(), composition, clip=clip, config=checkpoint["config"],
                               metadata=metadata).eval()


# The slim form the lab reads: the policy, its normalization and where it came from; no optimizer, no critic.
SHIPPED_KEYS = ("format", "version", "obs", "sun_angle_obs", "observation_scale", "hidden", "state_dict",
                "collected_steps", "iteration", "finished", "composition", "config", "choices",
                "num_deputies", "policy", "algorithm", "critic")


def slim(checkpoint: Mapping) -> dict:
    """The slim checkpoint of a full one: ``SHIPPED_KEYS``, an empty critic."""
    out = {k: checkpoint[k] for k in SHIPPED_KEYS if k in checkpoint}
    out["value"] = {}
    return out

