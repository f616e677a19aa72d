# Less wall time on a few CPU cores: 64 parallel envs, 5.5× bigger batches cut into 4 minibatches, 8
# epochs instead of 30, a 4× larger lr with gradient-norm clipping, and a small initial exploration
# noise. The networks, γ, GAE λ, clip, adaptive KL penalty and value clip are the paper preset's.
#
# Why the noise: with std 1 N (the paper's start) every step costs ≈ 1.7 m/s of ΔV, so the early optimum
# is to end the episode at once (fly out of bounds at full thrust), a habit that takes millions of steps
# to unlearn; with std 0.1 N staying and inspecting pays from the start.
defaults:
  - paper
  - _self_

total_steps: 3000000
num_envs: 64
batch_size: 8192          # 128 steps per env and iteration
minibatch_size: 2048
epochs: 8
lr: 2.0e-4
max_grad_norm: 0.5
init_log_std: -2.3        # std 0.1 N at the start
