# Experiment 4 (paper Table 4, docs/lab.md): NNC, all sensors, RTA off, illumination on
defaults:
  - _common   # the start every experiment shares (_common.yaml)
  - _self_
id: 4
controller: nnc         # nnc | lqr
policy: baseline_all    # selected NNC: baseline_none | best_none | baseline_all | best_all (null: none)
obs: all                # observation variant of the NNC: none | all
rta_settings: ["off"]   # off | on: the filter in this experiment; [on, off]: then also without it (the comparison)
illumination: true
position_scale: 300.0    # S_p, space m per lab m
time_scale: 20.0        # S_t, space s per lab s
paper_loops: [open]  # loops the paper ran (all open; 1-3 also closed)
