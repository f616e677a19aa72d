# The whole chain at tiny budgets: every stage runs, nothing is trained to quality (a few minutes on 2 cores).
name: smoke
seeds: 2
observations: [none, all]
launcher: basic
train:
  ppo: fast
  env: paper
  total_steps: 4096
  population: true    # the seeds of a variant as one population (inspection/population.py)
  overrides: [ppo.num_envs=16, ppo.batch_size=2048, ppo.minibatch_size=1024, ppo.epochs=1, train.eval_episodes=0,
              env.max_steps=100]   # short training episodes, so that some end and the learning curves have points
evaluate:
  episodes: 3
  max_steps: 150       # short episodes (the paper's are 1223 steps)
  export: false
lab:
  duration: 40.0       # space s per run (200 ticks)
report:
  bootstrap_reps: 1000   # resamples of the across-seed intervals
