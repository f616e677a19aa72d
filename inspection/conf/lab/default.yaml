# Lab emulation constants (docs/lab.md). The paper does not publish these: they are our assumptions, each with
# its one definition and its reason in the dataclass that holds it (inspection/lab/schema.py types this group
# from them, so every key exists and takes its default from there). Lab units: m, s. Set one with, e.g.,
#   lab.rate_hz=100 lab.feedback=measured lab.quadrotor.gust_std=0.3 lab.mocap.position_std=2e-4
# and see them all with: python -m inspection.lab +experiment=1 --cfg job --package lab
#   rate_hz, origin, feedback                    inspection/lab/setup.py     LabSetup (onboard | measured feedback)
#   lab_rta.{lower, upper, margin, max_acceleration, braking_acceleration, alpha, intervention_tol,
#            separation.{distance, braking_acceleration, alpha}}
#                                                inspection/lab/lab_rta.py   LabRTAParams (the aviary's keep-in CBFs;
#                                                                            a team's quadrotors kept apart)
#   quadrotor.{natural_frequency, damping, attitude_time_constant, max_tilt, max_vertical_acceleration, drag,
#              gust_std, gust_time_constant, substeps}
#                                                inspection/lab/quadrotor.py QuadrotorParams
#   mocap.{position_std, position_std_per_speed, latency_ticks}
#                                                inspection/lab/mocap.py     MocapParams
