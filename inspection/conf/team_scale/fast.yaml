# M = 1, 2, 3 with three seeds each, the fast preset at a tenth of its budget (300k team steps a run: on 2 cores
# two jobs at a time, about half an hour a team size); 100 evaluation episodes per run and filter setting.
name: fast
team_sizes: [1, 2, 3]
seeds: 3
obs: all
ppo: fast
total_steps: 300000
launcher: local2
train_overrides: []
episodes: 100
max_steps: null
