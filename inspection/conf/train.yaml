# PPO training of one NNC (docs/training.md): python -m inspection.train +obs=all seed=3
# or of a team of deputies (docs/teams.md): python -m inspection.train +obs=all team=3
# The obs group is chosen with +obs=none | +obs=all (not in the defaults list, so `+` appends it).
defaults:
  - train_config      # the types and ranges of every key (inspection/schema.py: TrainConfig)
  - env: paper        # paper | act3
  - rta: "off"        # off | on (training with the safety filter in the loop); options: rta.discrete_dt=10 ...
  - lab_noise: "off"  # off | on (train on the state the lab's closed loop would measure) | closed_loop (in that loop)
  - ppo: paper        # paper (Table 2) | fast
  - team: none        # none: one deputy | 1 | 2 | 3 (conf/team/<M>.yaml; MAPPO or IPPO); options: team.num_deputies=4
                      # team.algorithm=ippo team.policy=per_deputy; batch sizes and budgets then count team steps
  - learn: env        # env (the filter in the env, PPO on the proposal) | replace | layer | lagrangian (conf/learn)
  - sac: default      # learn.learner=sac | td3's settings (conf/sac; the learner is ppo by default)
  - override hydra/launcher: basic   # basic | joblib | submitit_slurm | slurm (conf/hydra/launcher/slurm.yaml)
  - override hydra/job_logging: inspection   # our INFO lines, not third-party ones
  - _self_

# The env's transforms by slot, in the order they act (inspection/factory.py): each a _target_ node, left out
# when its enabled is false; the observation normalization always comes last. Stored in every checkpoint and
# replayed by evaluate. Add one: '+transforms.mine={_target_: my.module.MyTransform, option: 1}'
transforms:
  lab_noise: ${lab_noise}
  rta: ${rta}

seed: 0               # integer >= 0: network init, env starts, action noise
device: auto          # auto (cuda when available, else cpu) | cpu | cuda | cuda:N
num_threads: 1        # torch CPU threads (one per job when sweeping on few cores)
progress: auto        # a bar in a terminal (auto; not when CI is set) | true: a bar | false: log lines only
progress_every: 30    # seconds between progress lines when there is no bar (logs, pipes, clusters)

train:
  total_steps: ${ppo.total_steps}   # env steps; rounded up to whole batches
  checkpoint_every: 50              # iterations between checkpoints (and one at the end)
  keep_checkpoints: false           # also keep checkpoints/step_<N>.pt beside last.pt
  eval_episodes: 20                 # deterministic episodes at the end (0: skip)
  eval_seed: 12345                  # env seed of that evaluation (the same for every run)
  resume: null                      # a run folder to continue from its last checkpoint; auto: this job's own
                                    # folder when it holds one (fixed sweep folders: finished jobs are skipped)
  stop_after_iterations: null       # stop (as if killed) after this many iterations in this process
  # Populations (inspection/population.py, docs/training.md): K members in one process, each a run folder of its own
  population: 1                     # K: seeds seed..seed+K-1, or with population_key the grid's K values at seed
  population_key: null              # ppo.lr | ppo.clip_epsilon | ppo.entropy_coeff | ppo.kl_coeff | ppo.kl_target |
                                    # ppo.max_grad_norm | ppo.init_log_std: the key the members differ in
  population_values: []             # the grid: 'train.population_values=[1e-4,2e-4,4e-4]' (one per member)
  member_dir: null                  # null: <job>/seed-<s> (or <key>-<value>); else a path with {obs} {seed} {value} {name}

# Folder names paste into run= and train.resume= unquoted: <time>-<id>_<overrides> (inspection/runs.py)
hydra:
  run:  # a new run gets a new folder; train.resume goes on in the run's own folder, recording itself in .hydra/resume-*
    dir: ${inspection.resume_dir:${train.resume},outputs/train/${now:%Y-%m-%d}/${inspection.join:${now:%H-%M-%S}-${inspection.run_id:},${hydra.job.override_dirname}}}
  output_subdir: null  # inspection.train.launch records the launch itself, once it holds the run folder
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}-${inspection.run_id:}_train
    subdir: ${inspection.join:${hydra.job.num},${hydra.job.override_dirname}}
  job:
    config:
      override_dirname:
        kv_sep: "-"
        item_sep: "_"
        # folder names (and so TensorBoard's run names) keep what tells runs apart: obs, seed, presets, env, rta...;
        # the budget and bookkeeping overrides stay in .hydra/overrides.yaml
        exclude_keys: [train.resume, progress, progress_every, num_threads, device, train.total_steps, train.eval_episodes,
                       train.eval_seed, train.checkpoint_every, train.keep_checkpoints, train.stop_after_iterations,
                       train.member_dir, train.population_values]
