# The collision course (docs/teams.md "The team in the lab"): deputy i flies experiment 2's LQR toward deputy
# target[i]'s current state (null: i -> i + 1 mod M), so the LQRs alone drive the team into each other.
# Run with the team filter off, decentralized and centralized: python -m inspection.lab +experiment=collision_course
id: collision_course
controller: lqr         # each deputy's LQR toward its target
policy: null
obs: none
rta_settings: ["off", decentralized, centralized]   # the team filter of each run: off | on (rta.mode) | decentralized | centralized
illumination: false     # the Sun does not matter here
position_scale: 65.0    # S_p, space m per lab m (experiment 2's)
time_scale: 10.0        # S_t, space s per lab s
# two deputies 80 m apart along-track, 20 m above the chief's orbit plane (lab: y = -/+0.62 m, z = 1.81 m);
# they meet 20 m from the chief, clear of its 10 m collision sphere
initial_position: [[0.0, -40.0, 20.0], [0.0, 40.0, 20.0]]   # [M][3] space m (Hill's frame)
initial_velocity: [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]        # [M][3] space m/s
target: null
sun_angle: 3.42         # rad
duration: 600.0         # space s (3000 ticks at S_t = 10)
