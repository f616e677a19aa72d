# PPO-Lagrangian (OmniSafe's PPOLag) on the env's costs, with no filter in training (rta=off):
# docs/training.md#the-lagrangian-way
way: lagrangian
cost_limit: 1.0         # the mean episode cost J_c allowed (the rows' violations summed over an episode)
multiplier_lr: 0.035    # Adam's step size on λ (OmniSafe's lambda_lr)
multiplier_init: 0.001  # λ at the start (OmniSafe's lagrangian_multiplier_init)
