"""``hydra/launcher=slurm``: hydra-submitit-launcher's Slurm launcher, waiting without accounting and ending with a
summary of the sweep (:mod:`inspection.slurm`, docs/cluster.md).

Hydra takes launchers from the ``hydra_plugins`` package only, and imports every module in it at each start: this
one imports nothing beyond Hydra until the launcher is used (submitit is the optional ``launchers`` extra).
"""

from __future__ import annotations

from hydra.plugins.launcher import Launcher


class SlurmLauncher(Launcher):
    """Takes the settings of hydra-submitit-launcher's ``submitit_slurm`` (``conf/hydra/launcher/slurm.yaml``)."""

    def __init__(self, **params) -> None:
        from omegaconf import OmegaConf

        self.params = {k: OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v
                       for k, v in params.items()}
        self.submitit = None

    def setup(self, *, hydra_context, task_function, config) -> None:
        from inspection.slurm import submitit_launcher

        self.submitit = submitit_launcher(self.params, hydra_context, task_function, config)

    def launch(self, job_overrides, initial_job_idx):
        from inspection.slurm import launch

        return launch(self.submitit, job_overrides, initial_job_idx)
