"""Teams of deputies (docs/teams.md): ``inspection.env.InspectionEnv(num_deputies=M)``'s networks, rollout, training,
evaluation and filter transform."""
