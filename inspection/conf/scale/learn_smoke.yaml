# The learning study at tiny budgets (docs/reproduce.md#the-learning-study): every way to learn with the filter,
# trained, evaluated with the filter off and on, reported; nothing is trained to quality (for tests).
name: learn_smoke
seeds: 4
observations: [none]
launcher: basic
ways: [env, replace, layer, lagrangian, sac_layer, td3_env]
filter_dt: 0.5      # the filter inside the hold, in training and at test (docs/filter.md)
train:
  ppo: fast
  env: paper
  total_steps: 1024
  overrides: [ppo.num_envs=16, ppo.batch_size=512, ppo.minibatch_size=512, ppo.epochs=1, train.eval_episodes=0,
              env.max_steps=32,   # short training episodes, so that some end and the learning curves have points
              sac.warmup_steps=256, sac.updates_per_step=0.05]   # the off-policy ways: a few gradient steps
evaluate:
  episodes: 3
  max_steps: 60
  export: false
lab:
  duration: 40.0       # unused: the study has no lab stage
report:
  bootstrap_reps: 200
