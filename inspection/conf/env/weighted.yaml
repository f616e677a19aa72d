# InspectionEnv keywords, the weighted task (docs/tasks.md): points weighted by a priority direction p̂ drawn at
# reset, W the inspected weight, success at W >= 0.95; the reference's reward; crash radius and bound the paper's.
task: weighted
half_weighted: false   # true: the far hemisphere from p̂ weighs nothing
reward: weighted       # 1.0 ΔW - 0.001 per m/s, +1 on success, -1 on a crash
illumination: true
crash_radius: 10.0     # m (the reference's code: 15)
max_distance: ${inspection.const:MAX_DISTANCE}   # m, 1000 (the reference's: 800)
max_steps: ${inspection.const:EPISODE_STEPS}      # 1223 steps
dt: 10.0               # s
