# The paper's own training settings (Table 2, conf/ppo/paper.yaml), 10 seeds per variant, 5e6 steps each: about
# 65 min per run on one core, meant for a cluster through the Slurm launcher (conf/hydra/launcher/slurm.yaml; give
# 'launcher_overrides=["hydra.launcher.partition=<p>"]'). Trained in the act3 env (docs/reproduce.md says why);
# evaluated, like every scale, in the paper's env.
name: paper
seeds: 10
observations: [none, all]
launcher: slurm
train:
  ppo: paper
  env: act3
  total_steps: 5000000
  population: false   # one Slurm job per run: a cluster runs them side by side
  # the initial action std 0.1 N instead of RLlib's 1 N: with 1 N the no-sensors variant burns > 300 m/s of
  # delta-v even at 5e6 steps; with 0.1 N both variants pass the paper's best NNCs (docs/training.md, the fast preset's reason)
  overrides: ["ppo.init_log_std=-2.3"]
evaluate:
  episodes: 100
  max_steps: null
  export: true
lab:
  duration: 3000.0
report:
  bootstrap_reps: 10000   # resamples of the across-seed intervals
