# Lab emulation (docs/lab.md): python -m inspection.lab +experiment=1 [loop=closed]
# The experiment is chosen with +experiment=<name> (not in the defaults list, so `+` appends it): 1..6, the paper's
# with one deputy, or a team's, M quadrotors in one aviary (docs/teams.md): collision_course, trained_team.
# All nine runs of the paper: python -m inspection.lab -m +experiment=1,2,3,4,5,6 loop=paper
defaults:
  - lab_config   # the types and ranges of every key (inspection/lab/schema.py)
  - lab: default
  - rta: "on"         # the filter of the experiments that run one (experiment.rta_settings): rta.discrete_dt=0.2 ...; off: none
  - override hydra/job_logging: inspection   # our INFO lines, not third-party ones
  - _self_

loop: open            # open | closed | paper (the paper's loops of the experiment, one subfolder each)
duration: null        # space s of each run (null: the experiment's: 3000, 15000 ticks at S_t = 10, for 1..6)
seed: 0               # motion-capture noise and gusts
save_every: 500       # ticks between atomic rewrites of recording.npz
figures: true
progress: auto        # a bar in a terminal (auto; not when CI is set) | true: a bar | false: log lines only
progress_every: 30    # seconds between progress lines when there is no bar (logs, pipes, clusters)
num_threads: 1        # torch CPU threads: one tick is tiny, more threads only add contention
# The closed loop's state (docs/lab.md "State estimation"): estimator.enabled=true feeds the controller and the
# filter a Kalman estimate of the motion capture instead of raw positions and differenced velocities;
# robust=true (with the estimator) widens the filter's margin by rta.robust_sigmas of the estimate's sigma
estimator:
  enabled: false
  jerk_density: null        # (m/s^3)^2 s; null: jerk_factor * 2 gust_std^2 / gust_time_constant
  jerk_factor: 4.0
  initial_velocity_std: 0.05
  initial_acceleration_std: 0.5
  controller_jerk_scale: 0.005  # the controller's smoother estimate: q times this (null: the filter's estimate)
  filter_reads: estimate    # estimate (the filter's, with its 1 sigma) | smoothed (the controller's: less chatter, no sigma)
robust: false

# The four selected NNCs (docs/training.md): a training run folder or a checkpoint file each, relative to the
# working directory or else to the package (policies/...: the NNCs shipped inside inspection/policies).
policies:
  baseline_none: policies/baseline_none.pt
  best_none: policies/best_none.pt
  baseline_all: policies/baseline_all.pt
  best_all: policies/best_all.pt
selected: null        # a selected.yaml (inspection.evaluate) whose entries override `policies`
policy_path: null     # this run's NNC, overriding both
trust: false          # true: accept an NNC whose stored composition names unregistered transforms (only files you trust)
# A team's numbers (JSON, stamped by inspection.results) and its figure (PNG + PDF) share this base: a bare name goes
# into the run's folder, a path (results=results/<name>) where it says, from the working directory; a run on the
# estimate ends in _estimator, with the margin in _robust (_robust_<s>sigma when rta.robust_sigmas is not 3)
results: lab_${experiment.id}_${loop}${inspection.lab.state_suffix:${estimator.enabled},${robust},${rta.robust_sigmas}}

# Folder names: <time>-<id>_<overrides>, unique per launch (inspection/runs.py)
hydra:
  job:
    name: lab         # the log is lab.log (not __main__.log)
    config:
      override_dirname:
        kv_sep: "-"
        item_sep: "_"
        exclude_keys: [progress, progress_every, num_threads]
  run:
    dir: outputs/lab/${now:%Y-%m-%d}/${inspection.join:${now:%H-%M-%S}-${inspection.run_id:},${hydra.job.override_dirname}}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}-${inspection.run_id:}_lab
    subdir: ${inspection.join:${hydra.job.num},${hydra.job.override_dirname}}
