# What experiments 1-6 share (paper Table 4, docs/lab.md): the deputy's start and the run's length. Each <N>.yaml composes it first
# in its defaults list, so the experiment's own keys come after it (Hydra's +experiment=N, which
# inspection.lab.emulator.experiment_config composes for code outside the lab's entry point).
initial_state: [21.8, -11.3, 41.8, 0.0, 0.0, 0.0]   # m, m/s (Hill's frame)
sun_angle: 3.42  # rad
duration: 3000.0  # space s, half an orbit (15000 ticks at S_t = 10); the paper does not give its runs' lengths
