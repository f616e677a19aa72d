# The paper's Table 2 with RLlib PPO semantics (docs/training.md). Typed by inspection.schema.PPOSchema (through conf/train.yaml's train_config).

total_steps: 5000000
num_envs: 10              # parallel envs in the batched InspectionEnv (RLlib's rollout workers × envs)
batch_size: 1500          # env steps per iteration (train batch)
minibatch_size: 1500      # SGD minibatch
epochs: 30                # SGD passes over each batch
lr: 5.0e-5                # Adam
gamma: 0.99
gae_lambda: 0.928544
clip_epsilon: 0.3
critic_coeff: 1.0
entropy_coeff: 0.0
value_clip: 10.0          # see value_clip_style
value_clip_style: rllib   # rllib: squared value error clamped at value_clip | ppo2: ClipPPOLoss clip_value
kl_coeff: 0.2             # initial adaptive KL coefficient
kl_target: 0.01           # ×1.5 when KL > 2·target, ×0.5 when KL < target/2, once per iteration
normalize_advantage: true # RLlib standardizes advantages over the train batch
max_grad_norm: null       # RLlib grad_clip (none)
init_log_std: 0.0         # initial log-std output bias (RLlib: 0, i.e. std 1 N)
