"""Numbers that the code and the configs share, one definition each.

The code imports them; a config reads one as ``${inspection.const:NAME}`` (the resolver that
:func:`inspection.runs.register_resolvers` registers), so ``conf/env/paper.yaml``'s episode length is the env's
default and the Gymnasium registration's ``max_episode_steps``. They live in code, not in a config, because code
needs them where no config is composed: the env's keyword defaults, ``import inspection`` (the registration).
"""

from __future__ import annotations

EPISODE_STEPS = 1223  # steps of 10 s in the paper's episode (≈ 2 orbits)
MAX_DISTANCE = 1000.0  # r_max, m: the paper env's bound (an episode ends beyond it) and its filter's keep-in radius
EVALUATION_SEED = 2024  # env seed of the evaluations' episodes: the same starts for every run evaluated
MAX_DEPUTIES = 8  # the largest team (conf/team: team.num_deputies)
TEAM_POLICIES = ("shared", "per_deputy")  # one policy for every deputy | one each
TEAM_ALGORITHMS = {"mappo": "centralized", "ippo": "per_deputy"}  # the algorithm -> its critic's kind

# what ``${inspection.const:NAME}`` may read: names, not code
CONSTANTS = {"EPISODE_STEPS": EPISODE_STEPS, "MAX_DISTANCE": MAX_DISTANCE, "EVALUATION_SEED": EVALUATION_SEED}


def constant(name: str) -> int | float:
    """The value of ``name``, one of :data:`CONSTANTS` (``ValueError`` naming the allowed ones otherwise)."""
    if name not in CONSTANTS:
        raise ValueError(f"inspection.const must name one of {list(CONSTANTS)}, got {name!r}")
    return CONSTANTS[name]
