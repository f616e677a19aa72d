# Smoke's chain for the six-degree-of-freedom task (docs/tasks.md): obs all, W in Table 3, the RTA on only once
# the task has a filter (inspection.evaluate.filter_refused); no lab. python -m inspection.reproduce scale=sixdof_smoke
defaults:
  - smoke
  - _self_

name: sixdof_smoke
observations: [all]
train:
  env: sixdof
