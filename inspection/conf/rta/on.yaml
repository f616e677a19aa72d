# Run time assurance on: the ASIF filter of docs/filter.md on the action path (inspection.rta.SafetyFilter).
_target_: inspection.rta.transform.SafetyFilter
enabled: true
# where the filter reads the state it protects ([B, 3] each); the lab's closed loop points these at measured keys
position_key: position
velocity_key: velocity
# a team's filter (docs/teams.md): decentralized (each deputy's QP, its teammates drifting: the reference's) |
# centralized (one QP over the team's 3M controls); one deputy's filter has no mode (ignored)
mode: decentralized
# QP backend: exact (active-set enumeration, default) or qpth (optional extra `qp`; one deputy's only)
solver: exact
# null: the reference's continuous-time rows. A hold in seconds (e.g. 10.0 for the training step) switches
# to discrete-time rows over that hold, which close the sampled-data leak of long steps (our addition)
discrete_dt: null
discrete_iters: 2
# null: filtered once per env step at the state read (the reference's). A period in seconds (e.g. 0.5) filters one
# deputy's held action every filter_dt s inside the env's step, with the hold's margins (docs/filter.md,
# "Filtering inside the hold"; a 6-DOF deputy is always filtered so, every 0.5 s when null)
filter_dt: null
# ||u_des - u_act|| above this counts as an intervention, N
intervention_tol: 0.01
# robust margin (docs/filter.md): a bound on the error of the state the filter reads (m, m/s); the filter then
# protects the worst-case state. robust_std_key: a key holding that state's 1 sigma [B, 2] (the lab's
# estimator writes estimate_std; lab.yaml's robust=true sets it), whose robust_sigmas multiples add to the margins
robust_position_margin: 0.0
robust_velocity_margin: 0.0
robust_std_key: null
robust_sigmas: 3.0
