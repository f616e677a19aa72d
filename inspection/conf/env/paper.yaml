# InspectionEnv keywords, paper defaults (docs/observations_and_reward.md).
reward: paper          # 0.1 per new point - 0.1 delta-v
illumination: true
crash_radius: 10.0     # m
max_distance: 1000.0   # m
max_steps: 1223        # ≈ 2 orbits
dt: 10.0               # s
