# The fast preset (conf/ppo/fast.yaml) at 2e6 steps, 10 seeds per variant like the paper: hours on 2 cores
# (two jobs at a time), Table 3 from 100 episodes per run in the paper's env.
name: fast
seeds: 10
observations: [none, all]
launcher: local2
train:
  ppo: fast
  env: paper
  total_steps: 2000000
  population: true    # the 10 seeds of a variant as one population: two jobs, not twenty (benchmarks/train_throughput.py)
  overrides: []
evaluate:
  episodes: 100
  max_steps: null
  export: true
lab:
  duration: 3000.0
report:
  bootstrap_reps: 10000   # resamples of the across-seed intervals
