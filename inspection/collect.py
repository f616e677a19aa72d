"""Collection for training: the batches torchrl's ``Collector`` gives, from a loop of our own.

:func:`rollouts` yields what ``Collector(env, policy, frames_per_batch, total_frames)`` yields on one process:
batches [B, T] (T = frames_per_batch / B) of the env's root and ``"next"`` entries, the policy sampling
(``ExplorationType.RANDOM``), the envs going on across batches and resetting where they end
(``step_and_maybe_reset``). It leaves out what training here does not read: trajectory ids, the split into
trajectories, device casts, the collector's policy-weight and seed bookkeeping, and it stacks the T steps once
per batch. ``tests/test_collect.py`` checks its batches against the Collector's, key by key, bit for bit.

It is not faster than the Collector: measured against the env alone replaying the same actions (the same
resets) at the fast preset's B = 64 (``benchmarks/train_throughput.py``, results/train_throughput.json), both
collect at about 0.7 of the bare env's rate and about 0.83 of the composed env's (the bare env inside the
``TransformedEnv`` that training steps). The policy's forward and draw cost ≈ 0.45 ms a step (0.27 ms of it the
2×256 MLP, compute-bound), the transforms around the env (InitTracker, the float32 door, and most of all the
partial resets through ``TransformedEnv``) ≈ 18 % of the bare env's time; the loop itself little. It is kept
because it is the whole of collection in twenty lines, the same for one deputy and a team.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type


def rollouts(env: EnvBase, policy, frames_per_batch: int, total_frames: int) -> Iterator[TensorDictBase]:
    """Batches [B, frames_per_batch / B] from ``env`` (batch size [B]) driven by ``policy`` until ``total_frames``
    env steps (rounded up to whole batches), starting from ``env.reset()``."""
    B = env.batch_size.numel()
    if frames_per_batch % B:
        raise ValueError(f"frames_per_batch ({frames_per_batch}) must be a multiple of the env's batch size ({B})")
    steps = frames_per_batch // B
    carrier = env.reset()
    collected = 0
    while collected < total_frames:
        record = []
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            for _ in range(steps):
                out, carrier = env.step_and_maybe_reset(policy(carrier))
                record.append(out)
        collected += frames_per_batch
        yield torch.stack(record, dim=len(env.batch_size))
