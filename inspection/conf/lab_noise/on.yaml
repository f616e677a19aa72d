# @package _global_
# lab_noise=on: LabNoise (inspection/lab/noise.py), the closed-loop lab's view of the state, for robust training
# and evaluation. It acts before the safety filter in the transforms list, and points the filter at the
# measured state (override rta.position_key / rta.velocity_key to filter on the true state instead).
lab_noise:
  enabled: true
  _target_: inspection.lab.noise.LabNoise
  position_scale: 65.0            # S_p of the emulated experiment (1-3: 65; 4: 300; 5: 65; 6: 100)
  time_scale: 10.0                # S_t (1-3: 10; 4: 20; 5: 15; 6: 20)
  tracking_position_std: 5.3e-3   # lab m per axis, the quadrotor model hovering in its gusts
  tracking_velocity_std: 9.1e-3   # lab m/s per axis
  # the motion capture's position_std, position_std_per_speed, latency_ticks: MocapParams' defaults
  # (inspection/lab/mocap.py); set one with +lab_noise.position_std=...
  rate_hz: 50.0
  observation_key: observation    # overwrite its first six entries (null: only write the measured keys)
  seed: null
rta:
  position_key: measured_position
  velocity_key: measured_velocity
