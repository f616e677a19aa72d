# Evaluate every trained NNC under `run` (a run folder or a sweep folder):
#   python -m inspection.evaluate run=outputs/multirun/<date>/<time>
defaults:
  - evaluate_config   # the types and ranges of every key (inspection/schema.py)
  - env: paper        # every run is evaluated in this env (crash 10 m, bounds 1000 m): Table 3 on one footing
  - rta: "on"         # the filter of the RTA-on evaluation: rta.discrete_dt=10.0 ... (rta=off: only RTA off)
  - lab_noise: "off"  # on: on the state the lab would measure; closed_loop: in that loop (off: none; each run's own with in_training_env=true)
  - override hydra/job_logging: inspection   # our INFO lines, not third-party ones
  - _self_

run: ???             # required: a folder holding checkpoints/last.pt, or a folder above several
episodes: 100        # deterministic episodes per run and RTA setting
seed: ${inspection.const:EVALUATION_SEED}   # env seed of the evaluation starts (2024): the same episodes for every run
# the filter settings evaluated (docs/filter.md "Filter settings"): off | on (the rta group's filter, a team's in
# rta.mode) | decentralized | centralized (on, in that team mode; one deputy's filter has no mode: both are its on)
rta_settings: ["off", "decentralized", "centralized"]
require_obs: null    # null: each run's own variant; none | all: refuse a run trained with another
in_training_env: false   # true: each run in its own training env instead of the env group's
max_steps: null      # shorter episodes (null: the env's own, 1223)
record: 1            # episodes recorded for the figures
figures: true
export: true         # policy.pt2 (torch.export) and policy.onnx (dynamo exporter), the normalization folded in
progress: auto        # a bar in a terminal (auto; not when CI is set) | true: a bar | false: log lines only
progress_every: 30    # seconds between progress lines when there is no bar (logs, pipes, clusters)
ship: null           # a folder (e.g. policies) to write the selected NNCs into, slim, for the lab
ship_overwrite: false  # replace shipped files that git tracks there (policies/ holds the lab's defaults)
folder: evaluation   # results into <run>/<folder>/ and <run root>/<folder>/ (e.g. evaluation-closed_loop beside the standard one)
num_threads: 2
select_unfinished: false  # true: the selection may pick runs that did not finish training (marked "(unfinished)" in the tables)
trust: false         # true: replay whatever the checkpoints' stored compositions name (only files you trust; default: registered transforms only)

# Folder names: <time>-<id>_<overrides>, unique per launch (inspection/runs.py); the results go to <run>/evaluation/
hydra:
  job:
    config:
      override_dirname:
        kv_sep: "-"
        item_sep: "_"
        exclude_keys: [run, progress, progress_every, num_threads, ship, ship_overwrite]
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d}/${inspection.join:${now:%H-%M-%S}-${inspection.run_id:},${hydra.job.override_dirname}}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}-${inspection.run_id:}_evaluate
    subdir: ${inspection.join:${hydra.job.num},${hydra.job.override_dirname}}
