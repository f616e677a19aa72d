# A trained team in the lab (docs/teams.md "The team in the lab"): three deputies fly a team policy trained by
# inspection.train team=3 (obs all, shared MAPPO; the shipped inspection/policies/team_3_all.pt, or a team run
# folder: policy_path=<folder>), its action at every lab tick (its own obs, Sun-angle encoding and illumination),
# with each team filter setting:
#   python -m inspection.lab +experiment=trained_team [loop=open|closed]
id: trained_team
controller: nnc         # the team policy
policy: team_3_all.pt   # a shipped team (inspection/policies) or a team run folder
obs: all
rta_settings: ["off", decentralized, centralized]   # the team filter of each run: off | on (rta.mode) | decentralized | centralized
illumination: true
position_scale: 65.0    # S_p, space m per lab m (experiment 2's)
time_scale: 10.0        # S_t, space s per lab s
# three deputies 55-60 m from the chief, spread around it (lab: within 0.95 m of the aviary's centre)
initial_position: [[50.0, 0.0, 25.0], [-25.0, 45.0, -20.0], [-25.0, -45.0, 20.0]]   # [M][3] space m (Hill's frame)
initial_velocity: [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]              # [M][3] space m/s
sun_angle: 3.42         # rad (experiment 2's start)
duration: 3000.0        # space s (15000 ticks at S_t = 10), the reproduction's lab runs
