# Evaluate every trained team under `run` (a team run folder or a folder above several), docs/teams.md:
#   python -m inspection.team.evaluate run=outputs/multirun/<date>/<time>_train
run: ???             # required: a folder holding a team checkpoint (checkpoints/last.pt), or a folder above several
episodes: 100        # deterministic team episodes per run and filter setting
seed: ${inspection.const:EVALUATION_SEED}   # env seed of the evaluation starts (2024): the same episodes for every run of a team size
rta_settings: ["off", "decentralized", "centralized"]   # off | on (rta.mode) | decentralized (the reference's) | centralized
in_training_env: false   # true: each run in its own training env instead of the paper's (crash 10 m, bounds 1000 m)
max_steps: null      # shorter episodes (null: the env's own, 1223)
figures: true        # trajectories_<setting>.png|pdf per run
progress: auto       # a bar in a terminal (auto; not when CI is set) | true: a bar | false: log lines only
progress_every: 30   # seconds between progress lines when there is no bar (logs, pipes, clusters)
num_threads: 2

defaults:
  - team_evaluate_config   # the types and ranges of every key (inspection/team/schema.py)
  - rta: "on"         # the filter's options: rta.discrete_dt=10 (discrete rows over the 10 s step) ... (rta=off: only off)
  - override hydra/job_logging: inspection   # our INFO lines, not third-party ones
  - _self_

# The results go into <run>/team_evaluation/; this folder only holds the launch's log
hydra:
  job:
    config:
      override_dirname:
        kv_sep: "-"
        item_sep: "_"
        exclude_keys: [run, progress, progress_every, num_threads]
  run:
    dir: outputs/team_evaluate/${now:%Y-%m-%d}/${inspection.join:${now:%H-%M-%S}-${inspection.run_id:},${hydra.job.override_dirname}}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}-${inspection.run_id:}_team_evaluate
    subdir: ${inspection.join:${hydra.job.num},${hydra.job.override_dirname}}
