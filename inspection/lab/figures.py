"""The paper's lab figures from a recording (``emulator.run``), PNG and PDF.

``trajectory`` (simulated deputy vs sensed quadrotor, space frame), ``inspection`` (points, thrust, ΔV,
interventions), ``distance`` (to the chief, safety bands).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle
import numpy as np  # noqa: E402

from inspection import plots  # noqa: E402
from inspection.chief import CHIEF_RADIUS  # noqa: E402
from inspection.rta.cbf import COLLISION_RADIUS  # noqa: E402

SIM_STYLE = {"color": "tab:blue", "label": "simulated deputy", "lw": 1.2}
SENSED_STYLE = {"color": "tab:orange", "label": "sensed quadrotor", "lw": 0.8, "alpha": 0.85}


def _title(rec: Mapping) -> str:
    return f"experiment {int(rec['meta_experiment'])}, {str(rec['meta_loop'])} loop"


def _chief(ax, radius: float = CHIEF_RADIUS, three_d: bool = False):
    if three_d:
        ax.plot_wireframe(*plots.sphere(radius), color="grey", lw=0.3)
    else:
        ax.add_patch(Circle((0, 0), radius, color="grey", alpha=0.4))


def trajectory(rec: Mapping, directory: Path) -> list[Path]:
    sim, sensed, t = rec["simulated_state"], rec["sensed_state"], rec["time_space"]
    fig = Figure(figsize=(13, 8.5))
    ax = fig.add_subplot(2, 2, 1, projection="3d")
    ax.plot(*sim[:, :3].T, **SIM_STYLE)
    ax.plot(*sensed[:, :3].T, **SENSED_STYLE)
    _chief(ax, three_d=True)
    ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m]")
    ax.legend(loc="upper left", fontsize=8)
    for position, (i, j) in zip((2, 3), ((0, 1), (0, 2))):
        ax = fig.add_subplot(2, 2, position)
        ax.plot(sim[:, i], sim[:, j], **SIM_STYLE)
        ax.plot(sensed[:, i], sensed[:, j], **SENSED_STYLE)
        scale, origin = float(rec["meta_position_scale"]), np.asarray(rec["meta_origin"], dtype=float)
        lo = (np.asarray(rec["meta_walls_lower"], dtype=float) - origin) * scale
        hi = (np.asarray(rec["meta_walls_upper"], dtype=float) - origin) * scale
        ax.add_patch(Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], fill=False, ls="--",
                                   color="k", lw=0.8, label="aviary walls"))
        _chief(ax)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"{'xyz'[i]} [m]"), ax.set_ylabel(f"{'xyz'[j]} [m]")
        ax.legend(fontsize=8)
    ax = fig.add_subplot(2, 2, 4)
    ax.plot(t, np.linalg.norm(sensed[:, 3:], axis=-1), **SENSED_STYLE)
    ax.plot(t, np.linalg.norm(sim[:, 3:], axis=-1), **SIM_STYLE)
    ax.set_xlabel("time [s]"), ax.set_ylabel("relative speed [m/s]"), ax.legend(fontsize=8)
    fig.suptitle(f"{_title(rec)}: simulated vs sensed trajectory (space frame)")
    return plots.save(fig, directory / "trajectory")


def inspection(rec: Mapping, directory: Path) -> list[Path]:
    t = rec["time_space"]
    fig = Figure(figsize=(9, 9))
    axes = fig.subplots(3, 1, sharex=True)
    axes[0].plot(t, rec["num_inspected"], color="tab:green")
    axes[0].set_ylabel("points inspected"), axes[0].set_ylim(0, 100)
    for i, c in enumerate(("tab:red", "tab:green", "tab:blue")):
        axes[1].plot(t, rec["thrust"][:, i], color=c, lw=0.8, label=f"$u_{'xyz'[i]}$")
    rta, lab = rec["rta_intervened"].astype(bool), rec["lab_rta_intervened"].astype(bool)
    if rta.any():
        axes[1].plot(t[rta], np.full(rta.sum(), 1.08), "|", color="k", ms=4, label="RTA intervened")
    if lab.any():
        axes[1].plot(t[lab], np.full(lab.sum(), -1.08), "|", color="tab:purple", ms=4, label="lab RTA intervened")
    axes[1].set_ylabel("thrust [N]"), axes[1].set_ylim(-1.15, 1.15), axes[1].legend(fontsize=7, ncol=5)
    axes[2].plot(t, rec["delta_v"], color="tab:brown")
    axes[2].set_ylabel(r"$\Delta V$ [m/s]"), axes[2].set_xlabel("time [s]")
    fig.suptitle(f"{_title(rec)}: inspection, thrust, ΔV")
    return plots.save(fig, directory / "inspection")


def distance(rec: Mapping, directory: Path, collision_radius: float = COLLISION_RADIUS,
             without_rta: Mapping | None = None) -> list[Path]:
    t = rec["time_space"]
    d_sim = np.linalg.norm(rec["simulated_state"][:, :3], axis=-1)
    d_sensed = np.linalg.norm(rec["sensed_state"][:, :3], axis=-1)
    fig = Figure(figsize=(9, 4.5))
    ax = fig.subplots()
    plots.safety_bands(ax, max(float(d_sim.max()), float(d_sensed.max())) * 1.05, collision_radius)
    ax.plot(t, d_sim, **SIM_STYLE)
    ax.plot(t, d_sensed, **SENSED_STYLE)
    if without_rta is not None and int(without_rta["ticks"]):
        d_alone = np.linalg.norm(without_rta["simulated_state"][:, :3], axis=-1)
        ax.plot(without_rta["time_space"], d_alone, color="grey", ls="--", lw=1.0, label="simulated, RTA off")
    ax.set_xlabel("time [s]"), ax.set_ylabel("distance to chief [m]")
    ax.legend(fontsize=8)
    ax.set_title(f"{_title(rec)}: relative distance")
    return plots.save(fig, directory / "distance")


def all_figures(rec: Mapping, directory: str | Path, without_rta: Mapping | None = None) -> list[Path]:
    """Every figure of the run into ``directory`` (``distance``: for experiment 2 or with a ``without_rta``
    recording, drawn in it); returns the paths."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if int(rec["ticks"]) == 0:
        return []
    paths = trajectory(rec, directory) + inspection(rec, directory)
    if int(rec["meta_experiment"]) == 2 or without_rta is not None:
        paths += distance(rec, directory, without_rta=without_rta)
    return paths


def team_figure(runs: Mapping[str, Mapping[str, np.ndarray]], base: str | Path, points: bool = False,
                collision_radius: float = COLLISION_RADIUS) -> list[Path]:
    """A team's runs (``emulator.run_team``) at ``base``: closest pair distance over time per run, with
    ``points`` the points inspected, and trajectories in Hill's y-z plane (space m; o start, x end, * chief)."""
    panels = 1 + int(points)
    fig = Figure(figsize=(4.0 * (panels + len(runs)), 3.6))
    axes = fig.subplots(1, panels + len(runs))
    for name, run in runs.items():
        axes[0].plot(run["time_space"], run["pair_distance"], label=f"filter {name}")
        if points:
            axes[1].plot(run["time_space"], run["num_inspected"], label=f"filter {name}")
    axes[0].axhline(collision_radius, color="k", ls="--", lw=1, label=f"{collision_radius:g} m")
    axes[0].set(xlabel="time (space s)", ylabel="closest pair distance (m)", ylim=(0, None))
    axes[0].legend(fontsize=8)
    if points:
        axes[1].set(xlabel="time (space s)", ylabel="points inspected by the team", ylim=(0, 100))
        axes[1].legend(fontsize=8)
    for ax, (name, run) in zip(axes[panels:], runs.items()):
        p = run["position"]
        for i in range(p.shape[1]):
            line, = ax.plot(p[:, i, 1], p[:, i, 2], lw=1, label=f"deputy {i}")
            ax.plot(p[0, i, 1], p[0, i, 2], "o", color=line.get_color(), ms=4)
            ax.plot(p[-1, i, 1], p[-1, i, 2], "x", color=line.get_color(), ms=5)
        ax.plot(0, 0, "k*", ms=8)
        ax.set(title=f"filter {name}", xlabel="y along-track (m)", ylabel="z cross-track (m)", aspect="equal")
    axes[panels].legend(fontsize=8)
    fig.tight_layout()
    return plots.save(fig, base)
