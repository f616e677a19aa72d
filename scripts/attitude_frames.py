"""docs/figures/attitude_frames.png: the 6-DOF task's frames and conventions, drawn from the code's own functions
(docs/dynamics.md, "Six degrees of freedom"): Hill's frame at the chief (x radial out, y along-track, z orbit
normal), a deputy's body axes R(q)·e_i, its boresight b = R(q)·e1 with the camera's 60° cone, the Sun's direction
[cos θ, −sin θ, 0] turning clockwise about z, and the boresight's 30° keep-out cone about it.

    python scripts/attitude_frames.py [--out docs/figures/attitude_frames.png]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inspection.attitude import FIELD_OF_VIEW, rotation_matrix  # noqa: E402
from inspection.chief import sun_vector  # noqa: E402


def cone(ax, apex: np.ndarray, axis: np.ndarray, half_angle: float, length: float, color: str) -> None:
    """A cone's rim and four generators from ``apex`` about unit ``axis``."""
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    t = np.linspace(0, 2 * np.pi, 60)
    rim = apex[:, None] + length * (math.cos(half_angle) * axis[:, None]
                                    + math.sin(half_angle) * (np.cos(t) * u[:, None] + np.sin(t) * v[:, None]))
    ax.plot(*rim, color=color, lw=0.8)
    for k in range(0, 60, 15):
        ax.plot(*np.stack([apex, rim[:, k]], 1), color=color, lw=0.6)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/figures/attitude_frames.png")
    args = parser.parse_args()
    figure = Figure(figsize=(7.5, 6.5))
    ax = figure.add_subplot(projection="3d")
    for i, (name, color) in enumerate(zip("xyz", ("C3", "C2", "C0"))):
        e = np.eye(3)[i] * 1.2
        ax.quiver(0, 0, 0, *e, color=color, lw=1.5, arrow_length_ratio=0.1)
        ax.text(*(1.3 * e), f"Hill {name}", color=color)
    deputy = np.array([2.2, 1.6, 1.0])
    look = -deputy / np.linalg.norm(deputy)  # the boresight toward the chief: q turns e1 onto it
    axis = np.cross([1.0, 0.0, 0.0], look)
    half = math.acos(look[0]) / 2
    q = torch.tensor([*(math.sin(half) * axis / np.linalg.norm(axis)), math.cos(half)], dtype=torch.float64)
    R = rotation_matrix(q).numpy()
    for i, name in enumerate(("b = R(q)e₁", "R(q)e₂", "R(q)e₃")):
        ax.quiver(*deputy, *(0.8 * R[:, i]), color=("k", "0.45", "0.45")[i], lw=1.2, arrow_length_ratio=0.12)
        ax.text(*(deputy + 0.9 * R[:, i]), name, fontsize=8)
    cone(ax, deputy, R[:, 0], FIELD_OF_VIEW / 2, 1.2, "C1")
    theta = math.radians(-60.0)
    sun = sun_vector(torch.tensor([theta], dtype=torch.float64)).numpy()
    ax.quiver(0, 0, 0, *(1.8 * sun), color="goldenrod", lw=2, arrow_length_ratio=0.08)
    ax.text(*(1.9 * sun + [0, 0, -0.5]), "Sun ŝ = [cos θ, −sin θ, 0]\n(θ grows: clockwise about z)", color="goldenrod",
            fontsize=8)
    cone(ax, deputy, sun, math.radians(30.0), 0.9, "goldenrod")
    ax.text(*(deputy + 0.9 * sun + [-1.2, 0, 0.6]), "b stays ≥ 30° from ŝ", color="goldenrod", fontsize=8)
    ax.text(*(deputy + [0.3, 0.0, 0.1]), "deputy", fontsize=8)
    ax.scatter([0], [0], [0], s=200, color="0.6")
    ax.text(0.05, 0.05, -0.35, "chief", fontsize=8)
    ax.set(xlim=(-2, 3), ylim=(-1, 3), zlim=(-1, 2), xlabel="x (radial)", ylabel="y (along-track)", zlabel="z")
    ax.set_title("6-DOF frames: Hill's at the chief, a deputy's body axes R(q)·eᵢ,\ncamera 60° cone (orange) and "
                 "the Sun's 30° keep-out cone about ŝ (gold)", fontsize=9)
    ax.view_init(elev=22, azim=-60)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out, dpi=130, bbox_inches="tight")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
