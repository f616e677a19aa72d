# learn.learner=sac | td3 (inspection/sac.py, docs/training.md#ways-to-learn-with-the-filter): collection, budget and
# checkpoints stay the trainer's (ppo.num_envs envs, ppo.batch_size steps an iteration, train.total_steps).
lr: 3.0e-4              # Adam: actor, both critics and (sac) the entropy coefficient α
batch_size: 256         # transitions per gradient step, drawn uniformly from the buffer
buffer_size: 100000     # transitions kept (the oldest go first)
updates_per_step: 1.0   # gradient steps per env step collected
warmup_steps: 5000      # env steps of uniform random actions (projected under learn=layer) before the first update
tau: 0.005              # target networks: θ' ← τ θ + (1 − τ) θ' after each gradient step (td3: each actor step)
gamma: 0.99
# td3 (Fujimoto et al. 2018), as fractions of the action box:
exploration_noise: 0.1  # collection: a(s) + N(0, σ²), clipped to the box
policy_noise: 0.2       # target policy smoothing: a'(s') + clip(N(0, σ²), ±noise_clip) in the critics' target
noise_clip: 0.5
policy_delay: 2         # critic steps per actor step and soft update of the targets
