# No sensors (docs/observations_and_reward.md): 6 inputs — position/100, velocity/0.5.
variant: none
sun_angle_obs: wrapped   # unused by this variant
