# lab_noise=off (default): the policy and the filter see the simulated state.
_target_: inspection.lab.noise.LabNoise
enabled: false
