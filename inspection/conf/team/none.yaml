# One deputy, no team (the default): team=<M> trains a team of M (conf/team/<M>.yaml), team=none,2,3 sweeps both.
num_deputies: null
policy: null
algorithm: null
