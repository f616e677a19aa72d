"""The NNCs leaving the project: :func:`export_policy` (``policy.pt2``, ``policy.onnx``), :func:`ship_selected`."""

from __future__ import annotations

import contextlib
import io
import logging
import subprocess
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
import yaml
from torch import nn

from inspection.checkpoint import load_checkpoint, save_checkpoint, slim
from inspection.networks import DeterministicPolicy
from inspection.runs import atomic_text, atomic_write
from inspection.selection import SELECTED
from inspection.transforms import observation_scale


class ExportedPolicy(nn.Module):
    """The deterministic NNC, its normalization folded in: raw observation [N, n] → thrust [N, 3] N."""

    def __init__(self, policy: DeterministicPolicy):
        super().__init__()
        self.network = policy.network
        self.register_buffer("scale", observation_scale(policy.obs, policy.sun_angle_obs).to(torch.float32))

    def forward(self, raw_observation: torch.Tensor) -> torch.Tensor:
        return self.network(raw_observation.to(torch.float32) * self.scale)[..., :3].clamp(-1.0, 1.0)


def export_policy(policy: DeterministicPolicy, folder: Path) -> dict[str, str]:
    """Write ``policy.pt2`` (``torch.export.load(path).module()``) and, with onnxscript, ``policy.onnx``, any batch
    size: {format: file or why not}."""
    module = ExportedPolicy(policy).eval()
    example = torch.zeros(2, policy.observation_size)  # a batch of 1 would be specialized to a constant
    batch = {0: torch.export.Dim("batch")}
    notes = {}
    program = torch.export.export(module, (example,), dynamic_shapes=(batch,))
    buffer = io.BytesIO()  # torch.export.save wants a path ending in .pt2 or a seekable buffer, not our atomic file
    torch.export.save(program, buffer)
    atomic_write(folder / "policy.pt2", lambda f: f.write(buffer.getvalue()))
    notes["torch_export"] = "policy.pt2"
    try:
        with _quiet_onnx_exporter():
            onnx_program = torch.onnx.export(module, (example,), input_names=["observation"], output_names=["action"],
                                             dynamic_shapes=(batch,), dynamo=True, verbose=False)
        with tempfile.TemporaryDirectory() as scratch:  # ONNXProgram.save wants a path
            onnx_program.save(str(Path(scratch) / "policy.onnx"))
            data = (Path(scratch) / "policy.onnx").read_bytes()
        atomic_write(folder / "policy.onnx", lambda f: f.write(data))
        notes["onnx"] = "policy.onnx"
    except Exception as error:  # the exporter needs the optional onnx and onnxscript packages
        notes["onnx"] = f"not exported: {type(error).__name__}: {error}".splitlines()[0]
    return notes


@contextlib.contextmanager
def _quiet_onnx_exporter():
    """Silence what torch's ONNX exporter says about itself, not about our model."""
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)", category=FutureWarning)
            yield
    finally:
        registration.setLevel(level)


SHIPPED_NAMES = (*(f"{name}.pt" for name in SELECTED), "selected.yaml")


def tracked_by_git(paths: Sequence[Path]) -> list[Path]:
    """Those of ``paths`` that exist and git tracks (none without git)."""
    tracked = []
    for path in paths:
        if not path.is_file():
            continue
        try:
            result = subprocess.run(["git", "ls-files", "--error-unmatch", "--", path.name], cwd=path.parent,
                                    capture_output=True)
        except OSError:  # no git here
            return []
        if result.returncode == 0:
            tracked.append(path)
    return tracked


def check_ship_folder(folder: str | Path, overwrite: bool = False) -> None:
    """``FileExistsError`` for shipped NNCs git tracks in ``folder``, unless ``overwrite``."""
    if overwrite:
        return
    tracked = tracked_by_git([Path(folder) / name for name in SHIPPED_NAMES])
    if tracked:
        raise FileExistsError(f"ship={str(folder)} would overwrite files tracked by git: "
                              f"{', '.join(str(p) for p in tracked)}. Add ship_overwrite=true to replace them, or ship "
                              "into another folder (ship=<folder>).")


def ship_selected(selected: Mapping[str, Mapping], folder: str | Path, overwrite: bool = False) -> list[Path]:
    """Write the selected NNCs as slim checkpoints ``<folder>/<name>.pt`` and ``selected.yaml`` naming their sources
    (git-tracked files replaced only with ``overwrite``)."""
    check_ship_folder(folder, overwrite)
    folder = Path(folder)
    written, sources = [], {}
    for name, choice in selected.items():
        checkpoint = load_checkpoint(choice["run"])
        written.append(save_checkpoint(folder / f"{name}.pt", slim(checkpoint)))
        sources[name] = {"path": f"{name}.pt", "source": str(choice["run"]), "reward": float(choice["reward"]),
                         "seed": checkpoint["config"].get("seed"), "steps": checkpoint.get("collected_steps")}
    atomic_text(folder / "selected.yaml", yaml.safe_dump(sources, sort_keys=False))
    return written
