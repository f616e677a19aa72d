# Experiment 2 (paper Table 4, docs/lab.md): LQR driving to the origin, RTA on, illumination off
defaults:
  - _common   # the start every experiment shares (_common.yaml)
  - _self_
id: 2
controller: lqr         # nnc | lqr
policy: null            # selected NNC: baseline_none | best_none | baseline_all | best_all (null: none)
obs: none               # observation variant of the NNC: none | all
rta_settings: ["on", "off"]   # off | on: the filter in this experiment; [on, off]: then also without it (the comparison)
illumination: false
position_scale: 65.0    # S_p, space m per lab m
time_scale: 10.0        # S_t, space s per lab s
paper_loops: [open, closed]  # loops the paper ran (all open; 1-3 also closed)
