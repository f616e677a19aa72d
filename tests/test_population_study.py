"""benchmarks/population_study.py: how its results file compares a population arm with the separate runs."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def study():
    sys.path.insert(0, str(BENCHMARKS))  # it imports its neighbours
    spec = importlib.util.spec_from_file_location("population_study_under_test", BENCHMARKS / "population_study.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def arm(wall: float, calibrations: tuple, intervals: dict) -> dict:
    return {"wall_s": wall, "calibration_s": dict(zip(("before", "after"), calibrations)),
            "iqm": {label: {"iqm": 0.5 * (low + high), "low": low, "high": high}
                    for label, (low, high) in intervals.items()}}


INTERVALS = {"reward": (8.0, 9.0), "n_p": (97.0, 99.0), "ΔV (m/s)": (8.0, 9.0), "success": (0.9, 1.0)}


def test_intervals_that_touch_overlap_and_disjoint_ones_do_not(study):
    separate = arm(6000.0, (50.0, 70.0), INTERVALS)
    population = arm(4000.0, (20.0, 20.0), {**INTERVALS, "reward": (9.0, 9.5), "n_p": (99.5, 99.9),
                                           "ΔV (m/s)": (6.0, 7.9)})
    row = study.compare(separate, population)
    assert row["intervals_overlap"] == {"reward": True, "n_p": False, "ΔV (m/s)": False, "success": True}
    assert row["speedup_wall"] == pytest.approx(1.5)
    # in calibrations: 6000 / 60 = 100 against 4000 / 20 = 200
    assert row["speedup_wall_calibrated"] == pytest.approx(0.5)


def test_an_arm_added_to_a_stored_study_is_compared_with_its_separate_runs(study, tmp_path):
    """An arm run later (another --root) joins the arms the committed file holds, and each population arm gets
    its own comparison."""
    settings = {"steps": 100, "seeds": 2, "episodes": 3, "calibration_steps": 10}
    out = tmp_path / "study.json"
    out.write_text(json.dumps({**settings, "arms": {"separate": arm(600.0, (10.0, 10.0), INTERVALS),
                                                    "populations": arm(500.0, (10.0, 10.0), INTERVALS)}}))
    root = tmp_path / "root"
    (root / "one_population").mkdir(parents=True)
    (root / "one_population" / "arm.json").write_text(json.dumps(arm(300.0, (10.0, 10.0), INTERVALS)))
    done = study.arms_done(root, out, settings)
    assert sorted(done) == ["one_population", "populations", "separate"]
    assert done["one_population"]["where"] == str(root / "one_population" / "arm.json")
    assert study.compare(done["separate"], done["one_population"])["speedup_wall"] == pytest.approx(2.0)
    # a file of other settings is not this study's
    assert study.arms_done(tmp_path / "elsewhere", out, {**settings, "steps": 200}) == {}
