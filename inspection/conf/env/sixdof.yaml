# InspectionEnv keywords, the sixdof task (docs/tasks.md): the weighted task's points and W, a deputy with an attitude
# (q, ω), body thrust and torque (action [6]), a 60° camera that must see a point to inspect it; the reference's reward.
# One deputy (no team yet).
task: sixdof
half_weighted: false   # true: the far hemisphere from p̂ weighs nothing
reward: sixdof         # ΔW - 0.005 per m/s, +0.001 a step to 3000 s, facing 0.0005, +1 success, -1 crash / out of bounds
illumination: true
crash_radius: 10.0     # m (the reference's code: 15)
max_distance: ${inspection.const:MAX_DISTANCE}   # m, 1000 (the reference's: 800)
max_steps: ${inspection.const:EPISODE_STEPS}      # 1223 steps
dt: 10.0               # s
