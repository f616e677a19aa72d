"""benchmarks/before_after.py's comparisons, which decide "identical": one float's last bit, one array element, one
TensorBoard value must each show, and what only looks different (``1.0`` against ``1``, NaN against NaN, the
folders' own paths, wall-clock timings) must not. The script itself runs two commits for minutes: not tested here."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
from torch.utils.tensorboard import SummaryWriter

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("before_after", ROOT / "benchmarks" / "before_after.py")
before_after = sys.modules["before_after"] = importlib.util.module_from_spec(spec)  # its dataclasses look it up
spec.loader.exec_module(before_after)
Comparison = before_after.Comparison


def test_csv_values_are_compared_as_numbers_to_the_last_bit():
    c = Comparison()
    before_after.compare_csv(c, "runs.csv", ("name,reward,crash\nrun,1.0,nan\n", "name,reward,crash\nrun,1,nan\n"))
    assert (c.compared, c.count) == (3, 0)
    c = Comparison()
    next_float = float(np.nextafter(0.3, 1.0))  # 0.30000000000000004: the smallest change a float can make
    before_after.compare_csv(c, "runs.csv", ("name,reward\nrun,0.3\n", f"name,reward\nrun,{next_float!r}\n"))
    assert c.count == 1 and c.max_abs == next_float - 0.3 > 0


def test_arrays_every_element_nan_equal_to_nan():
    before = {"state": np.array([[1.0, np.nan], [3.0, 4.0]]), "meta_wall_seconds": np.array(9.2)}
    after = {"state": np.array([[1.0, np.nan], [3.0, 4.0]]), "meta_wall_seconds": np.array(6.9)}
    c = Comparison()
    before_after.compare_arrays(c, "recording.npz", before, after)
    assert (c.compared, c.count) == (4, 0)  # the wall time is not a result
    after["state"][1, 0] = np.nextafter(3.0, 4.0)
    c = Comparison()
    before_after.compare_arrays(c, "recording.npz", before, after)
    assert c.count == 1 and "[1, 0]" in c.differences[0]


def test_json_leaves_and_paths_of_each_side(tmp_path):
    out_before, out_after = tmp_path / "before", tmp_path / "after"
    texts = [before_after.unplaced(f'{{"run": "{out}/run", "min_distance_m": [11.5, 12.0], "wall_seconds": {s}}}',
                                   out, tmp_path / "worktree") for out, s in ((out_before, 7.1), (out_after, 6.6))]
    c = Comparison()
    before_after.compare_json(c, "summary.json", tuple(texts))
    assert (c.compared, c.count) == (3, 0)
    c = Comparison()
    before_after.compare_json(c, "summary.json", (texts[0], texts[1].replace("12.0", "12.000001")))
    assert c.count == 1 and "min_distance_m.1" in c.differences[0]


def test_tensorboard_scalars_tag_step_value(tmp_path):
    def events(folder: Path, kl: float) -> Path:
        writer = SummaryWriter(str(folder))
        for step in (8192, 16384):
            writer.add_scalar("train/kl", kl * step, step)
            writer.add_scalar("perf/steps_per_s", 1000.0 + step * kl, step)  # a timing: differs run to run
        writer.close()
        return folder

    same = (events(tmp_path / "a", 1e-6), events(tmp_path / "b", 1e-6))
    c = Comparison()
    before_after.compare_scalars(c, "events", same)
    assert (c.compared, c.count) == (2, 0)
    c = Comparison()
    before_after.compare_scalars(c, "events", (same[0], events(tmp_path / "c", 1.001e-6)))
    assert c.count == 2 and "train/kl at step 8192" in c.differences[0]
