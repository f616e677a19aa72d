"""The Slurm launcher's parts that need no cluster (inspection/slurm.py); the sweeps themselves: tests/test_cluster.py."""

from __future__ import annotations

from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.plugins import Plugins
from hydra.plugins.launcher import Launcher

from inspection import CONFIG_DIR, schema
from inspection.slurm import last_line, requeued_overrides

PLUGIN = "hydra_plugins.inspection_slurm.slurm_launcher.SlurmLauncher"


def composed(name: str, *overrides: str, hydra: bool = False):
    schema.register()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name=name, overrides=list(overrides), return_hydra_config=hydra)


def test_hydra_launcher_slurm_is_the_projects_plugin_with_submitits_settings():
    launchers = {f"{c.__module__}.{c.__name__}" for c in Plugins.instance().discover(Launcher)}
    assert PLUGIN in launchers  # Hydra finds it in the hydra_plugins package
    launcher = composed("train", "+obs=all", "hydra/launcher=slurm", "hydra.launcher.partition=cpu", hydra=True).hydra.launcher
    assert launcher._target_ == PLUGIN
    assert (launcher.partition, launcher.timeout_min, launcher.cpus_per_task, launcher.mem_gb) == ("cpu", 720, 1, 4)
    assert (launcher.signal_delay_s, launcher.max_num_timeout) == (120, 3)


def test_a_requeued_training_job_goes_on_from_its_own_checkpoint():
    train = composed("train", "+obs=all")
    assert requeued_overrides(["+obs=all", "seed=3"], train) == ["+obs=all", "seed=3", "train.resume=auto"]
    # a job that names what to resume keeps it
    assert requeued_overrides(["+obs=all", "train.resume=runs/a"], train) == ["+obs=all", "train.resume=runs/a"]
    assert requeued_overrides(["train.resume=auto"], train) == ["train.resume=auto"]
    # an entry point without train.resume (the evaluation) is requeued as it was
    evaluate = composed("evaluate", "run=runs/a")
    assert "train" not in evaluate
    assert requeued_overrides(["run=runs/a"], evaluate) == ["run=runs/a"]


def test_the_error_of_a_job_is_the_last_line_of_its_error_file_that_is_its_own(tmp_path):
    log = Path(tmp_path / "job.err")
    assert last_line(log) == ""  # not written yet
    log.write_text("Traceback (most recent call last):\n  ...\nKeyError: 'x'\n\n  \n"
                   "submitit WARNING (2026-12-23 16:13:02,072) - Bypassing signal SIGTERM\n")
    assert last_line(log) == "KeyError: 'x'"  # the job's error, not submitit's note of the signal after it
