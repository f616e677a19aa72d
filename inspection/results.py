"""Results files: JSON written atomically, stamped with the commit, date, machine and command line.

README.md#results."""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch

from inspection.runs import atomic_text

REPO = Path(__file__).resolve().parent.parent


def git_state() -> dict:
    """``commit`` of the checkout and ``modified`` tracked files (``unknown`` without git)."""
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                                check=True).stdout.strip()
        modified = subprocess.run(["git", "diff", "HEAD", "--name-only"], cwd=REPO, capture_output=True, text=True,
                                  check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        return {"commit": "unknown", "modified": []}
    return {"commit": commit, "modified": modified}


def stamp() -> dict:
    """Where a number came from: commit, UTC date, machine, command line."""
    return {
        **git_state(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"node": platform.node(), "processor": platform.processor() or platform.machine(),
                    "platform": platform.platform(), "cpu_count": os.cpu_count(),
                    "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
                    "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None},
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
    }


def write_results(path: str | Path, data: dict) -> Path:
    """``data`` with a ``stamp`` (:func:`stamp`) as JSON at ``path`` (atomic); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_text(path, json.dumps({"stamp": stamp(), **data}, indent=2, default=float) + "\n")


def synchronize() -> None:
    """Wait for the GPU's queued work when CUDA is in use (before a clock read)."""
    if torch.cuda.is_initialized():
        torch.cuda.synchronize()


def best_time(fn, repeats: int) -> float:
    """The fastest of ``repeats`` calls of ``fn``, s (GPU work included), after a warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        synchronize()
        start = time.perf_counter()
        fn()
        synchronize()
        times.append(time.perf_counter() - start)
    return min(times)
