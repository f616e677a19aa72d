"""Run time assurance: the CBFs, the exact QP, the single and team filters (docs/filter.md, docs/teams.md).

``SafetyFilter`` is imported lazily: the filter needs only torch and tensordict."""

from inspection.rta.cbf import A_MAX, CBF_NAMES, CBFParams, barrier_values, barrier_values_and_gradients
from inspection.rta.filter import InspectionRTA
from inspection.rta.least_violation import solve_min_violation
from inspection.rta.qp import solve_qp_exact
from inspection.rta.team import TeamRTA

__all__ = ["A_MAX", "CBF_NAMES", "CBFParams", "InspectionRTA", "SafetyFilter", "TeamRTA", "barrier_values",
           "barrier_values_and_gradients", "solve_min_violation", "solve_qp_exact"]


def __getattr__(name):
    if name == "SafetyFilter":
        from inspection.rta.transform import SafetyFilter

        return SafetyFilter
    raise AttributeError(f"module 'inspection.rta' has no attribute {name!r}")
