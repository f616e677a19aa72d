"""Collection for training: torchrl's one-process ``Collector``'s batches, bit for bit, from a loop of our own.

Equality: tests/test_collect.py. Why: docs/training.md#ppo-hyperparameters-table-2. A policy's ``complete(batch)``,
if any, runs on each stacked batch.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, DoubleToFloat, EnvBase, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from inspection.constants import PENALTY_KINDS
from inspection.task import check_choice

if TYPE_CHECKING:
    from inspection.networks import SamplingPolicy


def rollouts(env: EnvBase, policy, frames_per_batch: int, total_frames: int,
             after_step=None) -> Iterator[TensorDictBase]:
    """Batches [B, frames_per_batch / B] from ``env`` [B] driven by ``policy`` until ``total_frames`` env steps
    (rounded up to whole batches), from ``env.reset()``; ``after_step(out)`` sees each step's tensordict. Raises
    ValueError where B does not divide ``frames_per_batch``."""
    B = env.batch_size.numel()
    if frames_per_batch % B:
        raise ValueError(f"frames_per_batch ({frames_per_batch}) must be a multiple of the env's batch size ({B})")
    steps = frames_per_batch // B
    door = bulk_door(env)
    stepped = env if door is None else env.base_env
    complete = getattr(policy, "complete", None)  # per-step work the policy leaves for the whole batch
    carrier = stepped.reset()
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
            door.finish(batch)
        if complete is not None:
            complete(batch)
        yield batch


def stack(record: list[TensorDictBase], batch_size: torch.Size) -> TensorDictBase:
    """``torch.stack(record, dim=len(batch_size))`` without tensordict's per-leaf checks (steps that disagree in keys
    or hold more than tensors and plain tensordicts: tensordict's stack)."""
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
        self.previous_done = None  # the last step's done flags of the batch before, [B, 1]; None before the first

    def cast_root(self, carrier: TensorDictBase) -> None:
        for key in self.root:
            carrier.set(key, carrier.get(key).to(torch.float32))

    def finish(self, batch: TensorDictBase) -> None:
        time_dim = batch.batch_dims - 1
        for key in self.keys:
            value = batch.get(("next", key), None)
            if value is not None:
                batch.set(("next", key), value.to(torch.float32))
        done = batch.get(("next", "done"))
        # the very first root is_init is true everywhere (a full reset)
        start = torch.ones_like(done.select(time_dim, 0)) if self.previous_done is None else self.previous_done
        is_init = torch.cat([start.unsqueeze(time_dim), done.narrow(time_dim, 0, done.shape[time_dim] - 1)], time_dim)
        batch.set("is_init", is_init)
        batch.set(("next", "is_init"), torch.zeros_like(done))
        self.previous_done = done.select(time_dim, done.shape[time_dim] - 1).clone()


def bulk_door(env: EnvBase) -> BulkDoor | None:
    """A :class:`BulkDoor` where ``env``'s transforms are exactly ``InitTracker()`` then ``DoubleToFloat`` (forward
    keys only); None otherwise (the loop then steps ``env`` whole)."""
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


# ------------------------------------------------------------------ the ways to learn with the filter
class Replace:
    """The ``replace`` way (docs/training.md#ways-to-learn-with-the-filter): ``complete`` makes each batch's ``action``
    the executed one and takes the ``penalty`` off the reward; ValueError for an unknown ``penalty_kind``."""

    def __init__(self, sampling: SamplingPolicy, penalty: float = 0.0, penalty_kind: str = "norm"):
        check_choice("penalty_kind", penalty_kind, PENALTY_KINDS)
        self.sampling, self.penalty, self.penalty_kind = sampling, float(penalty), penalty_kind

    def __call__(self, tensordict):
        return self.sampling(tensordict)

    def complete(self, batch) -> None:
        key = self.sampling.key
        after = lambda name: ("next", key(name))  # noqa: E731
        executed = batch.get(after("action_applied"))
        batch.set(key("action"), executed.to(batch.get(key("action")).dtype))
        if self.penalty:
            if self.penalty_kind == "norm":
                term = torch.linalg.vector_norm(executed - batch.get(after("action_desired")), dim=-1, keepdim=True)
            else:
                term = batch.get(after("rta_intervened")).to(torch.float64)
            reward = batch.get(after("reward"))
            batch.set(after("reward"), reward - (self.penalty * term).to(reward.dtype))
        self.sampling.complete(batch)
