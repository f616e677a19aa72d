"""The project's Hydra plugins: the Slurm launcher of ``hydra/launcher=slurm`` (inspection/slurm.py)."""
