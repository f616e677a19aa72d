# InspectionEnv keywords, paper defaults (docs/observations_and_reward.md).
reward: paper          # 0.1 per new point - 0.1 delta-v
illumination: true
crash_radius: 10.0     # m
max_distance: ${inspection.const:MAX_DISTANCE}   # m, 1000 (inspection/constants.py: the one definition)
max_steps: ${inspection.const:EPISODE_STEPS}      # 1223 steps, ≈ 2 orbits
dt: 10.0               # s
