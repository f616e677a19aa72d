# Run time assurance on: the ASIF filter of docs/filter.md on the action path (inspection.rta.SafetyFilter).
_target_: inspection.rta.transform.SafetyFilter
enabled: true
# where the filter reads the state it protects ([B, 3] each); the lab's closed loop points these at measured keys
position_key: position
velocity_key: velocity
# QP backend: exact (active-set enumeration, default) or qpth (optional extra `qp`)
solver: exact
# null: the reference's continuous-time rows. A hold in seconds (e.g. 10.0 for the training step) switches
# to discrete-time rows over that hold, which close the sampled-data leak of long steps (our addition)
discrete_dt: null
discrete_iters: 2
# ||u_des - u_act|| above this counts as an intervention, N
intervention_tol: 0.01
