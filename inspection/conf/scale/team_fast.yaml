# The team study (docs/teams.md): M = 1, 2, 3 with three seeds each, the fast preset at a tenth of fast's budget
# (300k team steps a run: about half an hour a team size on 2 cores, two jobs at a time); 100 evaluation episodes
# per run and filter setting. Everything else is fast's; add the single deputy's runs with scale.observations=[none,all].
defaults:
  - fast
  - _self_

name: team_fast
seeds: 3
observations: []
train:
  total_steps: 300000   # team steps
teams:
  sizes: [1, 2, 3]
  obs: all
  # rta_settings: [off, decentralized, centralized]   the team filter off and in each mode (docs/filter.md)
