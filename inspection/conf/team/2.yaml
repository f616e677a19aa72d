# A team of 2 deputies (docs/teams.md): MAPPO with one policy shared by the deputies.

num_deputies: 2
policy: shared      # shared (one policy for every deputy) | per_deputy (one each, the reference's setup)
algorithm: mappo    # mappo (each deputy's value from the whole team's observations) | ippo (from its own)
