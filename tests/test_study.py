"""The learning study (``scale.ways``) through the reproduction's entry point at scale=learn_smoke, its report's
numbers recomputed here from each run's own evaluation files and event files; the steps to 90 % success against a
hand-built events file."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from inspection.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
WAYS = ("env", "replace", "layer", "lagrangian", "sac_layer", "td3_env")  # conf/scale/learn_smoke.yaml
SEEDS = 4  # conf/scale/learn_smoke.yaml


def reproduce(*args, cwd):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "inspection.reproduce", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def iqm(values) -> float:
    """The interquartile mean written out: the mean of what is left after dropping the lowest and the highest
    floor(n / 4) values (scipy's trim_mean(., 0.25), rliable's IQM)."""
    values = np.sort(np.asarray(values, dtype=np.float64))
    cut = len(values) // 4
    return float(values[cut:len(values) - cut].mean())


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("cwd")
    out = reproduce("scale=learn_smoke", "progress=false", cwd=cwd)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    root = cwd / "outputs" / "reproduce" / "learn_smoke"
    return root, json.loads((root / "report.json").read_text())["study"], (root / "report.md").read_text()


def run_folder(root: Path, way: str, seed: int) -> Path:
    return root / "train" / f"obs-none_way-{way}_seed-{seed}"


def cell(study: dict, way: str, rta: str) -> dict:
    return next(c for c in study["cells"] if (c["obs"], c["way"], c["test_filter"]) == ("none", way, rta))


@pytest.mark.integration
def test_each_way_trains_with_its_own_filter_and_is_evaluated_with_the_filter_off_and_on(study):
    root, data, _ = study
    for way in WAYS:
        for seed in range(SEEDS):
            run = run_folder(root, way, seed)
            config = load_checkpoint(run)["config"]
            learner, _, learn = way.rpartition("_")  # sac_layer: SAC with learn=layer
            assert (config["learn"]["learner"], config["learn"]["way"]) == (learner or "ppo", learn), way
            assert config["seed"] == seed
            # lagrangian learns without the filter, the others through it; every run logs its violations
            assert config["transforms"]["rta"]["enabled"] is (way != "lagrangian"), (way, config["transforms"]["rta"])
            assert config["env"]["costs"] is True
            metrics = json.loads((run / "evaluation" / "metrics.json").read_text())
            assert set(metrics["results"]) == {"off", "on"}
            assert metrics["env_eval"]["costs"] is True
    assert not (root / "lab").exists(), "the study has no lab stage"


@pytest.mark.integration
def test_the_report_cells_are_the_iqm_of_the_runs_own_evaluations(study):
    root, data, markdown = study
    for way, rta in (("lagrangian", "off"), ("replace", "on")):
        runs = [json.loads((run_folder(root, way, s) / "evaluation" / "metrics.json").read_text())["results"][rta]
                for s in range(SEEDS)]
        got = cell(data, way, rta)
        for key in ("return", "delta_v", "violations"):
            expected = iqm([r[key] for r in runs])
            assert got[key]["iqm"] == pytest.approx(expected, rel=1e-9, abs=1e-12), (way, rta, key)
            assert got[key]["low"] <= got[key]["iqm"] <= got[key]["high"]
        trained = "off" if way == "lagrangian" else "on"
        assert f"| none | {way} | {trained} | {rta} | {SEEDS} | {iqm([r['return'] for r in runs]):.3g} [" in markdown
        # interventions per episode: each episode's intervention rate times its length, from episodes.csv
        per_run = []
        for s in range(SEEDS):
            lines = (run_folder(root, way, s) / "evaluation" / "episodes.csv").read_text().splitlines()
            header = lines[0].split(",")
            rows = [dict(zip(header, line.split(","))) for line in lines[1:]]
            per_run.append(np.mean([float(r["rta_intervention_rate"]) * float(r["length"]) for r in rows
                                    if r["rta"] == rta]))
        assert got["interventions"]["iqm"] == pytest.approx(iqm(per_run), rel=1e-9, abs=1e-12)


@pytest.mark.integration
def test_the_filter_at_test_time_removes_the_violations_the_unfiltered_policy_makes(study):
    root, data, _ = study
    for way in WAYS:
        for seed in range(SEEDS):
            results = json.loads((run_folder(root, way, seed) / "evaluation" / "metrics.json").read_text())["results"]
            assert results["on"]["violations"] == 0, (way, seed)
            assert 0 <= results["off"]["violations"] <= results["off"]["length"]
    off = [json.loads((run_folder(root, "lagrangian", s) / "evaluation" / "metrics.json").read_text())["results"]["off"]
           for s in range(SEEDS)]
    assert max(r["violations"] for r in off) > 0, "barely trained and without the filter, some rows are violated"
    assert cell(data, "lagrangian", "off")["violations"]["iqm"] > 0 == cell(data, "lagrangian", "on")["violations"]["iqm"]


@pytest.mark.integration
def test_training_violations_and_curves_come_from_the_runs_event_files(study):
    root, data, markdown = study
    for row in data["training"]:
        totals = []
        for seed in range(SEEDS):
            events = next(p for p in run_folder(root, row["way"], seed).glob("events.out.tfevents.*")
                          if ".evaluation" not in p.name)
            accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
            accumulator.Reload()
            totals.append(sum(e.value for e in accumulator.Scalars("train/violating_steps")))
            assert max(e.value for e in accumulator.Scalars("episode/success")) < 0.9  # barely trained
        assert row["violating_steps"]["iqm"] == pytest.approx(iqm(totals)), row["way"]
        assert row["reached"] == 0 and row["steps_to_success"] is None
        assert f"| none | {row['way']} | {SEEDS} | 0 of {SEEDS} | not reached |" in markdown
    assert (root / "figures" / "learning_by_way.png").stat().st_size > 10_000
    for way in WAYS:  # TensorBoard: a run per obs and way
        assert list((root / "tensorboard" / f"obs-none_way-{way}").glob("events.out.tfevents.*")), way


@pytest.mark.integration
def test_a_relaunch_redoes_nothing(study):
    root, _, _ = study
    before = {p: p.stat().st_mtime for p in (root / "train").glob("*/checkpoints/last.pt")}
    assert len(before) == len(WAYS) * SEEDS
    out = reproduce("scale=learn_smoke", "progress=false", "stages=[train,evaluate]", cwd=root.parents[2])
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "evaluation is up to date" in out.stdout + out.stderr
    assert {p: p.stat().st_mtime for p in before} == before


@pytest.mark.integration
def test_an_unknown_way_is_refused_before_anything_runs(tmp_path):
    out = reproduce("scale=learn_smoke", "scale.ways=[env,shield]", cwd=tmp_path)
    assert out.returncode == 2 and "ways must list some of" in out.stderr and "shield" in out.stderr, out.stderr[-2000:]
    assert not (tmp_path / "outputs").exists()


def test_steps_to_90_percent_success_against_a_hand_built_events_file(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from inspection.report import read_curves
    from inspection.study import SUCCESS_TAG, steps_to_success

    written = {"reached": [(512, 0.2), (1024, 0.89), (1536, 0.9), (2048, 0.5), (2560, 0.97)],
               "never": [(512, 0.1), (1024, 0.899), (1536, 0.3)]}
    for name, points in written.items():
        writer = SummaryWriter(str(tmp_path / name))
        for step, value in points:
            writer.add_scalar(SUCCESS_TAG, value, step)
        writer.close()
    # 0.9 itself counts (float32 in the file: 0.9 reads back as 0.8999999762, so the level is compared in float32)
    assert steps_to_success(read_curves(tmp_path / "reached", [SUCCESS_TAG])[SUCCESS_TAG]) == 1536
    assert steps_to_success(read_curves(tmp_path / "never", [SUCCESS_TAG])[SUCCESS_TAG]) is None
    assert steps_to_success(None) is None


def test_a_way_has_one_colour_in_every_panel_of_the_learning_figure():
    """A way that lacks a curve in one panel (no filtered training episode ended) keeps its colour in the others."""
    from inspection.study import CURVES, VIOLATING_TAG, learning_by_way

    band = {"step": np.arange(3.0), "mean": np.ones(3), "low": np.zeros(3), "high": np.full(3, 2.0), "runs": 5}
    curves = {("none", "env"): {VIOLATING_TAG: band}, ("none", "lagrangian"): {tag: band for tag, _ in CURVES}}
    figure = learning_by_way(curves)
    colours = {}
    for ax in figure.axes:
        for line in ax.get_lines():
            if line.get_label().startswith(("env", "lagrangian")):
                colours.setdefault(line.get_label().split()[0], set()).add(line.get_color())
    assert len(colours["lagrangian"]) == 1 and len(colours["env"]) == 1 and colours["env"] != colours["lagrangian"]
