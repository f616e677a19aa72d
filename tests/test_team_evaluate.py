"""Team runs through the one evaluation entry point (``python -m inspection.evaluate run=``), run as a user runs it."""

import csv
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torchrl.envs import TransformedEnv

from inspection.checkpoint import load_checkpoint, load_policy, read_policy
from inspection.env import GROUP, InspectionEnv
from inspection.transforms import observation_norm
from inspection.rollout import run_episodes

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "CI": "1"}
PAPER = {"reward": "paper", "crash_radius": 10.0, "max_distance": 1000.0}  # conf/env/paper.yaml, by hand
SETTINGS = ("off", "decentralized", "centralized")


def run(module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    threads = ["num_threads=1"] if module == "inspection.evaluate" else []  # 2 threads crawl on a shared machine
    return subprocess.run([sys.executable, "-m", module, *args, *threads], cwd=cwd, env=ENV, capture_output=True, text=True,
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


def fresh(runs: Path, to: Path) -> Path:
    shutil.copytree(runs, to, ignore=shutil.ignore_patterns("team_evaluation", "evaluation"))
    return to


def test_the_table_and_the_per_run_files_hold_what_the_episodes_give(two_team_runs, tmp_path):
    root = fresh(two_team_runs, tmp_path / "teams")
    result = run("inspection.evaluate", f"run={root}", "episodes=6", "max_steps=60", "seed=7", "export=false",
                 f"hydra.run.dir={tmp_path / 'launch'}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "wrote teams/team_evaluation (team_table.md" in result.stdout  # relative to where it ran
    assert not (root / "evaluation").exists()  # no single deputy's run: no Table 3
    table = (root / "team_evaluation" / "team_table.md").read_text()
    for setting in SETTINGS:
        assert f"| 2 | mappo | shared | {setting} | 2 |" in table
    rows = list(csv.DictReader((root / "team_evaluation" / "team_runs.csv").open()))
    assert len(rows) == 6
    for seed in (0, 1):
        stored = json.loads((root / f"seed{seed}" / "team_evaluation" / "metrics.json").read_text())
        assert stored["env"] == PAPER and stored["episodes"] == 6
        for setting in SETTINGS:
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
    policy = load_policy(root / "seed0")
    keywords = {"obs": policy.obs, "sun_angle_obs": policy.sun_angle_obs, **policy.composition.env}
    env = TransformedEnv(InspectionEnv(batch_size=[6], seed=7, **{**keywords, **PAPER, "max_steps": 60}),
                         observation_norm(group=GROUP))
    metrics, _ = run_episodes(policy, env)
    off = json.loads((root / "seed0" / "team_evaluation" / "metrics.json").read_text())["settings"]["off"]["episodes"]
    assert off["num_inspected"] == metrics["num_inspected"].tolist()
    # the float32 policy's last bits differ between processes (other kernels, other threads): ΔV to 1e-6
    assert torch.allclose(torch.tensor(off["delta_v"], dtype=torch.float64), metrics["delta_v"], rtol=1e-6)


def test_piped_it_names_its_folder_first_speaks_per_setting_and_prints_the_episodes_numbers(two_team_runs, tmp_path):
    """Behind ``| cat`` (no terminal): the first line names the folder, and comes while the evaluation still runs
    (the team table is not written yet); each setting has a line as it starts and one with its numbers; the printed
    table holds what the stored episodes give, computed here from them."""
    root = fresh(two_team_runs / "seed0", tmp_path / "seed0")
    command = [sys.executable, "-m", "inspection.evaluate", f"run={root}", "episodes=4", "max_steps=40",
               "export=false", "figures=false", "num_threads=1", f"hydra.run.dir={tmp_path / 'launch'}"]
    started = time.monotonic()
    process = subprocess.Popen(" ".join(map(str, command)) + " 2>&1 | cat", shell=True, cwd=tmp_path,
                               env={k: v for k, v in ENV.items() if k != "CI"}, stdout=subprocess.PIPE, text=True)
    first = process.stdout.readline()
    waited = time.monotonic() - started
    table_then = (root / "team_evaluation" / "team_table.md").exists()
    rest = process.stdout.read()
    assert process.wait(timeout=600) == 0, first + rest
    assert "evaluating 1 run(s) into seed0/team_evaluation: 3 settings" in first, first  # the run itself: once
    assert not table_then and waited < 30, (table_then, waited)
    lines = rest.splitlines()
    stored = json.loads((root / "team_evaluation" / "metrics.json").read_text())["settings"]
    for k, setting in enumerate(SETTINGS, 1):
        starts = [i for i, line in enumerate(lines) if f"setting {k}/3: seed0 rta={setting}, 4 episodes" in line]
        ends = [i for i, line in enumerate(lines) if f"seed0 rta={setting}: n_p " in line]
        assert len(starts) == 1 and len(ends) == 1 and starts[0] < ends[0], rest
        n_p = sum(stored[setting]["episodes"]["num_inspected"]) / 4
        assert f"n_p {n_p:.1f}," in lines[ends[0]]
    printed = {line.split("|")[4].strip(): [c.strip() for c in line.split("|")[6:-1]]
               for line in lines if line.startswith("| 2 | mappo | shared |")}
    assert list(printed) == list(SETTINGS)
    for setting in SETTINGS:
        episodes = stored[setting]["episodes"]
        success = [s * 100 for s in episodes["success"]]
        lengths = [n for n, s in zip(episodes["length"], episodes["success"]) if s > 0]
        expected = [sum(episodes["num_inspected"]) / 4, sum(episodes["delta_v"]) / 4,
                    sum(sum(d) / 2 for d in episodes["deputy_delta_v"]) / 4, sum(success) / 4,
                    sum(lengths) / len(lengths) if lengths else None, sum(episodes["reward"]) / 4,
                    min(episodes["min_pair_distance"]), sum(episodes["crash"]), sum(episodes["deputy_collision"])]
        assert printed[setting] == ["–" if v is None else f"{v:.3g}" for v in expected], (setting, printed[setting])
        assert math.isfinite(expected[6])


@pytest.mark.parametrize("args, message", [
    (["rta_settings=[maybe]"], "rta_settings must list some of [off, on, decentralized, centralized], each once, got ['maybe']"),
    (["rta_modes=[off]"], "error: rta_modes is spelled rta_settings now: rta_settings=[off]"),
    (["run=does/not/exist"], "'does/not/exist', which is not a folder"),
    (["rta.discrete_dt=-10"], "rta.discrete_dt must be > 0 and <= 6118, got -10"),
])
def test_a_bad_setting_is_one_line_and_exit_status_2(two_team_runs, tmp_path, args, message):
    given = {a.split("=")[0] for a in args}
    base = [] if "run" in given else [f"run={two_team_runs}"]
    result = run("inspection.evaluate", *base, *args, f"hydra.run.dir={tmp_path / 'launch'}", cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert not (tmp_path / "launch").exists()


def test_the_discrete_rows_in_the_evaluation(two_team_runs, tmp_path):
    """rta.discrete_dt=10: the filters' discrete rows over the 10 s step; stored with the metrics, named in the table."""
    root = fresh(two_team_runs / "seed0", tmp_path / "seed0")
    result = run("inspection.evaluate", f"run={root}", "episodes=4", "max_steps=40", "rta.discrete_dt=10",
                 "rta_settings=[decentralized,centralized]", "figures=false", "export=false",
                 f"hydra.run.dir={tmp_path / 'launch'}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    stored = json.loads((root / "team_evaluation" / "metrics.json").read_text())
    assert stored["discrete_dt"] == 10 and list(stored["settings"]) == ["decentralized", "centralized"]
    assert "discrete-time rows over 10 s" in (root / "team_evaluation" / "team_table.md").read_text()


def test_the_one_evaluation_reads_team_runs_and_single_runs_side_by_side(two_team_runs, tmp_path):
    """``inspection.evaluate run=`` on a folder of two team runs and one single deputy's run: the teams into the
    team table (RTA on: both team modes), the single run into Table 3, both folders named; the team table's
    numbers are those of the teams evaluated alone (same episodes, seed, settings)."""
    from inspection import POLICIES_DIR

    root = fresh(two_team_runs, tmp_path / "mixed")
    (root / "single" / "checkpoints").mkdir(parents=True)
    shutil.copy(POLICIES_DIR / "baseline_none.pt", root / "single" / "checkpoints" / "last.pt")
    out = run("inspection.evaluate", f"run={root}", "episodes=2", "max_steps=20", "figures=false", "export=false",
              "progress=false", f"hydra.run.dir={tmp_path / 'evaluate'}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "mixed/team_evaluation (team_table.md" in out.stdout and "mixed/evaluation (table3.md" in out.stdout
    rows = list(csv.DictReader((root / "team_evaluation" / "team_runs.csv").open()))
    assert sorted({r["rta"] for r in rows}) == ["centralized", "decentralized", "off"] and len(rows) == 6
    assert [r["name"] for r in csv.DictReader((root / "evaluation" / "runs.csv").open())] == ["single", "single"]
    alone = fresh(two_team_runs, tmp_path / "alone")
    team = run("inspection.evaluate", f"run={alone}", "episodes=2", "max_steps=20", "figures=false",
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


def test_a_team_trained_with_a_transform_of_its_own_and_a_reward_mapping_is_replayed(tmp_path):
    """A team of 2 trained with ``+transforms.mine`` (torchrl's StepCounter, ending every episode after 7 steps) and
    ``env.reward={new_point: 0.2, delta_v: 0}`` stores both in its checkpoint's composition; ``inspection.evaluate``
    in the run's own env rebuilds them: every episode lasts 7 of the 30 steps asked, and each deputy's return is 0.2
    times the team's n_p (the mapping by hand; the paper's reward would charge ΔV). In the replayed env, a step's
    reward is 0.2 per point seen so far (those seen at reset are paid at the first step)."""
    run_dir = tmp_path / "run"
    mine = "{_target_: torchrl.envs.StepCounter, max_steps: 7, step_count_key: mine_steps}"
    trained = run("inspection.train", "+obs=none", "team=2", "ppo=fast", "ppo.num_envs=4", "ppo.batch_size=256",
                  "ppo.minibatch_size=128", "ppo.epochs=1", "train.total_steps=256", "train.eval_episodes=0",
                  "env.reward={new_point: 0.2, delta_v: 0}", f"+transforms.mine={mine}", "progress=false",
                  f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert trained.returncode == 0, trained.stderr[-3000:]
    evaluated = run("inspection.evaluate", f"run={run_dir}", "episodes=3", "max_steps=30", "in_training_env=true",
                    "rta_settings=[off,centralized]", "figures=false", "export=false", "progress=false",
                    f"hydra.run.dir={tmp_path / 'launch'}", cwd=tmp_path)
    assert evaluated.returncode == 0, evaluated.stderr[-3000:]
    stored = json.loads((run_dir / "team_evaluation" / "metrics.json").read_text())
    for setting in ("off", "centralized"):
        composition = stored["composition_eval"][setting]
        assert composition["transforms"]["mine"]["_target_"] == "torchrl.envs.StepCounter"
        assert composition["env"]["reward"] == {"new_point": 0.2, "delta_v": 0}
        episodes = stored["settings"][setting]["episodes"]
        assert episodes["length"] == [7.0, 7.0, 7.0]
        assert episodes["return"] == pytest.approx([0.2 * n for n in episodes["num_inspected"]], rel=1e-12)
        assert min(episodes["delta_v"]) > 0  # the paper's reward would differ from the mapping's
    replayed = read_policy(load_checkpoint(run_dir)).composition
    env = replayed.build(2, seed=0)
    assert [type(t).__name__ for t in env.transform] == ["InitTracker", "StepCounter", "Compose"]
    td = env.reset()
    td[GROUP, "action"] = torch.zeros(2, 2, 3)
    nxt = env.step(td)["next"]
    expected = (0.2 * nxt["num_inspected"].double()).float().unsqueeze(1).expand(2, 2, 1)
    assert torch.allclose(nxt[GROUP, "reward"], expected, rtol=1e-6) and nxt["mine_steps"].tolist() == [[1], [1]]
