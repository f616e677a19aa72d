# All sensors (docs/observations_and_reward.md): 11 inputs — position/100, velocity/0.5, n_p/100, θ_Sun, unit vector to the
# nearest uninspected cluster.
variant: ${inspection.variant:${env.task},all}   # all; the weighted task's weighted_all (+ p̂, W), sixdof's sixdof_all (docs/tasks.md)
sun_angle_obs: wrapped   # wrapped (to [-π, π), /π; default) | unwrapped (raw radians, the reference)
