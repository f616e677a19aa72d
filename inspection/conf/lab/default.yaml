# Lab emulation constants (docs/lab.md). The paper does not publish these: they are our assumptions,
# documented in inspection/lab/{frames,quadrotor,lab_rta,mocap}.py. Lab units: m, s.
rate_hz: 50.0                  # lab loop; one tick advances space time by S_t / rate_hz
origin: [0.0, 0.0, 1.5]        # lab position of the chief (Hill x, y, z -> lab x, y, z up), m
feedback: onboard              # state the quadrotor's position loop and lab RTA use: onboard (exact estimate) | measured (motion capture)

lab_rta:                       # aviary keep-in and acceleration limits as CBFs on the double integrator
  lower: [-1.0, -1.0, 0.0]     # walls and floor, m (paper: walls ~0.8-1 m from the origin along x, y)
  upper: [1.0, 1.0, 3.0]       # walls and ceiling, m
  margin: 0.15                 # m, vehicle radius plus clearance
  max_acceleration: [2.0, 2.0, 2.0]   # m/s^2 per axis
  braking_acceleration: 1.0    # m/s^2, the CBF's a_b (<= max_acceleration)
  alpha: 5.0                   # 1/s, linear class-K gain
  intervention_tolerance: 1.0e-3      # m/s^2

quadrotor:                     # PD + feedforward position loop, tilt/thrust limits, lag, drag, OU gusts
  natural_frequency: 5.0       # rad/s
  damping: 1.0
  attitude_time_constant: 0.05 # s
  max_tilt: 0.5235987755982988 # rad (30 deg)
  max_vertical_acceleration: 5.0      # m/s^2
  drag: 0.2                    # 1/s
  gust_std: 0.15               # m/s^2 per axis, stationary
  gust_time_constant: 1.0      # s
  substeps: 10

# motion capture: MocapParams' defaults (inspection/lab/mocap.py, their one definition); set one with
# +lab.mocap.position_std=... (position_std, position_std_per_speed, latency_ticks)
mocap: {}
