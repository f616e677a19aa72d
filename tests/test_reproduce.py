"""The one-command reproduction, end to end at scale=smoke through its Hydra entry point; its report's tables
recomputed here from the per-episode files, the lab recordings and the training event files."""

import contextlib
import csv
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.stats import trim_mean
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from inspection.checkpoint import load_checkpoint

pytestmark = pytest.mark.integration  # the entry points, run as a user runs them (README: test tiers)

ROOT = Path(__file__).resolve().parents[1]


def reproduce(*args, cwd):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "inspection.reproduce", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=900)


def policies_state():
    return {p.name: p.read_bytes() for p in sorted((ROOT / "inspection" / "policies").iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("cwd")
    before = policies_state()
    out = reproduce("scale=smoke", "progress=false", cwd=cwd)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    root = cwd / "outputs" / "reproduce" / "smoke"
    assert f"wrote {Path('outputs/reproduce/smoke/report.md')}" in out.stdout
    assert policies_state() == before, "the reproduction must not write into policies/ unless asked"
    return root, out


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def table_rows(markdown: str, heading: str) -> list[list[str]]:
    """The body rows of the first table after ``heading``, as cells."""
    section = markdown.split(heading, 1)[1]
    rows = []
    for line in section.splitlines():
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip("|").split("|")])
        elif rows:
            break
    return rows[2:]  # header and rule


def episode_means(run: Path, rta: str) -> dict[str, np.ndarray]:
    rows = [r for r in read_csv(run / "evaluation" / "episodes.csv") if r["rta"] == rta]
    return {key: np.array([float(r[key]) for r in rows]) for key in ("reward", "num_inspected", "delta_v", "success")}


def test_every_stage_wrote_its_part(smoke):
    root, _ = smoke
    runs = sorted(p.name for p in (root / "train").iterdir() if (p / "checkpoints" / "last.pt").is_file())
    assert runs == ["obs-all_seed-0", "obs-all_seed-1", "obs-none_seed-0", "obs-none_seed-1"]
    for run in runs:
        checkpoint = load_checkpoint(root / "train" / run)
        assert checkpoint["finished"] and checkpoint["choices"]["ppo"] == "fast"
        assert checkpoint["config"]["seed"] == int(run[-1]) and checkpoint["obs"] == run.split("_")[0][4:]
    for name in ("baseline_none", "best_none", "baseline_all", "best_all"):
        assert (root / "policies" / f"{name}.pt").is_file()
    for experiment in range(1, 7):
        loops = ["open", "closed"] if experiment <= 3 else ["open"]
        for loop in loops:
            assert (root / "lab" / f"experiment-{experiment}" / loop / "recording.npz").is_file()
    for name in ("report.md", "report.json", "figures/learning_curves.png", "figures/iqm_intervals.png"):
        assert (root / name).is_file(), name
    for stage in ("train", "evaluate", "lab", "report"):
        assert json.loads((root / "stages" / f"{stage}.json").read_text())["wall_s"] > 0


def test_evaluation_stands_on_the_paper_env(smoke):
    root, _ = smoke
    metrics = json.loads((root / "train" / "obs-all_seed-0" / "evaluation" / "metrics.json").read_text())
    assert metrics["env_eval"]["crash_radius"] == 10.0 and metrics["env_eval"]["max_distance"] == 1000.0
    assert metrics["env_eval"]["reward"] == "paper" and metrics["env_eval"]["illumination"] is True
    assert metrics["env_eval"]["max_steps"] == 150  # the smoke scale's short episodes


def test_runs_trained_in_the_lab_loop_are_evaluated_without_it_and_the_report_reads_what_they_were(tmp_path):
    from inspection.report import write_report

    out = reproduce("scale=smoke", "seeds=1", "observations=[none]", "stages=[train,evaluate,report]",
                    "scale.train.total_steps=256", "scale.evaluate.episodes=2", "scale.evaluate.max_steps=20",
                    'train_overrides=["lab_noise=closed_loop","ppo.batch_size=256","ppo.minibatch_size=128"]',
                    "progress=false", cwd=tmp_path)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    root = tmp_path / "outputs" / "reproduce" / "smoke"
    run = root / "train" / "obs-none_seed-0"
    assert load_checkpoint(run)["choices"]["lab_noise"] == "closed_loop"  # trained in the lab's loop
    metrics_file = run / "evaluation" / "metrics.json"
    metrics = json.loads(metrics_file.read_text())
    assert metrics["lab_noise_eval"] is None, metrics["lab_noise_eval"]  # Table 3 in the paper's env: no lab noise
    assert metrics["env_eval"]["crash_radius"] == 10.0 and metrics["seed_eval"] == 2024
    assert ("Every run evaluated in the paper's env (crash radius 10 m, bounds 1000 m, 20-step episodes, illumination "
            "on, the paper's reward formula, no lab noise) from seed 2024, RTA off and on") in (root / "report.md").read_text()
    # an evaluation stamped by a version that kept each run's lab noise is redone on a relaunch
    stamp = json.loads((root / "stages" / "evaluate.json").read_text())
    for key in ("env", "lab_noise"):
        stamp["inputs"].pop(key, None)
    (root / "stages" / "evaluate.json").write_text(json.dumps(stamp))
    again = reproduce("scale=smoke", "seeds=1", "observations=[none]", "stages=[evaluate]", "scale.evaluate.episodes=2",
                      "scale.evaluate.max_steps=20", "progress=false", cwd=tmp_path)
    assert again.returncode == 0 and "evaluation is up to date" not in again.stdout + again.stderr, again.stderr[-3000:]
    # the report states what metrics.json says, not what the reproduction meant to do
    metrics["lab_noise_eval"] = {"_target_": "inspection.lab.in_the_loop.LabInTheLoop", "seed": None}
    metrics_file.write_text(json.dumps(metrics))
    report = write_report(root, bootstrap_reps=100).read_text()
    assert "Every run evaluated in an env other than the paper's (" in report and "lab noise LabInTheLoop)" in report
    assert "the paper's env (" not in report


def test_table3_is_recomputed_from_the_episodes(smoke):
    root, _ = smoke
    report = (root / "report.md").read_text()
    rows = table_rows(report, "## Table 3")
    assert len(rows) == 8  # four NNCs, RTA off and on
    # the selection, redone: best = highest mean reward (RTA off), baseline = the other of two runs
    for variant in ("none", "all"):
        rewards = {seed: episode_means(root / "train" / f"obs-{variant}_seed-{seed}", "off")["reward"].mean()
                   for seed in (0, 1)}
        best = max(rewards, key=rewards.get)
        assert [r[1] for r in rows if r[0] == f"best {variant}"] == [f"obs-{variant}_seed-{best}"] * 2
        assert [r[1] for r in rows if r[0] == f"baseline {variant}"] == [f"obs-{variant}_seed-{1 - best}"] * 2
    for nnc, run, rta, n_p, delta_v, success, reward, *paper in rows:
        values = episode_means(root / "train" / run, rta)
        assert n_p == f"{values['num_inspected'].mean():.3g} ± {values['num_inspected'].std():.3g}"
        assert delta_v == f"{values['delta_v'].mean():.3g} ± {values['delta_v'].std():.3g}"
        assert success == f"{100 * values['success'].mean():.0f} %"
        assert reward == f"{values['reward'].mean():.3g} ± {values['reward'].std():.3g}"
        # the paper's Table 3 beside the RTA-off rows
        expected = {"baseline none": "2.5 ± 3.73", "best none": "5.83 ± 0.93", "baseline all": "7.56 ± 1.3",
                    "best all": "8.61 ± 1.13"}[nnc]
        assert paper[3] == (expected if rta == "off" else "")


def test_across_seed_iqm_and_intervals_are_recomputed(smoke):
    root, _ = smoke
    rows = table_rows((root / "report.md").read_text(), "## Across seeds")
    assert [(r[0], r[1], r[2]) for r in rows] == [("obs none", "off", "2"), ("obs none", "on", "2"),
                                                   ("obs all", "off", "2"), ("obs all", "on", "2")]
    for variant, rta, _, *cells in rows:
        runs = [root / "train" / f"obs-{variant[4:]}_seed-{seed}" for seed in (0, 1)]
        for key, cell in zip(("reward", "num_inspected", "delta_v", "success"), cells):
            per_run = np.array([episode_means(run, rta)[key].mean() for run in runs])
            match = re.fullmatch(r"([-\d.e+]+)( %)? \[([-\d.e+]+), ([-\d.e+]+)\]", cell)
            assert match, cell
            scale = 100 if key == "success" else 1
            iqm, low, high = (float(match.group(i)) / scale for i in (1, 3, 4))
            expected = trim_mean(per_run, 0.25)  # the IQM: the mean of the middle 50 % of runs
            assert iqm == pytest.approx(expected, rel=5e-3, abs=0.006 if key == "success" else 1e-9)
            # a bootstrap interval of the IQM of two runs lies within them
            # (three significant digits printed)
            slack = 5e-3 * np.abs(per_run).max() + (0.006 if key == "success" else 1e-9)
            assert per_run.min() - slack <= low <= iqm + slack and iqm - slack <= high <= per_run.max() + slack
    data = json.loads((root / "report.json").read_text())
    assert data["across_seeds"]["obs all, RTA off"]["runs"] == 2


def test_lab_table_matches_the_recordings(smoke):
    root, _ = smoke
    rows = table_rows((root / "report.md").read_text(), "## The lab")
    assert [(r[0], r[1]) for r in rows] == [("1", "open"), ("1", "closed"), ("2", "open"), ("2", "closed"),
                                            ("3", "open"), ("3", "closed"), ("4", "open"), ("5", "open"), ("6", "open")]
    for experiment, loop, controller, points, delta_v, min_distance, *_ in rows:
        config = yaml.safe_load((ROOT / "conf" / "experiment" / f"{experiment}.yaml").read_text())
        assert controller == (config["policy"] or config["controller"]).replace("_", " ")
        recording = np.load(root / "lab" / f"experiment-{experiment}" / loop / "recording.npz")
        assert int(points) == int(recording["num_inspected"][-1])
        assert float(delta_v) == pytest.approx(float(recording["delta_v"][-1]), rel=5e-3)
        distance = np.linalg.norm(recording["simulated_state"][:, :3], axis=-1).min()
        assert float(min_distance) == pytest.approx(distance, rel=5e-3)
    # the lab flew this reproduction's NNCs
    summary = json.loads((root / "lab" / "experiment-1" / "open" / "summary.json").read_text())
    selected = yaml.safe_load((root / "policies" / "selected.yaml").read_text())
    assert summary["policy"] == "baseline_none"
    assert Path(summary["policy_path"]) == (root / "policies" / selected["baseline_none"]["path"]).resolve()


def test_learning_curves_are_the_mean_over_seeds(smoke):
    root, _ = smoke
    data = json.loads((root / "report.json").read_text())["learning_curves"]["all"]["reward"]
    curves = []
    for seed in (0, 1):
        events = [f for f in (root / "train" / f"obs-all_seed-{seed}").glob("events.out.tfevents.*")
                  if not f.name.endswith(".evaluation")]
        accumulator = EventAccumulator(str(events[0]), size_guidance={"scalars": 0})
        accumulator.Reload()
        points = accumulator.Scalars("episode/reward")
        curves.append(([p.step for p in points], [p.value for p in points]))
    step = np.array(data["step"])
    expected = np.mean([np.interp(step, s, v) for s, v in curves], axis=0)
    np.testing.assert_allclose(data["mean"], expected, rtol=1e-6)
    assert np.all(np.array(data["low"]) <= expected + 1e-9) and np.all(expected <= np.array(data["high"]) + 1e-9)
    # and in TensorBoard, with a margin chart
    accumulator = EventAccumulator(str(root / "tensorboard" / "obs-all"), size_guidance={"scalars": 0})
    accumulator.Reload()
    tb = accumulator.Scalars("learning/reward/mean")
    np.testing.assert_allclose([p.value for p in tb], expected, rtol=1e-5)


def test_a_relaunch_goes_on_and_redoes_nothing(smoke):
    root, _ = smoke
    cwd = root.parents[2]
    lab_mtime = (root / "lab" / "experiment-2" / "summary.json").stat().st_mtime
    out = reproduce("scale=smoke", "progress=false", cwd=cwd)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    text = out.stdout + out.stderr
    # smoke trains each variant's seeds as one population (scale.train.population): two finished jobs
    assert text.count("is finished") == 2 and "skipped" in text
    assert {p.parent.parent.name for p in (root / "train").glob("*/checkpoints/population.pt")} == \
        {"population_obs-none", "population_obs-all"}
    assert "evaluation is up to date" in text
    assert (root / "lab" / "experiment-2" / "summary.json").stat().st_mtime == lab_mtime


def test_bad_settings_are_refused_before_anything_runs(tmp_path):
    for override, message in (("seeds=0", "seeds must be >= 1, got 0"),
                              ("stages=[train,fly]", "stages must list some of"),
                              ("launcher=cloud", "Invalid value 'cloud', expected one of [basic, local2"),
                              ("observations=[some]", "observations must list some of"),
                              ("observations=[]", "observations=[] trains no single deputy, and the scale has no teams"),
                              ("train_overrides=[oops]", "train_overrides must be a list of key=value overrides")):
        out = reproduce("scale=smoke", override, cwd=tmp_path)
        assert out.returncode != 0 and message in out.stderr, (override, out.stderr[-2000:])
    assert not (tmp_path / "outputs" / "reproduce" / "smoke" / "train").exists()


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads process states from /proc")
@pytest.mark.parametrize("study, run_name", [(("scale=smoke", "observations=[none]"), "train/obs-none_seed-0"),
                                             (("scale=team_smoke", "scale.teams.sizes=[1]"), "teams/team-1_seed-0")])
def test_a_killed_reproduction_takes_its_training_jobs_with_it_and_one_relaunch_finishes(tmp_path, study, run_name):
    # local2: the job trains in a joblib worker, a grandchild of the reproduction; 16 iterations of about a second
    args = (*study, "seeds=1", "stages=[train,evaluate,report]", "launcher=local2",
            "scale.train.total_steps=32768", 'train_overrides=["train.checkpoint_every=1"]', "scale.evaluate.episodes=2",
            "scale.evaluate.max_steps=20", "progress=false")
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    launched = time.monotonic()
    first = subprocess.Popen([sys.executable, "-m", "inspection.reproduce", *args], cwd=tmp_path, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    root = tmp_path / "outputs" / "reproduce" / study[0].removeprefix("scale=")
    run = root / run_name
    clock = root / "stages" / "train.running.json"
    deadline = time.monotonic() + 240

    def ticked() -> bool:  # the stage clock has written a record past its start
        with contextlib.suppress(OSError, ValueError):
            return json.loads(clock.read_text())["launch_s"] > 0
        return False

    try:
        while not (run / "checkpoints" / "last.pt").is_file() or not ticked():  # training, its first iteration written
            assert first.poll() is None, f"the reproduction ended (exit {first.returncode}) before its training did"
            assert time.monotonic() < deadline, "no checkpoint after 240 s"
            time.sleep(0.1)
        trainer = int((run / ".lock").read_text())
    finally:
        first.kill()  # SIGKILL: no handler, no finally block of its own runs
        first.wait()
    lifetime = time.monotonic() - launched
    assert trainer != first.pid
    # the killed launch's training time is on record, no more than it lived
    killed_s = json.loads(clock.read_text())["launch_s"]
    assert 0 < killed_s < lifetime
    deadline = time.monotonic() + 5
    while _alive(trainer) and time.monotonic() < deadline:
        time.sleep(0.05)
    outlived = _alive(trainer)
    out = reproduce(*args, cwd=tmp_path)  # one relaunch
    assert out.returncode == 0 and "RunInUse" not in out.stderr, out.stdout[-3000:] + out.stderr[-3000:]
    assert (root / "report.md").is_file() and load_checkpoint(run)["finished"]
    assert not outlived, f"the training job (pid {trainer}) outlived the reproduction killed with SIGKILL"
    # the stage's wall time counts both launches: the killed one to its last tick, then the relaunch's
    stamp = json.loads((root / "stages" / "train.json").read_text())
    assert stamp["total_wall_s"] == pytest.approx(killed_s + stamp["wall_s"], abs=1e-6)
    assert not clock.exists()
    report = json.loads((root / "report.json").read_text())
    assert report["stage_wall_s"]["train"] == pytest.approx(stamp["total_wall_s"])


def test_a_second_reproduction_into_the_same_folder_is_refused(smoke):
    from inspection.runs import lock_run

    root, _ = smoke
    with lock_run(root):  # as a live reproduction holds it
        out = reproduce("scale=smoke", "progress=false", cwd=root.parents[2])
    assert out.returncode != 0 and "is in use by another process" in out.stderr


def wall_benchmark(*args, cwd, **popen):
    """``python benchmarks/reproduce_wall.py <args>`` (the reproduction's wall time in calibrations)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    command = [sys.executable, str(ROOT / "benchmarks" / "reproduce_wall.py"), *args]
    if popen:
        return subprocess.Popen(command, cwd=cwd, env=env, **popen)
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads process states from /proc")
def test_the_wall_time_benchmark_spans_a_killed_launch_in_calibrations(tmp_path):
    root, out = tmp_path / "root", tmp_path / "wall.json"
    args = ("--scale", "smoke", "--root", str(root), "--calibration-steps", "4096", "--out", str(out), "seeds=1",
            "observations=[none]", "stages=[train]", "scale.train.total_steps=32768",
            'train_overrides=["train.checkpoint_every=1"]', "progress=false")
    scales = str(sorted(path.stem for path in (ROOT / "conf" / "scale").glob("*.yaml")))  # fast, paper, smoke, ...
    assert "'smoke'" in scales and "'fast'" in scales
    for bad, message in ((("--scale", "huge"), f"--scale must be one of {scales}, got 'huge'"),
                         (("--root", str(root), "root=elsewhere"), "give the scale and the root as --scale and --root")):
        refused = wall_benchmark(*bad, cwd=tmp_path)
        assert refused.returncode != 0 and message in refused.stderr, refused.stderr[-2000:]
    assert not root.exists(), "a refused benchmark must not start anything"

    first = wall_benchmark(*args, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    clock = root / "stages" / "train.running.json"
    deadline = time.monotonic() + 300
    try:
        while True:  # the reproduction's training has ticked: the first launch is inside the reproduction
            with contextlib.suppress(OSError, ValueError):
                if json.loads(clock.read_text())["launch_s"] > 0:
                    break
            assert first.poll() is None, f"the benchmark ended (exit {first.returncode}) before the training did"
            assert time.monotonic() < deadline, "no training after 300 s"
            time.sleep(0.1)
    finally:
        first.kill()  # SIGKILL: the reproduction's guard takes it and its jobs down
        first.wait()
    killed_s = json.loads(clock.read_text())["launch_s"]
    first_launch = json.loads((root / "wall_launches.json").read_text())["launches"]
    assert len(first_launch) == 1 and first_launch[0]["calibration_before_s"] > 0 and "ended" not in first_launch[0]

    other = wall_benchmark(*args[:5], "8192", *args[6:], cwd=tmp_path)  # another calibration on the same root
    assert other.returncode != 0 and "wall_launches.json" in other.stderr and "8192" in other.stderr, other.stderr

    tick = time.monotonic()
    done = wall_benchmark(*args, cwd=tmp_path)
    relaunch_s = time.monotonic() - tick
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    data = json.loads(out.read_text())
    stamp = json.loads((root / "stages" / "train.json").read_text())
    launches = data["launches"]
    assert len(launches) == 2 and "calibration_after_s" not in launches[0]
    assert 0 < launches[1]["launch_s"] < relaunch_s
    calibrations = [launches[0]["calibration_before_s"], launches[1]["calibration_before_s"],
                    launches[1]["calibration_after_s"]]
    assert min(calibrations) > 0 and sum(calibrations) < relaunch_s + first_launch[0]["calibration_before_s"]
    # the training's time over both launches, the killed one to its last tick, and that in mean calibrations
    assert data["stage_wall_s"] == {"train": pytest.approx(killed_s + stamp["wall_s"], abs=0.06)}
    assert data["total_wall_s"] == pytest.approx(stamp["total_wall_s"], abs=0.06)
    assert data["total_in_calibrations"] == pytest.approx(stamp["total_wall_s"] / np.mean(calibrations), abs=0.06)


def _reproduce_config(*overrides):
    from hydra import compose, initialize_config_dir

    from inspection import CONFIG_DIR, reproduce as entry

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return entry.validate(compose("reproduce", overrides=list(overrides)))


def test_the_seeds_split_into_equal_populations_of_at_most_the_scale_size(tmp_path):
    from inspection.reproduce import population_layout

    for seeds, size, expected in ((10, 5, (5, [0, 5])), (10, None, (10, [0])), (10, 4, (2, [0, 2, 4, 6, 8])),
                                  (3, 5, (3, [0])), (7, 5, (1, list(range(7)))), (12, 5, (4, [0, 4, 8])),
                                  (1, 5, (1, [0]))):
        cfg = _reproduce_config("scale=fast", f"seeds={seeds}", f"scale.train.population_size={size or 'null'}")
        layout = population_layout(cfg)
        assert layout == expected, (seeds, size, layout)
        assert seeds % layout[0] == 0 and layout[0] <= min(size or seeds, seeds)  # equal, within the cap
        assert all(seeds % d or d <= layout[0] for d in range(1, min(size or seeds, seeds) + 1))  # the largest such
    refused = reproduce("scale=fast", "scale.train.population_size=0", cwd=tmp_path)
    assert refused.returncode != 0 and "scale.train.population_size must be >= 1 and <= 256, got 0" in refused.stderr, refused.stderr[-2000:]


def test_a_root_trained_in_another_population_layout_is_refused(tmp_path):
    from inspection.reproduce import ReproduceError, stage_train, train_command

    cfg = _reproduce_config("scale=fast", f"root={tmp_path}", "scale.train.population_size=5")
    command = train_command(tmp_path, cfg)
    assert "seed=0,5" in command and "train.population=5" in command
    assert "hydra.sweep.subdir=population_obs-${obs.variant}_seed-${seed}" in command
    # seven seeds have no divisor from 2 to 5: separate runs
    seven = train_command(tmp_path, _reproduce_config("scale=fast", f"root={tmp_path}", "seeds=7",
                                                      "scale.train.population_size=5"))
    assert "seed=range(0,7)" in seven and not any(o.startswith("train.population=") for o in seven)
    (tmp_path / "train" / "population_obs-all" / "checkpoints").mkdir(parents=True)
    (tmp_path / "train" / "population_obs-all" / "checkpoints" / "population.pt").write_bytes(b"")
    with pytest.raises(ReproduceError, match=r"holds the populations \['population_obs-all'\].*population_size=5"):
        stage_train(tmp_path, cfg)


def test_populations_of_part_of_the_seeds_train_every_member_into_its_run_folder(tmp_path):
    out = reproduce("scale=smoke", "seeds=4", "scale.train.population_size=2", "stages=[train]", "progress=false",
                    cwd=tmp_path)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    train = tmp_path / "outputs" / "reproduce" / "smoke" / "train"
    jobs = sorted(p.name for p in train.glob("population_obs-*") if (p / "checkpoints" / "population.pt").is_file())
    assert jobs == [f"population_obs-{obs}_seed-{first}" for obs in ("all", "none") for first in (0, 2)]
    for obs in ("none", "all"):
        for seed in range(4):
            checkpoint = load_checkpoint(train / f"obs-{obs}_seed-{seed}")
            assert checkpoint["finished"] and checkpoint["config"]["seed"] == seed and checkpoint["obs"] == obs


def test_a_stage_stopped_by_a_signal_is_a_stop_not_a_failure():
    """A training stage ended by Ctrl-C or a scheduler (exit status 75, its checkpoints written) stops the
    reproduction with one line that says how to go on and the same status; another failure stays an error."""
    import sys

    from inspection import reproduce, runs

    with pytest.raises(runs.Stopped) as stop:
        reproduce.launch([sys.executable, "-c", f"import sys; sys.exit({runs.STOPPED_STATUS})"])
    assert stop.value.status == runs.STOPPED_STATUS and "go on with: python" in stop.value.line
    assert "\n" not in stop.value.line
    with pytest.raises(RuntimeError, match="failed \\(exit 3\\)"):
        reproduce.launch([sys.executable, "-c", "import sys; sys.exit(3)"])


# ------------------------------------------------------------------ a scale with teams (scale.teams)
def team_study(root, *args):
    """``scale=team_smoke`` (teams of 1 and 2, no single deputy) into ``root``, as a user runs it."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CI": "1"}
    return subprocess.run([sys.executable, "-m", "inspection.reproduce", "scale=team_smoke", f"root={root}",
                           "scale.teams.rta_settings=[off,centralized]", *args], cwd=root.parent, env=env,
                          capture_output=True, text=True, timeout=900)


def test_the_team_smoke_study_reports_every_team_size_and_a_relaunch_trains_nothing_again(tmp_path):
    root = tmp_path / "study"
    first = team_study(root)
    assert first.returncode == 0, first.stderr[-3000:]
    report = (root / "report.md").read_text()
    for size, algorithm in ((1, "ippo"), (2, "mappo")):
        for setting in ("off", "centralized"):
            assert f"| {size} | {algorithm} | shared | {setting} | 2 |" in report
    assert '"commit"' in report and '"command"' in report  # stamped
    assert "## Table 3" not in report and not (root / "train").exists() and not (root / "lab").exists()
    checkpoint = root / "teams" / "team-2_seed-1" / "checkpoints" / "last.pt"
    written = checkpoint.stat().st_mtime_ns
    # a killed run (a folder without a finished checkpoint) is trained again; finished ones are skipped
    (root / "teams" / "team-1_seed-0" / "checkpoints" / "last.pt").unlink()
    again = team_study(root, "stages=[train,report]")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "team of 2: every seed is trained, skipped" in again.stderr + again.stdout
    assert checkpoint.stat().st_mtime_ns == written
    assert (root / "teams" / "team-1_seed-0" / "checkpoints" / "last.pt").is_file()


def test_a_relaunch_goes_on_with_a_stopped_team_training_from_its_checkpoint(tmp_path):
    """A team run stopped after its first of two iterations (as if killed) is resumed by the relaunch, not trained
    again: its events hold both iterations once, and the budget is the study's."""
    from inspection.team.checkpoint import load_team_checkpoint

    root = tmp_path / "study"
    small = ["scale.teams.sizes=[2]", "seeds=1", "scale.train.total_steps=4096", "stages=[train]"]
    overrides = ",".join(f"'{o}'" for o in ("ppo.num_envs=16", "ppo.batch_size=2048", "ppo.minibatch_size=1024",
                                               "ppo.epochs=1", "train.eval_episodes=0"))
    stop = "'train.stop_after_iterations=1','train.checkpoint_every=1'"
    stopped = team_study(root, *small, f"scale.train.overrides=[{overrides},{stop}]")
    assert stopped.returncode != 0 and "without a finished checkpoint" in stopped.stderr
    run = root / "teams" / "team-2_seed-0"
    assert load_team_checkpoint(run)["collected_steps"] == 2048
    again = team_study(root, *small, f"scale.train.overrides=[{overrides}]")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resuming" in again.stdout + again.stderr
    checkpoint = load_team_checkpoint(run)
    assert checkpoint["finished"] and (checkpoint["collected_steps"], checkpoint["iteration"]) == (4096, 2)
    events = EventAccumulator(str(run))
    events.Reload()
    assert [e.step for e in events.Scalars("train/kl")] == [2048, 4096]


def test_a_bad_team_setting_is_one_line_before_anything_runs(tmp_path):
    result = team_study(tmp_path / "study", "scale.teams.sizes=[1,9]")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["error: scale.teams.sizes must list distinct integers in [1, 8], got [1, 9]"]
    assert not (tmp_path / "study" / "train").exists() and not (tmp_path / "study" / "teams").exists()


def test_a_scale_without_teams_has_the_single_deputy_inputs_and_teams_add_theirs(tmp_path):
    """The stamps' inputs of a scale without teams are the single deputy's alone (a root stamped before teams
    existed is not redone); teams add a key each and leave the single deputy's command as it is."""
    from inspection.reproduce import stage_inputs

    teams = ("scale.teams.sizes=[1,3]", "scale.teams.rta_settings=[off]")
    for scale in ("smoke", "fast", "paper"):
        alone = _reproduce_config(f"scale={scale}", f"root={tmp_path}")
        both = _reproduce_config(f"scale={scale}", f"root={tmp_path}", *teams)
        train, evaluate = (stage_inputs(tmp_path, alone, stage) for stage in ("train", "evaluate"))
        assert list(train) == ["command"] and "team_checkpoints" not in evaluate
        with_teams = stage_inputs(tmp_path, both, "train")
        assert with_teams["command"] == train["command"]
        assert "team=1,3" in with_teams["teams"] and f"seed=range(0,{alone.seeds})" in with_teams["teams"]
        assert stage_inputs(tmp_path, both, "evaluate") == {**evaluate, "rta_settings": ["off"], "team_checkpoints": {
            f"team-{m}_seed-{s}": "missing" for m in (1, 3) for s in range(alone.seeds)}}


def test_a_scale_with_teams_and_one_deputy_reports_both(tmp_path):
    root = tmp_path / "study"
    out = team_study(root, "scale.observations=[none]", "seeds=1", "scale.teams.sizes=[1]", "stages=[train,evaluate,report]",
                     "scale.evaluate.episodes=2", "scale.evaluate.max_steps=20", "progress=false")
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    report = (root / "report.md").read_text()
    assert "## Table 3" in report and "## Teams of [1] deputies" in report
    assert "| 1 | ippo | shared | off | 1 |" in report and "| 1 | ippo | shared | centralized | 1 |" in report
    single = table_rows(report, "## Table 3")
    assert {(r[0], r[1], r[2]) for r in single} == {(nnc, "obs-none_seed-0", rta) for nnc in ("baseline none", "best none")
                                                    for rta in ("off", "on")}
    assert (root / "policies" / "selected.yaml").is_file() and (root / "teams" / "team-1_seed-0" / "team_evaluation").is_dir()
