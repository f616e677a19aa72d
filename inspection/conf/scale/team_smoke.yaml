# The team study at tiny budgets (tests; about a minute on 2 cores): teams of 1 and 2 deputies, no single deputy.
# Everything else is smoke's (a team is a setting of the single deputy's training): add the single deputy's runs
# with scale.observations=[none,all].
defaults:
  - smoke
  - _self_

name: team_smoke
observations: []
train:
  total_steps: 2048   # team steps
evaluate:
  max_steps: 60
teams:
  sizes: [1, 2]
  obs: none
  # rta_settings: [off, decentralized, centralized]   the team filter off and in each mode (docs/filter.md)
