"""The lab's constants as one typed object (``conf/lab/default.yaml``), for the emulator and training in the loop."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from inspection.lab import quadrotor
from inspection.lab.lab_rta import LabRTAParams
from inspection.lab.mocap import MocapParams

FEEDBACK = ("onboard", "measured")


@dataclass
class LabSetup:
    """The lab constants a run needs besides the experiment (``conf/lab/default.yaml``)."""

    origin: tuple[float, float, float] = (0.0, 0.0, 1.5)
    rate_hz: float = 50.0
    feedback: str = "onboard"
    lab_rta: LabRTAParams = field(default_factory=LabRTAParams)
    quadrotor: quadrotor.QuadrotorParams = field(default_factory=quadrotor.QuadrotorParams)
    mocap: MocapParams = field(default_factory=MocapParams)

    @classmethod
    def from_config(cls, cfg: Mapping) -> LabSetup:
        """From the ``lab`` config group's plain values; ``ValueError`` on a bad ``feedback``."""
        feedback = cfg.get("feedback", "onboard")
        if feedback not in FEEDBACK:
            raise ValueError(f"lab.feedback must be one of {list(FEEDBACK)}, got {feedback!r}")
        tup = lambda d: {k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in dict(d).items()}  # noqa: E731
        return cls(origin=tuple(cfg.get("origin", (0.0, 0.0, 1.5))), rate_hz=float(cfg.get("rate_hz", 50.0)),
                   feedback=feedback, lab_rta=LabRTAParams(**tup(cfg.get("lab_rta", {}))),
                   quadrotor=quadrotor.QuadrotorParams(**dict(cfg.get("quadrotor", {}))),
                   mocap=MocapParams(**dict(cfg.get("mocap", {}))))
