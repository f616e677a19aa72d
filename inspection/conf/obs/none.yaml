# No sensors (docs/observations_and_reward.md): 6 inputs — position/100, velocity/0.5.
variant: ${inspection.variant:${env.task},none}   # none; the weighted task's weighted_none (+ p̂, W), sixdof's sixdof_none (docs/tasks.md)
sun_angle_obs: wrapped   # unused by this variant
