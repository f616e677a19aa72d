# The team in the lab (docs/teams.md "The team in the lab"): python -m inspection.lab.team +team_experiment=collision_course
# The course is chosen with +team_experiment=<name> (conf/team_experiment/<name>.yaml; not in the defaults, so `+`).
defaults:
  - lab_team_config   # the types and ranges of every key (inspection/lab/schema.py)
  - lab: default
  - rta: "on"         # the team filter's options (rta.discrete_dt, rta.robust_sigmas, ...); off: only rta_settings' off
  - override hydra/job_logging: inspection   # our INFO lines, not third-party ones
  - _self_

rta_settings: ["off", decentralized, centralized]   # the team filter of each run: off | on (rta.mode) | decentralized | centralized
loop: open            # open: the LQRs and the team filter read the simulated state | closed: the measured one
duration: null        # space s of each run (null: the course's)
seed: 0               # motion-capture noise and gusts (the same stream for every run)
# The closed loop's state (docs/teams.md "The team in the lab"): estimator.enabled=true feeds each deputy's
# controller and the team filter a Kalman estimate of its motion capture (the single lab's, conf/lab.yaml);
# robust=true (with the estimator) widens the team filter's margins by rta.robust_sigmas sigma of each deputy's estimate
estimator:
  enabled: false
  jerk_density: null        # (m/s^3)^2 s; null: jerk_factor * 2 gust_std^2 / gust_time_constant
  jerk_factor: 4.0
  initial_velocity_std: 0.05
  initial_acceleration_std: 0.5
  controller_jerk_scale: 0.005  # the controller's smoother estimate: q times this (null: the filter's estimate)
  filter_reads: estimate    # estimate (the filter's, with its 1 sigma) | smoothed (the controller's, no sigma)
robust: false
num_threads: 1        # torch CPU threads: one tick is tiny, more threads only add contention
progress: auto        # a bar in a terminal (auto; not when CI is set) | true: a bar | false: log lines only
progress_every: 30    # seconds between progress lines when there is no bar (logs, pipes, clusters)
# the numbers (JSON, stamped by inspection.results) and the figure (PNG + PDF) share this base: a bare name goes
# into the run's folder (outputs/lab_team/...), a path (results=results/<name>) where it says, from the working
# directory; a run on the estimate ends in _estimator, with the margin in _robust (_robust_<s>sigma when
# rta.robust_sigmas is not 3)
results: lab_${team_experiment.name}_${loop}${inspection.lab.state_suffix:${estimator.enabled},${robust},${rta.robust_sigmas}}
figures: true

hydra:
  job:
    name: lab_team
    config:
      override_dirname:
        kv_sep: "-"
        item_sep: "_"
        exclude_keys: [num_threads]
  run:
    dir: outputs/lab_team/${now:%Y-%m-%d}/${inspection.join:${now:%H-%M-%S}-${inspection.run_id:},${hydra.job.override_dirname}}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}-${inspection.run_id:}_lab_team
    subdir: ${inspection.join:${hydra.job.num},${hydra.job.override_dirname}}
