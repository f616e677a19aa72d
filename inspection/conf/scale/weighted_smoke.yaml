# Smoke's chain for the weighted task (docs/tasks.md): obs all, W in Table 3, RTA off and on; no lab (it flies
# the paper task's NNCs). python -m inspection.reproduce scale=weighted_smoke
defaults:
  - smoke
  - _self_

name: weighted_smoke
observations: [all]
train:
  env: weighted
