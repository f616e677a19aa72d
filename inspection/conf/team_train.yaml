# MAPPO / IPPO training of a team of deputies (docs/teams.md): python -m inspection.team.train +obs=all team=3 seed=0
# The obs group is chosen with +obs=none | +obs=all (not in the defaults list, so `+` appends it).
defaults:
  - team_train_config # the types and ranges of every key (inspection/team/schema.py: TeamTrainConfig)
  - env: paper        # paper | act3 (the team env's reward and bounds)
  - rta: "off"        # off | on (training under the team filter, docs/teams.md "Training with the filter"): rta.mode=centralized rta.discrete_dt=10 ...
  - ppo: paper        # paper (Table 2) | fast; batch sizes and budgets count team steps
  - team: "3"         # 1 | 2 | 3 (conf/team/<M>.yaml); options: team.num_deputies=4 team.algorithm=ippo team.policy=per_deputy
  - override hydra/launcher: basic   # basic | joblib | submitit_slurm | slurm (conf/hydra/launcher/slurm.yaml)
  - override hydra/job_logging: inspection   # our INFO lines, not third-party ones
  - _self_

seed: 0               # integer >= 0: network init, team starts, action noise
device: auto          # auto (cuda when available, else cpu) | cpu | cuda | cuda:N
num_threads: 1        # torch CPU threads (one per job when sweeping on few cores)
progress: auto        # a bar in a terminal (auto; not when CI is set) | true: a bar | false: log lines only
progress_every: 30    # seconds between progress lines when there is no bar (logs, pipes, clusters)

train:
  total_steps: ${ppo.total_steps}   # team steps; rounded up to whole batches
  checkpoint_every: 50              # iterations between checkpoints (and one at the end)
  keep_checkpoints: false           # also keep checkpoints/step_<N>.pt beside last.pt
  eval_episodes: 20                 # deterministic team episodes at the end (0: skip)
  eval_seed: 12345                  # env seed of that evaluation (the same for every run)
  resume: null                      # a run folder to continue from its last checkpoint; auto: this job's own folder
  stop_after_iterations: null       # stop (as if killed) after this many iterations in this process

# Folder names paste into train.resume= unquoted: <time>-<id>_<overrides> (inspection/runs.py)
hydra:
  run:
    dir: ${inspection.resume_dir:${train.resume},outputs/team_train/${now:%Y-%m-%d}/${inspection.join:${now:%H-%M-%S}-${inspection.run_id:},${hydra.job.override_dirname}}}
  output_subdir: null  # inspection.train.launch records the launch itself, once it holds the run folder
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}-${inspection.run_id:}_team_train
    subdir: ${inspection.join:${hydra.job.num},${hydra.job.override_dirname}}
  job:
    config:
      override_dirname:
        kv_sep: "-"
        item_sep: "_"
        exclude_keys: [train.resume, progress, progress_every, num_threads, device, train.total_steps, train.eval_episodes,
                       train.eval_seed, train.checkpoint_every, train.keep_checkpoints, train.stop_after_iterations]
