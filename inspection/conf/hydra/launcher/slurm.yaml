# Slurm through submitit (docs/cluster.md): one job array per sweep, one CPU and one torch thread per job. The
# partition is the cluster's default unless given (scripts/slurm_local.sh's is "local", its default):
#   python -m inspection.train -m hydra/launcher=slurm hydra.launcher.partition=<name> +obs=none,all seed='range(10)'
# The launcher is hydra-submitit-launcher's (every submitit_slurm setting works here), waiting for its jobs through
# squeue (no accounting needed) and ending with a summary of the sweep (inspection/slurm.py).
defaults:
  - submitit_slurm

_target_: hydra_plugins.inspection_slurm.slurm_launcher.SlurmLauncher
timeout_min: 720          # the job's time limit (sbatch --time), minutes
signal_delay_s: 120       # submitit's signal (SIGUSR2) this long before the limit: the job is requeued and goes on
max_num_timeout: 3        # requeues at the time limit (each goes on from the job's checkpoint, train.resume=auto)
cpus_per_task: 1
tasks_per_node: 1
nodes: 1
mem_gb: 4
additional_parameters:
  # srun's own messages ("task 0: Exited with exit code 2") apart, so each job's error file ends with its error
  error: ${hydra.sweep.dir}/.submitit/srun_%A_%a.err
