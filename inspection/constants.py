"""Numbers that the code and the configs share, one definition each; a config reads one as ``${inspection.const:NAME}``.

Why in code: docs/composition.md#read-through-hydra-one-definition-per-number."""

from __future__ import annotations

from collections.abc import Sequence

EPISODE_STEPS = 1223  # steps of 10 s in the paper's episode (≈ 2 orbits)
MAX_DISTANCE = 1000.0  # r_max, m: the paper env's bound (an episode ends beyond it) and its filter's keep-in radius
EVALUATION_SEED = 2024  # env seed of the evaluations' episodes: the same starts for every run evaluated
GROUP = "deputies"  # torchrl's agent group of a team env: its per-deputy keys live under it
PAST_END = "past_end"  # [B, 1] bool on a step's input, set by a rollout: that sub-env's episode is over, its step unread
MAX_DEPUTIES = 8  # the largest team (conf/team: team.num_deputies)
TEAM_POLICIES = ("shared", "per_deputy")  # one policy for every deputy | one each
TEAM_ALGORITHMS = {"mappo": "centralized", "ippo": "per_deputy"}  # the algorithm -> its critic's kind
# how training learns with the safety filter (conf/learn, docs/training.md): env (the filter in the env, PPO on the
# proposal) | replace (PPO on the executed action) | layer (the filter inside the actor) | lagrangian (no filter: PPO-Lagrangian)
LEARN_WAYS = ("env", "replace", "layer", "lagrangian")
OFF_POLICY_LEARNERS = ("sac", "td3")  # learn.learner beside ppo (inspection.sac): one deputy, box·tanh(loc) policies
# the learning study's ways (scale.ways): PPO's, then <learner>_<way> for an off-policy learner with learn=env | layer
STUDY_WAYS = LEARN_WAYS + tuple(f"{learner}_{way}" for learner in OFF_POLICY_LEARNERS for way in ("env", "layer"))
PENALTY_KINDS = ("norm", "count")  # replace's intervention penalty: -c ||u_safe - u_des|| | -c per intervention

# what ``${inspection.const:NAME}`` may read: names, not code
CONSTANTS = {"EPISODE_STEPS": EPISODE_STEPS, "MAX_DISTANCE": MAX_DISTANCE, "EVALUATION_SEED": EVALUATION_SEED}


def check_choice(name: str, value, allowed: Sequence) -> None:
    """``ValueError`` naming ``name`` and ``allowed`` unless ``value`` is in ``allowed``."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


def constant(name: str) -> int | float:
    """The value of ``name``, a key of :data:`CONSTANTS`, else ``ValueError``."""
    if name not in CONSTANTS:
        raise ValueError(f"inspection.const must name one of {list(CONSTANTS)}, got {name!r}")
    return CONSTANTS[name]


# the old spellings of the filter's settings (docs/filter.md "Filter settings"): an entry point refuses each in one
# line naming its new one
RENAMED = {"rta_modes": "rta_settings", "filters": "rta_settings", "robust_sigmas": "rta.robust_sigmas",
           "discrete_dt": "rta.discrete_dt", "lab.lab_rta.intervention_tolerance": "lab.lab_rta.intervention_tol",
           "compare_without_rta": "experiment.rta_settings", "experiment.rta": "experiment.rta_settings"}
# where the old value does not carry over
_EXAMPLES = {"compare_without_rta": "[on,off] (the filter, then without it) or [on]", "experiment.rta": "[on] or [off]"}


def renamed(overrides: list[str]) -> str | None:
    """The line refusing the first of ``overrides`` (``key=value``) that uses an old spelling, else None."""
    for override in overrides:
        key, equals, value = override.partition("=")
        key = key.lstrip("+~")
        if equals and key in RENAMED:
            return f"error: {key} is spelled {RENAMED[key]} now: {RENAMED[key]}={_EXAMPLES.get(key, value)}"
    return None
