"""Collection for training: the batches torchrl's ``Collector`` gives, from a loop of our own.

:func:`rollouts` yields what ``Collector(env, policy, frames_per_batch, total_frames)`` yields on one process:
batches [B, T] (T = frames_per_batch / B) of the env's root and ``"next"`` entries, the policy sampling
(``ExplorationType.RANDOM``), the envs going on across batches and resetting where they end
(``step_and_maybe_reset``). It leaves out what training here does not read: trajectory ids, the split into
trajectories, device casts, the collector's policy-weight and seed bookkeeping, and it stacks the T steps once
per batch. ``tests/test_collect.py`` checks its batches against the Collector's, key by key, bit for bit.

The door, once per batch. Training's env is ``TransformedEnv(base, Compose(InitTracker(), <slots>,
DoubleToFloat(observation, reward)))`` (``inspection.factory``). When no slot is switched on (no safety filter,
no lab noise: every training preset), the loop steps the base env itself and does the two door transforms'
work in bulk: the policy's input observation is cast to float32 before the policy reads it (as the door does
after every step and reset), the stacked batch's ``("next", observation)`` and ``("next", reward)`` are cast
once, and ``is_init`` is written from the done flags (true at the very first step and after every env that
ended, as ``InitTracker`` sets it from torchrl's ``_reset``; false in ``"next"``). Through ``TransformedEnv`` each
step and partial reset pays for the wrapper's plumbing (the inverse and forward calls, the reset's merge and the
door's per-step casts); in bulk it costs a few microseconds a step. With a slot switched on (a transform acting
on the action or the observation each step) the loop steps the whole ``TransformedEnv`` as the Collector does.

The policy may leave per-step work for the batch: a ``complete(batch)`` method, when it has one, runs on each
stacked batch before it is yielded (``networks.SamplingPolicy`` computes the log-probabilities there, one
vectorized formula instead of one per step). docs/training.md (PPO, the collection bullet) says how collection
is measured: benchmarks/train_throughput.py, results/train_throughput.json.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, DoubleToFloat, EnvBase, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type


def rollouts(env: EnvBase, policy, frames_per_batch: int, total_frames: int,
             after_step=None) -> Iterator[TensorDictBase]:
    """Batches [B, frames_per_batch / B] from ``env`` (batch size [B]) driven by ``policy`` until ``total_frames``
    env steps (rounded up to whole batches), starting from ``env.reset()``. ``after_step(out)``, when given, sees
    each step's tensordict (root and ``"next"``) before the next step (the trainer's Δv curriculum)."""
    B = env.batch_size.numel()
    if frames_per_batch % B:
        raise ValueError(f"frames_per_batch ({frames_per_batch}) must be a multiple of the env's batch size ({B})")
    steps = frames_per_batch // B
    door = bulk_door(env)
    stepped = env if door is None else env.base_env
    complete = getattr(policy, "complete", None)  # per-step work the policy leaves for the whole batch
    carrier = stepped.reset()
    first = True  # the very first root is_init is true everywhere (a full reset)
    collected = 0
    while collected < total_frames:
        record = []
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            for _ in range(steps):
                if door is not None:
                    door.cast_root(carrier)
                out, carrier = stepped.step_and_maybe_reset(policy(carrier))
                if after_step is not None:
                    after_step(out)
                record.append(out)
        collected += frames_per_batch
        batch = stack(record, env.batch_size)
        if door is not None:
            door.finish(batch, first)
            first = False
        if complete is not None:
            complete(batch)
        yield batch


def stack(record: list[TensorDictBase], batch_size: torch.Size) -> TensorDictBase:
    """``torch.stack(record, dim=len(batch_size))``: the same tensordict (nested ones with their own batch sizes,
    a team's group [B, T, N]), built level by level in half the time of tensordict's stack at 45 leaves and 128
    steps (its per-leaf checks and lookups are what it costs). Steps that disagree in their keys or hold anything
    but tensors and plain tensordicts go to tensordict's stack, which says how they disagree."""
    try:
        return _stack(record, len(batch_size))
    except _Disagree:
        return torch.stack(record, dim=len(batch_size))


class _Disagree(Exception):
    pass


def _stack(tds: list, dim: int) -> TensorDict:
    rows = [dict(td.items()) for td in tds]
    keys = rows[0].keys()
    if any(type(td) is not TensorDict for td in tds) or any(row.keys() != keys for row in rows):
        raise _Disagree
    out = {}
    for key, value in rows[0].items():
        column = [row[key] for row in rows]
        if type(value) is torch.Tensor:
            out[key] = torch.stack(column, dim)
        elif type(value) is TensorDict:
            out[key] = _stack(column, dim)
        else:
            raise _Disagree
    shape = list(tds[0].batch_size)
    shape.insert(dim, len(tds))
    return TensorDict(out, batch_size=shape, device=tds[0].device)


class BulkDoor:
    """``InitTracker`` (root ``is_init``) and ``DoubleToFloat(keys)``, applied to a collected batch at once."""

    def __init__(self, keys: list, root: list):
        self.keys, self.root = keys, root  # the door's keys; those of them the policy reads (observations)
        self.previous_done = None  # the last step's done flags of the batch before, [B, 1]

    def cast_root(self, carrier: TensorDictBase) -> None:
        for key in self.root:
            carrier.set(key, carrier.get(key).to(torch.float32))

    def finish(self, batch: TensorDictBase, first: bool) -> None:
        time_dim = batch.batch_dims - 1
        for key in self.keys:
            value = batch.get(("next", *_tuple(key)), None)
            if value is not None:
                batch.set(("next", *_tuple(key)), value.to(torch.float32))
        done = batch.get(("next", "done"))
        start = torch.ones_like(done.select(time_dim, 0)) if first else self.previous_done
        is_init = torch.cat([start.unsqueeze(time_dim), done.narrow(time_dim, 0, done.shape[time_dim] - 1)], time_dim)
        batch.set("is_init", is_init)
        batch.set(("next", "is_init"), torch.zeros_like(done))
        self.previous_done = done.select(time_dim, done.shape[time_dim] - 1).clone()


def _tuple(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)


def bulk_door(env: EnvBase) -> BulkDoor | None:
    """A :class:`BulkDoor` standing in for ``env``'s transforms when they are exactly ``InitTracker()`` (root
    ``is_init``, one root ``_reset``) then ``DoubleToFloat`` (forward keys only), with nothing between; None
    otherwise (the loop then steps ``env`` whole)."""
    if not isinstance(env, TransformedEnv) or isinstance(env.base_env, TransformedEnv):
        return None
    chain = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
    flat = []
    for transform in chain:
        flat.extend(transform if isinstance(transform, Compose) else [transform])
    if len(flat) != 2 or type(flat[0]) is not InitTracker or type(flat[1]) is not DoubleToFloat:
        return None
    tracker, cast = flat
    if tracker.init_keys != ["is_init"] or list(tracker.reset_keys) != ["_reset"] or cast.in_keys_inv:
        return None
    if list(cast.in_keys) != list(cast.out_keys):
        return None
    observed = set(env.base_env.full_observation_spec.keys(True, True))
    keys = list(cast.in_keys)
    return BulkDoor(keys, [key for key in keys if key in observed])
