"""A trained team's checkpoint: :mod:`inspection.checkpoint`'s format with ``num_deputies`` = M."""

from __future__ import annotations

from pathlib import Path

from inspection.checkpoint import is_team, load_checkpoint


def load_team_checkpoint(path_or_run_dir: str | Path, map_location="cpu") -> dict:
    """:func:`inspection.checkpoint.load_checkpoint` of a team's run, checkpoints folder or file; ValueError where it
    is one deputy's."""
    checkpoint = load_checkpoint(path_or_run_dir, map_location)
    if not is_team(checkpoint):
        raise ValueError(f"{checkpoint['path']!r} is not a team's checkpoint (it is a single deputy's NNC)")
    return checkpoint
