# The team study by one command (docs/teams.md): train teams of several sizes over seeds, evaluate them with the
# team filter off and on, write <root>/report.md.
#   python -m inspection.team.reproduce team_scale=smoke    # every stage at tiny budgets (tests)
#   python -m inspection.team.reproduce team_scale=fast     # M = 1, 2, 3, three seeds each
# A second launch goes on: finished trainings are skipped, a killed one is trained again.
defaults:
  - team_reproduce_config   # the types and ranges of every key (inspection/team/schema.py)
  - team_scale: fast   # smoke | fast
  - override hydra/job_logging: inspection   # our INFO lines, not third-party ones
  - _self_

root: outputs/team_reproduce/${team_scale.name}
stages: [train, evaluate, report]   # any subset, in this order
rta_settings: ["off", "decentralized", "centralized"]   # off | on | decentralized | centralized (docs/filter.md)
seed: ${inspection.const:EVALUATION_SEED}   # env seed of the evaluation starts (2024)
progress: auto        # a bar in a terminal (auto; not when CI is set) | true: a bar | false: log lines only
progress_every: 30    # seconds between progress lines when there is no bar (logs, pipes, clusters)

hydra:
  job:
    name: team_reproduce
    chdir: false
  run:
    dir: ${root}
  output_subdir: .hydra/${now:%Y-%m-%d_%H-%M-%S}
