"""A trained team's checkpoint: :mod:`inspection.checkpoint`'s one format with ``num_deputies`` = M, read with
``torch.load(weights_only=True)``; its policy is :func:`inspection.checkpoint.load_policy`'s, as one deputy's."""

from __future__ import annotations

from pathlib import Path

from inspection.checkpoint import is_team, load_checkpoint


def load_team_checkpoint(path_or_run_dir: str | Path, map_location="cpu") -> dict:
    """:func:`inspection.checkpoint.load_checkpoint` of a team's run folder, checkpoints folder or file; also a
    ``ValueError`` naming the file when it is one deputy's."""
    checkpoint = load_checkpoint(path_or_run_dir, map_location)
    if not is_team(checkpoint):
        raise ValueError(f"{checkpoint['path']!r} is not a team's checkpoint (it is a single deputy's NNC)")
    return checkpoint
