"""The team evaluation entry point (inspection.team.evaluate), run as a user runs it."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from inspection.team.checkpoint import load_team_policy
from inspection.team.evaluate import evaluation_env
from inspection.team.rollout import run_team_episodes

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "CI": "1"}


def run(module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=ENV, capture_output=True, text=True,
                          timeout=600)


@pytest.fixture(scope="module")
def two_team_runs(tmp_path_factory):
    """Two seeds of a team of 2 trained for one fast iteration, under one folder."""
    root = tmp_path_factory.mktemp("teams")
    for seed in (0, 1):
        result = run("inspection.train", "+obs=none", "team=2", "ppo=fast", "train.total_steps=8192",
                     "train.eval_episodes=0", f"seed={seed}", f"hydra.run.dir={root / f'seed{seed}'}", cwd=root)
        assert result.returncode == 0, result.stderr[-2000:]
    return root


def test_the_table_and_the_per_run_files_hold_what_the_episodes_give(two_team_runs, tmp_path):
    root = two_team_runs
    result = run("inspection.team.evaluate", f"run={root}", "episodes=6", "max_steps=60", "seed=7",
                 f"hydra.run.dir={tmp_path / 'launch'}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"wrote {root / 'team_evaluation'}" in result.stdout or "wrote " in result.stdout
    table = (root / "team_evaluation" / "team_table.md").read_text()
    for setting in ("off", "decentralized", "centralized"):
        assert f"| 2 | mappo | shared | {setting} | 2 |" in table
    rows = list(csv.DictReader((root / "team_evaluation" / "team_runs.csv").open()))
    assert len(rows) == 6
    for seed in (0, 1):
        stored = json.loads((root / f"seed{seed}" / "team_evaluation" / "metrics.json").read_text())
        assert stored["env"] == "paper" and stored["episodes"] == 6
        for setting in ("off", "decentralized", "centralized"):
            episodes = stored["settings"][setting]["episodes"]
            assert len(episodes["num_inspected"]) == 6 and max(episodes["length"]) <= 60
            row = next(r for r in rows if r["run"].endswith(f"seed{seed}") and r["rta"] == setting)
            assert float(row["num_inspected"]) == pytest.approx(sum(episodes["num_inspected"]) / 6, rel=1e-12)
            assert float(row["crash"]) == sum(episodes["crash"])
            assert float(row["min_pair_distance"]) == pytest.approx(min(episodes["min_pair_distance"]), rel=1e-12)
            per_deputy = [sum(d) / 2 for d in episodes["deputy_delta_v"]]
            assert float(row["deputy_delta_v"]) == pytest.approx(sum(per_deputy) / 6, rel=1e-12)
        assert (root / f"seed{seed}" / "team_evaluation" / "trajectories_centralized.png").is_file()
    # the unfiltered numbers are the policy's own episodes in the paper env from the same seed, replayed here
    policy, keywords = load_team_policy(root / "seed0")
    metrics, _ = run_team_episodes(policy, evaluation_env(keywords, "off", 6, 7, max_steps=60))
    off = json.loads((root / "seed0" / "team_evaluation" / "metrics.json").read_text())["settings"]["off"]["episodes"]
    assert off["num_inspected"] == metrics["num_inspected"].tolist()
    # the float32 policy's last bits differ between processes (other kernels, other threads): ΔV to 1e-6
    assert torch.allclose(torch.tensor(off["delta_v"], dtype=torch.float64), metrics["delta_v"], rtol=1e-6)


@pytest.mark.parametrize("args, message", [
    (["rta_settings=[maybe]"], "rta_settings must list some of [off, on, decentralized, centralized], each once, got ['maybe']"),
    (["rta_modes=[off]"], "error: rta_modes is spelled rta_settings now: rta_settings=[off]"),
    (["discrete_dt=10"], "error: discrete_dt is spelled rta.discrete_dt now: rta.discrete_dt=10"),
    (["episodes=0"], "episodes must be >= 1 and <= 1048576, got 0"),
    (["run=does/not/exist"], "'does/not/exist', which is not a folder"),
    (["rta.discrete_dt=-10"], "rta.discrete_dt must be > 0, got -10"),
])
def test_a_bad_setting_is_one_line_and_exit_status_2(two_team_runs, tmp_path, args, message):
    given = {a.split("=")[0] for a in args}
    base = [] if "run" in given else [f"run={two_team_runs}"]
    result = run("inspection.team.evaluate", *base, *args, f"hydra.run.dir={tmp_path / 'launch'}", cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert not (tmp_path / "launch").exists()


def test_the_discrete_rows_in_the_evaluation(two_team_runs, tmp_path):
    """rta.discrete_dt=10: the filters' discrete rows over the 10 s step; stored with the metrics, named in the table."""
    root = two_team_runs / "seed0"
    result = run("inspection.team.evaluate", f"run={root}", "episodes=4", "max_steps=40", "rta.discrete_dt=10",
                 "rta_settings=[decentralized,centralized]", "figures=false", f"hydra.run.dir={tmp_path / 'launch'}",
                 cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    stored = json.loads((root / "team_evaluation" / "metrics.json").read_text())
    assert stored["discrete_dt"] == 10
    assert "discrete-time rows over 10 s" in (root / "team_evaluation" / "team_table.md").read_text()
    env = evaluation_env(load_team_policy(root)[1], "centralized", 2, 0, rta={"discrete_dt": 10.0})
    assert env.transform[0].rta.discrete_dt == 10.0


def test_the_one_evaluation_reads_team_runs_and_single_runs_side_by_side(two_team_runs, tmp_path):
    """``inspection.evaluate run=`` on a folder of two team runs and one single deputy's run: the teams into the
    team table (RTA on: both team modes), the single run into Table 3, both folders named; the team table's
    numbers are those of the team evaluation itself (same episodes, seed, settings)."""
    import shutil

    from inspection import POLICIES_DIR

    root = tmp_path / "mixed"
    shutil.copytree(two_team_runs, root, ignore=shutil.ignore_patterns("team_evaluation"))
    (root / "single" / "checkpoints").mkdir(parents=True)
    shutil.copy(POLICIES_DIR / "baseline_none.pt", root / "single" / "checkpoints" / "last.pt")
    out = run("inspection.evaluate", f"run={root}", "episodes=2", "max_steps=20", "figures=false", "export=false",
              "progress=false", f"hydra.run.dir={tmp_path / 'evaluate'}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "mixed/team_evaluation (team_table.md" in out.stdout and "mixed/evaluation (table3.md" in out.stdout
    rows = list(csv.DictReader((root / "team_evaluation" / "team_runs.csv").open()))
    assert sorted({r["rta"] for r in rows}) == ["centralized", "decentralized", "off"] and len(rows) == 6
    assert [r["name"] for r in csv.DictReader((root / "evaluation" / "runs.csv").open())] == ["single", "single"]
    alone = tmp_path / "alone"
    shutil.copytree(two_team_runs, alone, ignore=shutil.ignore_patterns("team_evaluation"))
    team = run("inspection.team.evaluate", f"run={alone}", "episodes=2", "max_steps=20", "figures=false",
               "progress=false", f"hydra.run.dir={tmp_path / 'team_evaluate'}", cwd=tmp_path)
    assert team.returncode == 0, team.stderr[-3000:]
    expected = list(csv.DictReader((alone / "team_evaluation" / "team_runs.csv").open()))
    drop = ("run",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in rows] == \
        [{k: v for k, v in r.items() if k not in drop} for r in expected]
    # rta_settings=[off]: the teams without a filter only
    off = run("inspection.evaluate", f"run={alone}", "episodes=2", "max_steps=20", "figures=false", "progress=false",
              "rta_settings=[off]", f"hydra.run.dir={tmp_path / 'evaluate_off'}", cwd=tmp_path)
    assert off.returncode == 0, off.stderr[-3000:]
    assert {r["rta"] for r in csv.DictReader((alone / "team_evaluation" / "team_runs.csv").open())} == {"off"}
