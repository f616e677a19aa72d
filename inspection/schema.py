"""Typed schemas of the training config (Hydra structured configs): Hydra checks every value's type while it
composes, and names the key, the value and the type in its error (``ppo.batch_size=2.5``: "Value '2.5' of
type 'float' could not be converted to Integer, full_key: ppo.batch_size"). Ranges and relations between
values (a batch that is a multiple of the minibatch, ...) stay in ``inspection.train.validate``.

``register()`` puts the schemas into Hydra's ConfigStore: ``conf/ppo/paper.yaml`` names ``ppo_schema`` in its
defaults, ``conf/train.yaml`` names ``train_schema`` for its ``train`` node. The entry points call it before
Hydra composes; so must code that composes these configs itself (``hydra.compose``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from omegaconf import MISSING


@dataclass
class PPOSchema:
    """conf/ppo/*.yaml: docs/training.md (the paper's Table 2 with RLlib's semantics, and the fast preset)."""

    total_steps: int = MISSING
    num_envs: int = MISSING
    batch_size: int = MISSING
    minibatch_size: int = MISSING
    epochs: int = MISSING
    lr: float = MISSING
    gamma: float = MISSING
    gae_lambda: float = MISSING
    clip_epsilon: float = MISSING
    critic_coeff: float = MISSING
    entropy_coeff: float = MISSING
    value_clip: Optional[float] = MISSING
    value_clip_style: str = MISSING
    kl_coeff: float = MISSING
    kl_target: float = MISSING
    normalize_advantage: bool = MISSING
    max_grad_norm: Optional[float] = MISSING
    init_log_std: float = MISSING


@dataclass
class TrainSchema:
    """The ``train`` node of conf/train.yaml."""

    total_steps: int = MISSING
    checkpoint_every: int = MISSING
    keep_checkpoints: bool = MISSING
    eval_episodes: int = MISSING
    eval_seed: int = MISSING
    resume: Optional[str] = None
    stop_after_iterations: Optional[int] = None


_registered = False


def register() -> None:
    """Store the schemas in Hydra's ConfigStore (once per process)."""
    global _registered
    if _registered:
        return
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    store.store(group="ppo", name="ppo_schema", node=PPOSchema)
    store.store(name="train_schema", node=TrainSchema, package="train")
    _registered = True
