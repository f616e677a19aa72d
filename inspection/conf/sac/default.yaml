# learn.learner=sac (inspection/sac.py, docs/training.md#ways-to-learn-with-the-filter): collection, budget and
# checkpoints stay the trainer's (ppo.num_envs envs, ppo.batch_size steps an iteration, train.total_steps).
lr: 3.0e-4              # Adam: actor, both critics and the entropy coefficient α
batch_size: 256         # transitions per gradient step, drawn uniformly from the buffer
buffer_size: 100000     # transitions kept (the oldest go first)
updates_per_step: 1.0   # gradient steps per env step collected
warmup_steps: 5000      # env steps of uniform random actions (projected under learn=layer) before the first update
tau: 0.005              # target critics: θ' ← τ θ + (1 − τ) θ' after each gradient step
gamma: 0.99
