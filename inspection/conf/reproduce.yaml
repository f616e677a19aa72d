# The whole paper by one command (docs/reproduce.md): train both observation variants over N seeds, evaluate into
# Table 3 in the paper's env, select and ship the four NNCs, run the paper's nine lab runs with them, write
# <root>/report.md with its figures.
#   python -m inspection.reproduce scale=smoke      # the whole chain at tiny budgets (minutes; for tests)
#   python -m inspection.reproduce scale=fast       # the fast preset, 10 seeds per variant
#   python -m inspection.reproduce scale=paper 'launcher_overrides=["hydra.launcher.partition=<p>"]'   # Table 2, Slurm
#   python -m inspection.reproduce scale=team_smoke|team_fast   # teams of deputies (scale.teams; docs/reproduce.md)
#   python -m inspection.reproduce scale=learn_smoke|learn_fast # the learning study (scale.ways; docs/reproduce.md)
# A second launch with the same scale goes on where the first stopped: finished trainings are skipped, a killed
# one resumes from its checkpoint, a stage whose inputs have not changed is not redone.
defaults:
  - reproduce_config   # the types and ranges of every key (inspection/schema.py)
  - scale: fast       # smoke | fast | paper | team_smoke | team_fast | learn_smoke | learn_fast
  - override hydra/job_logging: inspection   # our INFO lines, not third-party ones
  - _self_

root: outputs/reproduce/${scale.name}   # everything of the reproduction goes here (a relaunch goes on in it)
seeds: ${scale.seeds}                   # seeds 0..N-1 per observation variant
observations: ${scale.observations}   # the single deputy's variants ([]: none, a scale's teams only)
stages: [train, evaluate, lab, report]  # any subset, in this order
launcher: ${scale.launcher}             # the Hydra launcher of the training and lab sweeps: basic | local2 | slurm
launcher_overrides: []                  # given to both sweeps, e.g. ["hydra.launcher.partition=cpu"]
train_overrides: []                     # more overrides for every training job, e.g. ["device=cuda"]
install_policies: false                 # also ship the four NNCs into policies/ (the lab's defaults), replacing them
progress: auto        # a bar in a terminal (auto; not when CI is set) | true: a bar | false: log lines only
progress_every: 30    # seconds between progress lines when there is no bar (logs, pipes, clusters)

hydra:
  job:
    name: reproduce
    chdir: false
  run:
    dir: ${root}
  output_subdir: .hydra/${now:%Y-%m-%d_%H-%M-%S}
