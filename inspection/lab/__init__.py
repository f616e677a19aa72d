"""Lab emulation of the inspection task (docs/lab.md): a quadrotor in an aviary follows the scaled deputy."""

from inspection.lab.frames import LAB_RATE_HZ, LabScale
from inspection.lab.lab_rta import LabRTA, LabRTAParams, lab_rta_filter, wall_barriers
from inspection.lab.mocap import MocapParams, MotionCapture
from inspection.lab.quadrotor import QuadrotorParams, QuadrotorState

__all__ = [
    "LAB_RATE_HZ", "LabScale", "LabRTA", "LabRTAParams", "lab_rta_filter", "wall_barriers",
    "MocapParams", "MotionCapture", "QuadrotorParams", "QuadrotorState",
]
