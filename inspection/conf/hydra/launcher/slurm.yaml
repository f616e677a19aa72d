# Slurm through submitit: one CPU, one torch thread per job. Set the partition for your cluster:
#   python -m inspection.train -m hydra/launcher=slurm hydra.launcher.partition=<name> +obs=none,all seed='range(10)'
defaults:
  - submitit_slurm

timeout_min: 720
cpus_per_task: 1
tasks_per_node: 1
nodes: 1
mem_gb: 4
