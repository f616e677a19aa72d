"""The paper's figures from recorded episodes: matplotlib ``Figure`` objects (no pyplot, no backend change)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from matplotlib.figure import Figure
import numpy as np  # noqa: E402
import torch

from inspection.attitude import boresight
from inspection.chief import CHIEF_RADIUS, inspection_points  # noqa: E402
from inspection.rta.cbf import COLLISION_RADIUS  # noqa: E402  (m, r_d + r_c)
from inspection.runs import atomic_write  # noqa: E402


def save(figure: Figure, path_without_suffix: str | Path) -> list[Path]:
    """Save ``<path>.png`` and ``<path>.pdf``, each atomically; returns both paths."""
    base = Path(path_without_suffix)
    base.parent.mkdir(parents=True, exist_ok=True)
    paths = [base.with_suffix(".png"), base.with_suffix(".pdf")]
    for path in paths:
        atomic_write(path, lambda file: figure.savefig(file, format=path.suffix[1:], dpi=120, bbox_inches="tight"))
    return paths


BORESIGHT_ARROWS = 20  # about this many boresight arrows along a path (one every k steps)


def sphere(radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z [24, 12] m: a mesh of the sphere of ``radius`` m around the origin, for ``plot_surface`` or
    ``plot_wireframe``."""
    u, v = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
    return radius * np.cos(u) * np.sin(v), radius * np.sin(u) * np.sin(v), radius * np.cos(v)


def draw_chief(ax, inspected: np.ndarray | None = None, weights: np.ndarray | None = None):
    """The chief's sphere and 99 points (inspected green, others red) on a 3D axis; with ``weights`` [99]
    coloured by weight and that scatter returned (a colorbar's mappable), else None."""
    ax.plot_surface(*sphere(CHIEF_RADIUS * 0.97), color="0.8", alpha=0.3, linewidth=0)
    points = inspection_points().numpy()
    seen = np.zeros(len(points), bool) if inspected is None else np.asarray(inspected, bool)
    if weights is not None:
        return ax.scatter(*points.T, s=np.where(seen, 16.0, 4.0), c=np.asarray(weights), cmap="viridis",
                          label="points by weight (large: inspected)")
    ax.scatter(*points[seen].T, s=6, c="tab:green", label="inspected")
    ax.scatter(*points[~seen].T, s=6, c="tab:red", label="not inspected")
    return None


def equal_3d(ax, xyz: np.ndarray) -> None:
    """Equal 3-D limits on ``ax``: a cube around ``xyz`` [K, 3] m and the chief."""
    center = (xyz.max(0) + xyz.min(0)) / 2
    half = max((xyz.max(0) - xyz.min(0)).max() / 2, CHIEF_RADIUS)
    for axis, c in zip("xyz", center):
        getattr(ax, f"set_{axis}lim")(c - half, c + half)


def trajectory_3d(ax, positions: Mapping[str, np.ndarray], inspected: np.ndarray | None = None,
                  weights: np.ndarray | None = None):
    """``positions[label]`` [T, 3] m in Hill's frame around the chief; returns :func:`draw_chief`'s."""
    points = draw_chief(ax, inspected, weights)
    stacked = []
    for label, xyz in positions.items():
        ax.plot(*np.asarray(xyz).T, lw=1, label=label)
        ax.scatter(*np.asarray(xyz)[0], marker="o", s=15)
        stacked.append(np.asarray(xyz))
    equal_3d(ax, np.concatenate(stacked + [np.zeros((1, 3))]))
    _label_3d(ax)
    return points


def boresight_arrows(ax, position: np.ndarray, quaternion: np.ndarray, length: float):
    """Boresight R(q)·[1, 0, 0] arrows (``length`` m) along ``position`` [T, 3] m, q [T, 4]."""
    every = max(1, len(position) // BORESIGHT_ARROWS)
    direction = boresight(torch.as_tensor(np.asarray(quaternion)[::every], dtype=torch.float64)).numpy()
    return ax.quiver(*np.asarray(position)[::every].T, *direction.T, length=length, normalize=True,
                     color="tab:orange", lw=0.8, label=f"boresight (every {every} steps)")


def _label_3d(ax) -> None:
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(fontsize=7, loc="upper left")


def safety_bands(ax, top: float, radius: float = COLLISION_RADIUS) -> None:
    """Safe (green) band above the collision radius, unsafe (red) below."""
    ax.axhspan(radius, top, color="tab:green", alpha=0.12, label="safe")
    ax.axhspan(0, radius, color="tab:red", alpha=0.12, label="unsafe")
    ax.axhline(radius, color="k", ls=":", label=f"collision radius {radius:g} m")
    if top > 20 * radius:  # a distance axis to hundreds of metres would squash the unsafe band to a line:
        ax.set_yscale("symlog", linthresh=radius)  # linear up to the collision radius, logarithmic above
    ax.set_ylim(0, top)


def distance_axes(ax, time: np.ndarray, distances: Mapping[str, np.ndarray], radius: float = COLLISION_RADIUS) -> None:
    """Distance to the chief vs time on :func:`safety_bands`."""
    safety_bands(ax, max(float(np.max(d)) for d in distances.values()) * 1.05, radius)
    for label, d in distances.items():
        ax.plot(time, d, lw=1, label=label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance to chief (m)")
    ax.legend(fontsize=7)


def episode_figure(episode: Mapping[str, np.ndarray], title: str = "") -> Figure:
    """One episode's panel: ``time`` [T] s, ``position`` [T, 3] m, ``num_inspected`` [T], applied
    ``thrust`` [T - 1, 3] N, ``delta_v`` [T - 1] m/s, ``inspected`` [99] bool; optional ``sensed_position`` [T, 3] m,
    ``weights`` [99], ``quaternion`` [T, 4]."""
    time = np.asarray(episode["time"])
    figure = Figure(figsize=(13, 7.5))
    ax = figure.add_subplot(2, 3, (1, 4), projection="3d")
    positions = {"deputy": episode["position"]}
    if "sensed_position" in episode:
        positions["sensed"] = episode["sensed_position"]
    weighted = trajectory_3d(ax, positions, episode.get("inspected"), episode.get("weights"))
    if weighted is not None:
        figure.colorbar(weighted, ax=ax, shrink=0.5, pad=0.1, label="point weight")
    if "quaternion" in episode:
        xyz = np.asarray(episode["position"])
        size = max(float(np.ptp(xyz, axis=0).max()), 2 * CHIEF_RADIUS)
        boresight_arrows(ax, xyz, episode["quaternion"], 0.06 * size)
        ax.legend(fontsize=7, loc="upper left")
    ax = figure.add_subplot(2, 3, 2)
    ax.plot(time, episode["num_inspected"])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("points inspected")
    ax = figure.add_subplot(2, 3, 3)
    thrust = np.asarray(episode["thrust"])
    for i, axis in enumerate("xyz"):
        ax.plot(time[: len(thrust)], thrust[:, i], lw=0.8, drawstyle="steps-post", label=f"F{axis}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("thrust (N)")
    ax.legend(fontsize=7)
    ax = figure.add_subplot(2, 3, 5)
    ax.plot(time, np.concatenate([[0.0], np.cumsum(episode["delta_v"])]))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("cumulative ΔV (m/s)")
    ax = figure.add_subplot(2, 3, 6)
    distance_axes(ax, time, {"deputy": np.linalg.norm(episode["position"], axis=-1)})
    figure.suptitle(title)
    figure.tight_layout()
    if weighted is not None:  # after the layout, which an inset would upset
        chief_only = figure.add_axes((0.0, 0.0, 0.2, 0.3), projection="3d")  # the weights, legible at any path's scale
        draw_chief(chief_only, episode.get("inspected"), episode.get("weights"))
        equal_3d(chief_only, np.zeros((1, 3)))
        chief_only.set_axis_off()
        chief_only.set_title("the chief's points by weight", fontsize=8, y=-0.05)
    return figure


def metric_boxplots(groups: Mapping[str, Mapping[str, Sequence[float]]], metrics: Sequence[tuple[str, str]]) -> Figure:
    """Box plots of ``groups[label][metric]``, one value per run."""
    figure = Figure(figsize=(3.2 * len(metrics), 3.4))
    axes = figure.subplots(1, len(metrics))
    for ax, (key, label) in zip(np.atleast_1d(axes), metrics):
        labels = list(groups)
        ax.boxplot([groups[g][key] for g in labels])
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=30, fontsize=7)
        ax.set_title(label, fontsize=9)
    figure.tight_layout()
    return figure


def team_figure(episode: Mapping[str, np.ndarray], title: str = "") -> Figure:
    """A team episode record: each deputy's 3D path, and the points on an azimuth/elevation map coloured
    by the deputy that saw each first (grey: none)."""
    figure = Figure(figsize=(11, 4.8))
    ax = figure.add_subplot(1, 2, 1, projection="3d")
    positions, first, points = episode["position"], episode["first_seen_by"], episode["points"]
    M = positions.shape[1]
    colors = [f"C{i}" for i in range(M)]
    # the chief (its points are on the map at the right)
    ax.plot_surface(*sphere(CHIEF_RADIUS), color="0.6", alpha=0.5, linewidth=0)
    for i in range(M):
        ax.plot(*positions[:, i].T, lw=1, color=colors[i], label=f"deputy {i}")
        ax.scatter(*positions[0, i], marker="o", s=15, color=colors[i])
    equal_3d(ax, np.concatenate([positions.reshape(-1, 3), points]))
    _label_3d(ax)
    chart = figure.add_subplot(1, 2, 2)
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    elevation = np.degrees(np.arcsin(np.clip(points[:, 2] / np.linalg.norm(points, axis=1), -1, 1)))
    never = first < 0
    chart.scatter(azimuth[never], elevation[never], s=30, c="0.75", label=f"never seen ({never.sum()})")
    for i in range(M):
        mine = first == i
        chart.scatter(azimuth[mine], elevation[mine], s=30, color=colors[i], label=f"deputy {i} ({mine.sum()})")
    chart.set_xlabel("azimuth (deg)")
    chart.set_ylabel("elevation (deg)")
    chart.set_xlim(-185, 185)
    chart.set_ylim(-95, 95)
    chart.set_title("the chief's points, by the deputy that saw them first", fontsize=9)
    chart.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=min(M + 1, 4))  # off the points
    figure.suptitle(title, fontsize=10)
    figure.subplots_adjust(wspace=0.3, bottom=0.22)
    return figure
