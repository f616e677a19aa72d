"""The filter inside the agent's hold: the held action re-filtered every ``filter_dt`` s at its sub-step's state.

For ``InspectionRTA`` and ``SixDofRTA``. Why: docs/filter.md#filtering-inside-the-hold-filter_dt-option.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from inspection import attitude, dynamics
from inspection.rta.cbf import COLLISION_RADIUS, MAX_DISTANCE, NU0, NU1, V_MAX, CBFParams

FILTER_DT = 0.5  # s: the filter's period inside the agent's 10 s hold (docs/filter.md, "Filtering inside the hold")
# m: added to the chief's collision radius in the rows, covering the hold (a 6-DOF deputy's thrust turns with the body)
COLLISION_MARGIN = 0.05
MAX_SUBSTEPS = 1000  # filter calls per hold: 10 ms at the 10 s step


def speed_margin(filter_dt: float, turn_rate: float = 0.0, u_max: float = dynamics.U_MAX, mass: float = dynamics.MASS,
                 mean_motion: float = dynamics.MEAN_MOTION) -> float:
    """m/s taken off ν0 so that h3 stays ≥ 0 between filter calls ``filter_dt`` s apart, the thrust turning
    at ``turn_rate`` rad/s: m = ½MΔ² of docs/filter.md#filtering-inside-the-hold-filter_dt-option. ValueError where
    v_lo = ν0 − a·filter_dt ≤ 0."""
    a = math.sqrt(3) * u_max / mass + 3 * mean_motion**2 * MAX_DISTANCE + 2 * mean_motion * math.sqrt(3) * V_MAX
    v_lo = NU0 - a * filter_dt
    if v_lo <= 0:
        raise ValueError(f"filter_dt={filter_dt!r} s is too long for a sampled-data margin of the speed row (the "
                         f"thrust can change the speed by ν0 = {NU0} m/s in one sub-step): use < {NU0 / a:.3g} s")
    curvature = (a * a / v_lo + 3 * math.sqrt(3) * mean_motion**2 * V_MAX + 2 * mean_motion * a
                 + turn_rate * math.sqrt(3) * u_max / mass + NU1 * a)
    return 0.5 * curvature * filter_dt**2


def hold_params(filter_dt: float, turn_rate: float = 0.0) -> CBFParams:
    """The six CBFs' constants of a filter every ``filter_dt`` s inside the hold: the collision radius
    COLLISION_MARGIN larger, ν0 :func:`speed_margin` smaller, the rest the paper's."""
    return CBFParams(collision_radius=COLLISION_RADIUS + COLLISION_MARGIN, nu0=NU0 - speed_margin(filter_dt, turn_rate))


def divides(dt: float, filter_dt: float) -> bool:
    """Whether ``dt`` is a whole number, 1 to MAX_SUBSTEPS, of ``filter_dt`` sub-steps."""
    steps = round(dt / filter_dt) if filter_dt > 0 and dt / filter_dt < 2 * MAX_SUBSTEPS else 0
    return 1 <= steps <= MAX_SUBSTEPS and abs(steps * filter_dt - dt) <= 1e-9 * dt


def substeps(dt: float, filter_dt: float) -> int:
    """The number of ``filter_dt`` sub-steps in ``dt`` (ValueError unless :func:`divides`)."""
    if not divides(dt, filter_dt):
        raise ValueError(f"dt must be a whole number (1 to {MAX_SUBSTEPS}) of filter_dt > 0, got dt={dt!r}, "
                         f"filter_dt={filter_dt!r}")
    return round(dt / filter_dt)


def filtered_hold(rta, state: torch.Tensor, action: torch.Tensor, sun_angle: torch.Tensor | None, dt: float,
                  filter_dt: float = FILTER_DT, mean_motion: float = dynamics.MEAN_MOTION) -> TensorDict:
    """``action`` held ``dt`` s from ``state``, filtered by ``rta`` every ``filter_dt`` s: TensorDict [N]
    of ``state`` after dt, ``action`` (the filtered commands' mean), ``delta_v`` [N, (M)] m/s (summed), ``rta``'s flags
    (at any sub-step), its other outputs (``h``, ``h_pair``) at the first, a 6-DOF deputy's ``sun_angle`` after dt.

    Translational: state [N, 6], action [N, 3], ``sun_angle`` None; 6-DOF: [N, 13], [N, 6], [N, 1] rad; a 6-DOF team:
    [N, M, 13], [N, M, 6], [N, 1]."""
    steps, record = substeps(dt, filter_dt), None
    for _ in range(steps):
        if sun_angle is None:
            out = rta(state, action)
            state = dynamics.step(state, out["action"], filter_dt, mean_motion)
        else:
            out = rta(state, action, sun_angle)
            state = attitude.step(state, out["action"], filter_dt, mean_motion)
            sun_angle = sun_angle + mean_motion * filter_dt
        out["delta_v"] = dynamics.delta_v(out["action"][..., :3], filter_dt)
        if record is None:
            record = out
        else:
            for key, value in out.items():
                if value.dtype == torch.bool:
                    record[key] = record[key] | value
                elif key in ("action", "delta_v"):
                    record[key] = record[key] + value
    record["action"] = record["action"] / steps
    record["state"] = state
    if sun_angle is not None:
        record["sun_angle"] = sun_angle
    return record
