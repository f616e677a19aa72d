# @package _global_
# lab_noise=closed_loop: LabInTheLoop (inspection/lab/in_the_loop.py, docs/lab.md "Training in the loop"): the
# lab's closed loop flown under every env step (the quadrotor in its gusts, the motion capture and, with
# estimator on, the lab's Kalman estimator), for robust training and evaluation. The policy sees the
# controller's (smoothed) estimate; the safety filter reads the filter's estimate and its 1 sigma.
lab_noise:
  enabled: true
  _target_: inspection.lab.in_the_loop.LabInTheLoop
  position_scale: 65.0      # S_p of the emulated experiment (1-3: 65; 4: 300; 5: 65; 6: 100)
  time_scale: 10.0          # S_t (1-3: 10; 4: 20; 5: 15; 6: 20); env dt / (S_t / 50 Hz) ticks per step
  estimator: true           # false: the raw motion capture and its finite-difference velocity (the paper's loop)
  estimator_params: {}      # EstimatorParams keywords (jerk_factor, controller_jerk_scale, ...)
  lab: {}                   # lab constants (conf/lab/default.yaml: quadrotor, mocap, rate_hz, feedback)
  lab_rta: false            # the lab volume's box on the quadrotor (training ranges beyond the lab's volume)
  observation_key: observation
  seed: null
rta:
  position_key: measured_position
  velocity_key: measured_velocity
