# The learning study (docs/reproduce.md#the-learning-study): obs none and all × the ways to learn with the filter
# (PPO's four, SAC's and TD3's two) × 5 seeds, 5e5 steps each (80 separate jobs, two at a time: hours on 2 cores),
# each evaluated with the filter off and on in 100 of the paper's episodes.
name: learn_fast
seeds: 5
observations: [none, all]
launcher: local2
ways: [env, replace, layer, lagrangian, sac_env, sac_layer, td3_env, td3_layer]
filter_dt: 0.5      # the filter inside the hold, in training and at test (docs/filter.md)
train:
  ppo: fast
  env: paper
  total_steps: 500000
  overrides: []
evaluate:
  episodes: 100
  max_steps: null
  export: false
lab:
  duration: 3000.0    # unused: the study has no lab stage
report:
  bootstrap_reps: 10000   # resamples of the across-seed intervals
