"""The commands as a cluster user meets them: progress lines without a terminal, one line for a bad setting."""

import logging
import os
import re
import subprocess
import sys

import pytest

from inspection.progress import Progress, duration

pytestmark = pytest.mark.integration  # the entry points, run as a user runs them (README: test tiers)

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
ENV.pop("HYDRA_FULL_ERROR", None)
ENV.pop("INSPECTION_TRACEBACK", None)


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_progress_lines_come_at_the_interval_with_rate_eta_and_metrics(caplog):
    clock = Clock()
    logger = logging.getLogger("test.progress")
    progress = Progress(1000, "train obs=all seed=0", setting=False, every=30.0, logger=logger, clock=clock)
    with caplog.at_level(logging.INFO, logger="test.progress"):
        for second in range(1, 91):  # 10 steps a second for 90 s
            clock.now = float(second)
            progress.update(10, reward=round(0.01 * second, 2))
        progress.close()
        progress.close()  # nothing new: no second last line
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 3, lines  # at 30 s, 60 s and 90 s (the closing line would repeat 90 s's)
    assert lines[0] == "train obs=all seed=0: 300/1000 steps (30 %), 10 steps/s, ETA 1 min 10 s; reward 0.3"
    assert lines[-1].startswith("train obs=all seed=0: 900/1000 steps (90 %)") and "ETA 10 s" in lines[-1]


def test_progress_resumed_counts_its_rate_from_where_it_started(caplog):
    clock = Clock()
    progress = Progress(100, "x", setting=False, every=1.0, initial=50, logger=logging.getLogger("t2"), clock=clock)
    with caplog.at_level(logging.INFO, logger="t2"):
        clock.now = 5.0
        progress.update(50)
    assert caplog.records[0].getMessage() == "x: 100/100 steps (100 %), 10 steps/s, took 5 s"


@pytest.mark.parametrize("every", [0, -1, float("nan"), float("inf"), "soon", True])
def test_a_bad_interval_is_refused(every):
    with pytest.raises(ValueError, match="progress_every must be a number of seconds > 0"):
        Progress(10, "x", setting=False, every=every)


def test_durations_read_as_a_person_would_say_them():
    assert (duration(7), duration(84.2), duration(3725)) == ("7 s", "1 min 24 s", "1 h 2 min")


def test_training_outside_a_terminal_speaks_at_the_interval(tmp_path):
    """``python -m inspection.train ... 2>&1 | cat``: no bar, plain progress lines, the folder it wrote."""
    command = (f"{sys.executable} -m inspection.train +obs=none ppo=fast ppo.num_envs=8 ppo.batch_size=1024 "
               f"ppo.minibatch_size=512 ppo.epochs=1 train.total_steps=8192 train.eval_episodes=0 progress_every=0.2 "
               f"hydra.run.dir={tmp_path / 'run'} 2>&1 | cat")
    out = subprocess.run(command, shell=True, capture_output=True, text=True, timeout=300, env=ENV, cwd=tmp_path)
    lines = [line for line in out.stdout.splitlines() if re.search(r"train obs=none seed=0: \d+/8192 steps", line)]
    assert len(lines) >= 3, out.stdout[-3000:]
    assert all("steps/s" in line for line in lines) and any("ETA" in line for line in lines)
    assert "reward" in lines[-1] and "took" in lines[-1]
    assert "\nwrote run (checkpoints/last.pt" in out.stdout  # the folder, relative to where it ran
    assert (tmp_path / "run" / "train.log").read_text().count("steps/s") >= len(lines)  # the same lines in the log
    assert "\r" not in out.stdout  # no bar


@pytest.mark.parametrize("module, override, says", [
    ("inspection.train", "seed=abc", "Value 'abc' of type 'str' could not be converted to Integer (full_key: seed)"),
    ("inspection.train", "train.total_steps=-5", "train.total_steps must be >= 1 and <= 1e12, got -5"),
    ("inspection.train", "train.total_steps=1.5", "train.total_steps must be a whole number of steps, got 1.5"),
    # a budget no machine finishes (10^16 steps: 3e5 years at 10^6 steps/s) is a typo: refused with the bound
    ("inspection.train", "train.total_steps=10000000000000000", "train.total_steps must be >= 1 and <= 1e12, got 10000000000000000"),
    ("inspection.train", "train.total_steps=1e16", "train.total_steps must be >= 1 and <= 1e12, got 1e+16"),
    ("inspection.train", "ppo.batch_size=2.5", "ppo.batch_size"),
    ("inspection.train", "rta=maybe", "available: off, on"),
    ("inspection.train", "progress=sometimes", "progress must be one of [auto, true, false], got 'sometimes'"),
    ("inspection.evaluate", "run=does/not/exist", "'does/not/exist', which is not a folder"),
    ("inspection.lab", "+experiment=7", "available: 1, 2, 3, 4, 5, 6"),
    ("inspection.evaluate", "episodes=0", "episodes must be >= 1 and <= 1048576, got 0"),
    ("inspection.train", "ppo.kl_coeff=1e6 ppo.lr=1 ppo=fast ppo.batch_size=640 ppo.minibatch_size=640 "
                         "train.total_steps=640", "training diverged at iteration 1"),
    ("inspection.reproduce", "scale.lab.duration=-1", "scale.lab.duration must be > 0 and <= 1e+06, got -1.0"),
    # the team study's old entry point names the new command
    ("inspection.team.reproduce", "team_scale=smoke", "python -m inspection.reproduce scale=team_smoke|team_fast"),
    # a + on a typed group adds nothing its schema lacks
    ("inspection.train", "+ppo.lrr=1", "ppo.lrr is not a setting here (did you mean 'lr'?)"),
    ("inspection.train", "team=3 +team.num_deputes=4", "team.num_deputes is not a setting here (did you mean "
                                                       "'num_deputies'?)"),
    ("inspection.evaluate", "run=. +episdoes=3", "episdoes is not a setting here (did you mean 'episodes'?)"),
    ("inspection.lab", "+experiment=2 +experiment.durration=1", "experiment.durration is not a setting here"),
    # one vocabulary for the filter (docs/filter.md "Filter settings"): an old spelling names the new one
    ("inspection.evaluate", "run=. rta_modes=[off,on]", "rta_modes is spelled rta_settings now: rta_settings=[off,on]"),
    ("inspection.lab", "+experiment=collision_course filters=[off]", "filters is spelled rta_settings now"),
    ("inspection.lab", "+experiment=2 compare_without_rta=false", "compare_without_rta is spelled experiment.rta_settings"),
    ("inspection.train", "team=3 rta=on rta.mode=off", "rta.mode=off: the filter is switched off with rta=off"),
    ("inspection.lab", "+experiment=2 experiment.rta_settings=[off,on]", "experiment.rta_settings must be [off], [on] "
                                                                         "or [on, off]"),
])
def test_a_bad_setting_is_one_line_and_exit_status_2(tmp_path, module, override, says):
    extra = ["+obs=all"] if module == "inspection.train" else []
    out = subprocess.run([sys.executable, "-m", module, *extra, *override.split()], capture_output=True, text=True,
                         timeout=120, env=ENV, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and says in lines[0], out.stderr
    assert not (tmp_path / "outputs").exists() or not any((tmp_path / "outputs").rglob("*.pt"))
    if "diverged" not in says:  # refused before any work: no folder at all, not even an empty outputs/<entry>/
        assert list(tmp_path.iterdir()) == [], sorted(tmp_path.rglob("*"))


def test_a_budget_typed_as_a_person_types_it_is_taken(tmp_path):
    """``train.total_steps=2.048e3`` (Hydra reads a float) is the integer 2048: two batches of 1024."""
    out = subprocess.run([sys.executable, "-m", "inspection.train", "+obs=none", "ppo=fast", "ppo.num_envs=8",
                          "ppo.batch_size=1024", "ppo.minibatch_size=1024", "ppo.epochs=1", "train.total_steps=2.048e3",
                          "train.eval_episodes=0", "progress=false", f"hydra.run.dir={tmp_path / 'run'}"],
                         capture_output=True, text=True, timeout=300, env=ENV, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "done: 2048 steps, 2 iterations" in out.stdout
    from inspection.checkpoint import load_checkpoint

    stored = load_checkpoint(tmp_path / "run")["config"]["train"]["total_steps"]
    assert stored == 2048 and type(stored) is int
