# One deputy through the team code (docs/teams.md): the single-deputy task, a check of the team pieces. With one
# deputy MAPPO's critic would see the same observation twice, so the default is IPPO (PPO as inspection.train does it).

num_deputies: 1
policy: shared      # shared (one policy for every deputy) | per_deputy (one each)
algorithm: ippo     # mappo (each deputy's value from the whole team's observations) | ippo (from its own)
