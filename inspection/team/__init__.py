"""Teams of deputies (docs/teams.md): the team env over the single env's pure functions."""

from inspection.team.env import GROUP, MAX_DEPUTIES, TeamInspectionEnv, pair_distances, team_observation_size

__all__ = ["GROUP", "MAX_DEPUTIES", "TeamInspectionEnv", "pair_distances", "team_observation_size"]
