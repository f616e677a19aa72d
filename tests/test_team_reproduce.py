"""The team study by one command (inspection.team.reproduce), at the smoke scale, as a user runs it."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.integration

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "CI": "1"}


def reproduce(root, *args):
    return subprocess.run([sys.executable, "-m", "inspection.team.reproduce", "team_scale=smoke", f"root={root}",
                           "rta_settings=[off,centralized]", *args], cwd=root.parent, env=ENV, capture_output=True,
                          text=True, timeout=900)


def test_the_smoke_study_reports_every_team_size_and_a_relaunch_trains_nothing_again(tmp_path):
    root = tmp_path / "study"
    first = reproduce(root)
    assert first.returncode == 0, first.stderr[-3000:]
    report = (root / "report.md").read_text()
    for size, algorithm in ((1, "ippo"), (2, "mappo")):
        for setting in ("off", "centralized"):
            assert f"| {size} | {algorithm} | shared | {setting} | 2 |" in report
    assert '"commit"' in report and '"command"' in report  # stamped
    checkpoint = root / "train" / "team-2_seed-1" / "checkpoints" / "last.pt"
    written = checkpoint.stat().st_mtime_ns
    # a killed run (a folder without a finished checkpoint) is trained again; finished ones are skipped
    (root / "train" / "team-1_seed-0" / "checkpoints" / "last.pt").unlink()
    again = reproduce(root, "stages=[train,report]")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "team of 2: every seed is trained, skipped" in again.stderr + again.stdout
    assert checkpoint.stat().st_mtime_ns == written
    assert (root / "train" / "team-1_seed-0" / "checkpoints" / "last.pt").is_file()


def test_a_relaunch_goes_on_with_a_stopped_training_from_its_checkpoint(tmp_path):
    """A team run stopped after its first of two iterations (as if killed) is resumed by the relaunch, not trained
    again: its events hold both iterations once, and the budget is the study's."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from inspection.team.checkpoint import load_team_checkpoint

    root = tmp_path / "study"
    small = ["team_scale.team_sizes=[2]", "team_scale.seeds=1", "team_scale.total_steps=4096", "stages=[train]"]
    overrides = ",".join(f"'{o}'" for o in ("ppo.num_envs=16", "ppo.batch_size=2048", "ppo.minibatch_size=1024",
                                               "ppo.epochs=1", "train.eval_episodes=0"))
    stop = "'train.stop_after_iterations=1','train.checkpoint_every=1'"
    stopped = reproduce(root, *small, f"team_scale.train_overrides=[{overrides},{stop}]")
    assert stopped.returncode != 0 and "without a finished checkpoint" in stopped.stderr
    run = root / "train" / "team-2_seed-0"
    assert load_team_checkpoint(run)["collected_steps"] == 2048
    again = reproduce(root, *small, f"team_scale.train_overrides=[{overrides}]")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resuming" in again.stdout + again.stderr
    checkpoint = load_team_checkpoint(run)
    assert checkpoint["finished"] and (checkpoint["collected_steps"], checkpoint["iteration"]) == (4096, 2)
    events = EventAccumulator(str(run))
    events.Reload()
    assert [e.step for e in events.Scalars("train/kl")] == [2048, 4096]


def test_a_bad_setting_is_one_line_before_anything_runs(tmp_path):
    result = reproduce(tmp_path / "study", "team_scale.team_sizes=[1,9]")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "error: team_scale.team_sizes must list distinct integers in [1, 8], got [1, 9]"]
    assert not (tmp_path / "study" / "train").exists()
