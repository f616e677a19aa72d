"""A tiny run's evaluations: the trainer's closing one speaks as training does (progress lines with rate and ETA, piped);
a run trained with the filter inside the hold (``rta.filter_dt``) or with its discrete-time rows (``rta.discrete_dt``)
is evaluated with that filter unless the command line says otherwise (``rta.filter_dt=null``: once a step;
``rta.discrete_dt=null``: the continuous rows), read from the env the evaluation builds and from what it writes."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from inspection import CONFIG_DIR, evaluate, schema
from inspection.checkpoint import load_checkpoint, read_policy
from inspection.rta.transform import safety_filter_of

REPO = Path(__file__).resolve().parents[1]
TINY = ["+obs=none", "rta=on", "rta.filter_dt=0.5", "ppo=fast", "ppo.num_envs=8", "ppo.batch_size=64",
        "ppo.minibatch_size=64", "ppo.epochs=1", "train.total_steps=64", "train.eval_episodes=2", "env.max_steps=12",
        "progress=false", "num_threads=1"]


def run_module(module: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", module, *args], env=env, capture_output=True, text=True,
                            timeout=300, cwd=REPO)
    assert result.returncode == 0, f"{module} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("hold") / "run"
    result = run_module("inspection.train", *TINY, "progress_every=0.001", f"hydra.run.dir={run_dir}")
    return run_dir, result


@pytest.mark.integration
def test_the_closing_evaluation_prints_its_progress_with_rate_and_eta(trained):
    """Piped (no terminal: log lines, not a bar), every 1 ms: the 12 steps of the closing evaluation's episodes."""
    out = trained[1].stdout.splitlines()
    lines = [line for line in out if "train obs=none seed=0, deterministic eval: " in line]
    step = r"deterministic eval: (\d+)/12 steps \((\d+) %\), [0-9.e+]+ steps/s, "
    assert any(re.search(step + r"ETA \d+ s$", line) for line in lines), out[-20:]
    assert re.search(step + r"took \d+ s$", lines[-1]) and "12/12 steps (100 %)" in lines[-1], lines
    assert "deterministic eval over 2 episodes" in out[out.index(lines[-1]) + 1]  # then the closing line


def built_filter(run_dir: Path, *overrides: str):
    """The RTA-on env :mod:`inspection.evaluate` builds for the run, reset: its SafetyFilter and base env."""
    schema.register()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = schema.checked(compose("evaluate", overrides=[f"run={run_dir}", *overrides]), schema.EvaluateConfig)
    settings = evaluate.settings_from_config(cfg, {o.split("=", 1)[0] for o in overrides})
    env = evaluate._env(read_policy(load_checkpoint(run_dir)), "on", settings)
    env.reset()
    return safety_filter_of(env), env.base_env


@pytest.mark.integration
def test_the_evaluation_flies_the_runs_hold_unless_told_otherwise(trained):
    run_dir, _ = trained
    inherited, base = built_filter(run_dir)
    assert inherited.filter_dt == 0.5 and base.hold_filter is not None  # the env's step is filtered every 0.5 s
    once, base = built_filter(run_dir, "rta.filter_dt=null")
    assert once.filter_dt is None and base.hold_filter is None  # once a step, at the state read
    assert built_filter(run_dir, "rta.filter_dt=1.0")[0].filter_dt == 1.0

    def evaluated(*overrides: str, folder: str):
        run_module("inspection.evaluate", f"run={run_dir}", "episodes=2", "max_steps=20", "figures=false", "export=false",
                   "progress=false", f"folder={folder}", *overrides, f"hydra.run.dir={run_dir.parent / folder}")
        written = json.loads((run_dir / folder / "metrics.json").read_text())["composition_eval"]
        assert written["off"]["transforms"]["rta"]["enabled"] is False
        return written["on"]["transforms"]["rta"].get("filter_dt")

    assert evaluated(folder="inherited") == 0.5
    assert evaluated("rta.filter_dt=null", folder="once") is None


@pytest.mark.integration
@pytest.mark.parametrize("override, message", [  # the run filters inside its hold; a robust margin is the step's
    (["rta.filter_dt=3"], "filter_dt must divide the env's step dt=10.0 s into 1 to 1000 whole sub-steps, got 3.0"),
    (["rta.filter_dt=null", "rta.robust_std_key=foo"], "SafetyFilter reads the robust margin's std from 'foo', which is missing"),
])
def test_a_setting_only_a_step_refuses_is_refused_before_any_setting_runs(trained, override, message):
    """rta.filter_dt=3 (10 s is no whole number of 3 s sub-steps), a robust std key the env does not write: one line
    naming it, before the RTA-off setting (the first) is flown; no results folder."""
    run_dir, _ = trained
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "inspection.evaluate", f"run={run_dir}", "episodes=2", "max_steps=5",
                             *override, "progress=false", "folder=refused",
                             f"hydra.run.dir={run_dir.parent / 'refused'}"],
                            env=env, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert result.returncode != 0
    assert message in result.stderr
    assert "Traceback" not in result.stderr + result.stdout and "setting 1/" not in result.stdout + result.stderr
    assert not (run_dir / "refused").exists()


@pytest.fixture(scope="module")
def trained_discrete(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("discrete") / "run"
    tiny = [o for o in TINY if not o.startswith("rta.filter_dt")]
    run_module("inspection.train", *tiny, "rta.discrete_dt=10", f"hydra.run.dir={run_dir}")
    return run_dir


@pytest.mark.integration
def test_the_evaluation_keeps_the_runs_discrete_rows_unless_told_otherwise(trained_discrete):
    """The rows are the run's: the filter's own discrete_dt and its one-step transition (e^{A·10 s}'s decay) are built,
    and null gives the continuous rows back; the stored eval composition says so for both."""
    run_dir = trained_discrete
    inherited = built_filter(run_dir)[0].rta
    assert inherited.discrete_dt == 10.0 and hasattr(inherited, "decay")
    assert built_filter(run_dir, "rta.discrete_dt=null")[0].rta.discrete_dt is None
    assert built_filter(run_dir, "rta.discrete_dt=5")[0].rta.discrete_dt == 5.0
    for overrides, expected in (((), 10.0), (("rta.discrete_dt=null",), None)):
        folder = "continuous" if overrides else "inherited"
        run_module("inspection.evaluate", f"run={run_dir}", "episodes=2", "max_steps=20", "figures=false",
                   "export=false", "progress=false", f"folder={folder}", *overrides,
                   f"hydra.run.dir={run_dir.parent / folder}")
        written = json.loads((run_dir / folder / "metrics.json").read_text())["composition_eval"]
        assert written["on"]["transforms"]["rta"].get("discrete_dt") == expected, written["on"]["transforms"]["rta"]
