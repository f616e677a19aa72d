# InspectionEnv keywords, the reference's option (docs/observations_and_reward.md): adaptive delta-v penalty, +1/-1 success/crash.
reward: act3
illumination: true
crash_radius: 15.0     # m
max_distance: 800.0    # m
max_steps: ${inspection.const:EPISODE_STEPS}   # 1223 (inspection/constants.py)
dt: 10.0               # s
