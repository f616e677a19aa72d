"""End to end: a tiny real sweep (2 obs × 2 seeds) through the Hydra entry points, then evaluation."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from inspection.checkpoint import find_runs
from inspection.evaluate import EvaluationSettings, evaluate_runs
from inspection.checkpoint import load_policy
from inspection.transforms import observation_scale

pytestmark = pytest.mark.integration  # the entry points, run as a user runs them (README: test tiers)

ROOT = Path(__file__).resolve().parents[1]
EPISODES = 6


def run(*args, cwd=ROOT):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sweep")
    out = run("-m", "inspection.train", "-m", "+obs=none,all", "seed=0,1", "train.total_steps=1500",
              "train.eval_episodes=0", "progress=false", f"hydra.sweep.dir={folder}")
    assert out.returncode == 0, out.stderr[-3000:]
    out = run("-m", "inspection.evaluate", f"run={folder}", f"episodes={EPISODES}", "max_steps=300", "progress=false",
              cwd=tmp_path_factory.mktemp("cwd"))  # its own outputs/evaluate/... goes there, not into the repo
    assert out.returncode == 0, out.stderr[-3000:]
    return folder


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_the_sweep_has_four_evaluated_runs(sweep):
    runs = find_runs(sweep)
    assert len(runs) == 4
    for r in runs:
        for name in ("metrics.json", "metrics.csv", "episodes.csv", "policy.pt2", "policy.onnx",
                     "figures/episode_rta_off.png",
                     "figures/episode_rta_on.pdf"):
            assert (r / "evaluation" / name).is_file(), (r, name)
    for name in ("table3.md", "runs.csv", "selected.yaml", "boxplots.png", "boxplots.pdf"):
        assert (sweep / "evaluation" / name).is_file(), name


def test_table_numbers_match_a_recomputation_from_the_saved_episodes(sweep):
    table = (sweep / "evaluation" / "table3.md").read_text()
    for r in find_runs(sweep):
        episodes = read_csv(r / "evaluation" / "episodes.csv")
        for rta in ("off", "on"):
            rows = [e for e in episodes if e["rta"] == rta]
            assert len(rows) == EPISODES
            n_p = np.array([float(e["num_inspected"]) for e in rows])
            dv = np.array([float(e["delta_v"]) for e in rows])
            reward = np.array([float(e["reward"]) for e in rows])
            assert np.allclose(reward, 0.1 * n_p - 0.1 * dv)
            success = np.array([float(e["success"]) for e in rows])
            assert np.array_equal(success, (n_p == 99).astype(float))
            line = next(l for l in table.splitlines() if l.startswith(f"| {r.name} |") and f"| {rta} |" in l)
            cells = [c.strip() for c in line.strip("|").split("|")]
            expected = [f"{n_p.mean():.3g} ± {n_p.std():.3g}", f"{dv.mean():.3g} ± {dv.std():.3g}",
                        f"{100 * success.mean():.0f} %", f"{reward.mean():.3g} ± {reward.std():.3g}"]
            assert cells[5:9] == expected, (line, expected)


def test_selection_picks_the_highest_reward_as_best(sweep):
    selected = yaml.safe_load((sweep / "evaluation" / "selected.yaml").read_text())
    rows = read_csv(sweep / "evaluation" / "runs.csv")
    for obs in ("none", "all"):
        off = [r for r in rows if r["obs"] == obs and r["rta"] == "off"]
        best = max(off, key=lambda r: float(r["reward"]))
        assert selected[f"best_{obs}"]["run"] == best["run"]
        others = [r["run"] for r in off if r["run"] != best["run"]]
        assert selected[f"baseline_{obs}"]["run"] in others


def test_tensorboard_files_hold_one_hparams_row_per_run_and_per_episode_series(sweep):
    """evaluate writes into the run folder itself: no extra TensorBoard runs, the run's one HParams session
    (from training, preset included) gets the evaluation/rta_*/mean/* columns, per-episode series over the
    episode index, histograms, and the custom-scalars layout; no tag shared with train's train_eval/."""
    import json

    from tensorboard.plugins.hparams import plugin_data_pb2

    from inspection.tensorboard import HPARAMS_METRICS

    assert not list(sweep.rglob("tensorboard"))  # no evaluation/tensorboard/rta_* runs any more
    for r in find_runs(sweep):
        metrics = json.loads((r / "evaluation" / "metrics.json").read_text())
        events = sorted(p.parent for p in r.rglob("events.out.tfevents.*"))
        assert set(events) == {r}, events  # one TensorBoard run per trained run
        acc = EventAccumulator(str(r), size_guidance={"scalars": 0, "histograms": 0}).Reload()
        content = acc.PluginTagToContent("hparams")
        assert set(content) == {"_hparams_/experiment", "_hparams_/session_start_info"}  # written once, by train
        start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"]).session_start_info
        assert start.hparams["obs"].string_value == metrics["obs"]
        assert start.hparams["preset"].string_value == metrics["preset"] == "paper"
        assert int(start.hparams["seed"].number_value) == metrics["seed"]
        assert start.group_name == f"{metrics['obs']} s{metrics['seed']} paper"
        tags = set(acc.Tags()["scalars"])
        assert not [t for t in tags if t.startswith(("eval/", "eval_", "train_eval/"))], sorted(tags)
        # every HParams metric column of evaluation/ has its value in this run: the metrics.json mean
        columns = [m for m in HPARAMS_METRICS if m.startswith("evaluation/")]
        assert columns and set(columns) <= tags
        for rta in ("off", "on"):
            for key in ("reward", "num_inspected", "delta_v", "success", "min_distance"):
                episodes = acc.Scalars(f"evaluation/rta_{rta}/episode/{key}")
                means = acc.Scalars(f"evaluation/rta_{rta}/mean/{key}")
                assert [e.step for e in episodes] == list(range(EPISODES)) == [e.step for e in means]
                assert means[-1].value == pytest.approx(metrics["results"][rta][key], rel=1e-5, abs=1e-5)
            assert {f"evaluation_distribution/rta_{rta}/{key}" for key in ("reward", "num_inspected", "delta_v", "min_distance")} \
                <= set(acc.Tags()["histograms"])
        assert acc.Tensors("custom_scalars__config__")


def test_a_second_evaluation_replaces_the_first_one_s_event_file(tmp_path):
    from inspection.tensorboard import write_evaluation_events

    run = tmp_path / "run"
    run.mkdir()
    for value in (1.0, 2.0):
        write_evaluation_events(run, {"off": {"reward": torch.tensor([value, value])}}, ["reward"])
    assert len(list(run.glob("events.out.tfevents.*.evaluation"))) == 1
    acc = EventAccumulator(str(run), size_guidance={"scalars": 0}).Reload()
    assert [e.value for e in acc.Scalars("evaluation/rta_off/episode/reward")] == [2.0, 2.0]


def test_exports_match_the_module(sweep):
    r = find_runs(sweep)[0]
    policy = load_policy(r)
    scale = observation_scale(policy.obs, policy.sun_angle_obs).float()
    raw = torch.randn(64, policy.observation_size) * torch.tensor([80.0] * 3 + [0.2] * 3 + [30.0, 2.0, 1.0, 1.0, 1.0])[: policy.observation_size]
    expected = policy(raw * scale)
    exported = torch.export.load(str(r / "evaluation" / "policy.pt2")).module()
    assert torch.allclose(exported(raw), expected, atol=1e-6)
    assert torch.allclose(exported(raw[:1]), expected[:1], atol=1e-6)  # any batch size, one included
    import onnxruntime

    session = onnxruntime.InferenceSession(str(r / "evaluation" / "policy.onnx"))
    for batch in (raw, raw[:1]):
        (out,) = session.run(None, {"observation": batch.numpy()})
        assert np.allclose(out, policy(batch * scale).numpy(), atol=1e-5)


def test_the_export_raises_no_deprecation_or_future_warning_and_logs_no_warning(sweep, tmp_path, caplog):
    import logging
    import warnings

    from inspection.export import export_policy

    with warnings.catch_warnings(record=True) as caught, caplog.at_level(logging.WARNING):
        warnings.simplefilter("always")
        notes = export_policy(load_policy(find_runs(sweep)[0]), tmp_path)
    assert notes == {"torch_export": "policy.pt2", "onnx": "policy.onnx"}
    # torch.export.save logs (a future error) when handed a file object that is neither a .pt2 path nor a buffer
    assert not [r.getMessage() for r in caplog.records if r.name.startswith("torch")]
    assert not [f"{w.category.__name__}: {w.message}" for w in caught
                if issubclass(w.category, (DeprecationWarning, FutureWarning))]


def test_shipping_the_selected_policies(sweep, tmp_path):
    from inspection.export import ship_selected

    selected = yaml.safe_load((sweep / "evaluation" / "selected.yaml").read_text())
    choices = {k: v for k, v in selected.items() if k.startswith(("best_", "baseline_"))}
    written = ship_selected(choices, tmp_path)
    assert len(written) == 4
    for path in written:
        assert path.stat().st_size < 600_000
        shipped = load_policy(path)
        original = load_policy(choices[path.stem]["run"])
        obs = torch.randn(16, shipped.observation_size)
        assert torch.equal(shipped(obs), original(obs))
    assert set(yaml.safe_load((tmp_path / "selected.yaml").read_text())) == set(choices)


def test_ship_refuses_to_overwrite_files_git_tracks_unless_told(sweep, tmp_path):
    from inspection.export import ship_selected

    policies = tmp_path / "repo" / "policies"
    policies.mkdir(parents=True)
    (policies / "best_all.pt").write_bytes(b"the lab's default NNC")
    subprocess.run(["git", "init", "-q"], cwd=policies.parent, check=True)
    subprocess.run(["git", "add", "policies/best_all.pt"], cwd=policies.parent, check=True)
    out = run("-m", "inspection.evaluate", f"run={sweep}", f"ship={policies}", "episodes=2", "max_steps=20",
              "progress=false", f"hydra.run.dir={tmp_path / 'evaluate'}")
    assert out.returncode != 0
    assert f"ship={policies} would overwrite files tracked by git: {policies / 'best_all.pt'}" in out.stderr
    assert "ship_overwrite=true" in out.stderr
    assert (policies / "best_all.pt").read_bytes() == b"the lab's default NNC"
    assert sorted(p.name for p in policies.iterdir()) == ["best_all.pt"]

    selected = yaml.safe_load((sweep / "evaluation" / "selected.yaml").read_text())
    choices = {k: v for k, v in selected.items() if k.startswith(("best_", "baseline_"))}
    with pytest.raises(FileExistsError, match="tracked by git"):
        ship_selected(choices, policies)
    ship_selected(choices, policies, overwrite=True)
    assert load_policy(policies / "best_all.pt").obs == "all"


def _no_new_files(folder, before):
    return sorted(p for p in folder.rglob("*") if p not in before)


def test_a_folder_without_checkpoints_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no trained NNC"):
        evaluate_runs(tmp_path, EvaluationSettings(episodes=2))
    assert list(tmp_path.iterdir()) == []


def test_a_failed_evaluation_from_the_command_line_leaves_no_folder(tmp_path):
    out = run("-m", "inspection.evaluate", f"run={tmp_path / 'missing'}", cwd=tmp_path)
    assert out.returncode != 0 and "which is not a folder" in out.stderr
    assert not [p for p in tmp_path.rglob("*") if p.is_file()] and not list((tmp_path / "outputs" / "evaluate").glob("*"))


def test_a_corrupt_checkpoint_is_refused_and_the_good_runs_are_evaluated(sweep, tmp_path, caplog):
    """One bad run among good ones is one line and left out (nothing written into it); alone it is the error."""
    import shutil

    good = find_runs(sweep)[0]
    shutil.copytree(good / "checkpoints", tmp_path / "good" / "checkpoints")
    bad = tmp_path / "bad" / "checkpoints" / "last.pt"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not a checkpoint")
    before = set((tmp_path / "bad").rglob("*"))
    everything = set(tmp_path.rglob("*"))
    with pytest.raises(ValueError, match="corrupt|not a readable"):
        evaluate_runs(tmp_path / "bad", EvaluationSettings(episodes=2))
    assert _no_new_files(tmp_path, everything) == []
    with caplog.at_level("WARNING"):
        result = evaluate_runs(tmp_path, EvaluationSettings(episodes=2, max_steps=10, figures=False, export=False,
                                                            progress=False))
    assert [row["name"] for row in result["rows"]] == ["good", "good"]
    refusals = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert len(refusals) == 1 and str(bad) in refusals[0] and "\n" not in refusals[0]
    assert set((tmp_path / "bad").rglob("*")) == before
    assert str(bad) in (result["folder"] / "table3.md").read_text().split("Refused, not evaluated:")[1]


def test_an_unfinished_run_is_marked_and_never_selected_unless_asked():
    """A population member that diverged (initial weights, ``finished: false``) beats the finished runs on
    reward here: it is marked in both tables and selected only with ``unfinished=True``."""
    from inspection.selection import METRICS, select, table3

    def row(name, reward, finished):
        metrics = {k: 1.0 for k, _ in METRICS} | {f"{k}_std": 0.0 for k, _ in METRICS}
        return {**metrics, "reward": reward, "run": name, "name": name, "obs": "all", "rta": "off", "seed": 0,
                "preset": "fast", "finished": finished}

    rows = [row("a", 1.0, True), row("b", 2.0, True), row("diverged", 9.0, False)]
    selected = select(rows)
    assert selected["best_all"]["run"] == "b" and selected["baseline_all"]["run"] == "a"
    assert "| diverged (unfinished) | all |" in table3(rows, selected)
    assert select(rows, unfinished=True)["best_all"]["run"] == "diverged"
    assert "| best all | diverged (unfinished) |" in table3(rows, select(rows, unfinished=True))
    only = [row("diverged", 9.0, False)]
    assert select(only) == {} and "none of its runs finished" in table3(only, {})


def test_the_other_obs_variant_is_a_clear_error(sweep):
    none_run = next(r for r in find_runs(sweep) if load_policy(r).obs == "none")
    with pytest.raises(ValueError, match="obs='none'"):
        evaluate_runs(none_run, EvaluationSettings(episodes=2, obs="all"))


def test_one_run_per_variant_is_said_in_table3():
    """With a single run of a variant its best and baseline are the same run; Table 3 says so."""
    from inspection.selection import select, table3

    def row(name, obs, reward):
        from inspection.selection import METRICS

        metrics = {k: 1.0 for k, _ in METRICS}
        metrics.update({f"{k}_std": 0.0 for k, _ in METRICS})
        return {**metrics, "reward": reward, "run": name, "name": name, "obs": obs, "rta": "off", "seed": 0,
                "preset": "fast"}

    rows = [row("a", "none", 1.0), row("b", "all", 2.0), row("c", "all", 3.0)]
    selected = select(rows)
    assert selected["best_none"]["run"] == selected["baseline_none"]["run"] == "a"
    assert selected["best_all"]["run"] == "c" and selected["baseline_all"]["run"] == "b"
    text = table3(rows, selected)
    assert "only one run with obs none" in text and "obs all" not in text.split("Note:")[1].split("\n")[0]
    assert "No selection" not in text
    # an RTA-on-only evaluation selects nothing, and the table says why instead of standing empty
    on_only = [{**r, "rta": "on"} for r in rows]
    assert select(on_only) == {}
    text = table3(on_only, {})
    assert "No selection" in text and "rta_settings=['on']" in text and text.count("| c | all |") == 1


def test_an_evaluation_never_writes_a_run_another_process_holds(sweep):
    """A run folder held by a live writer (a training, another evaluation) is refused before any output."""
    import multiprocessing

    from inspection.runs import RunInUse, lock_run

    run = next(p.parent.parent for p in sorted(sweep.rglob("last.pt")))
    ready, release = multiprocessing.Event(), multiprocessing.Event()

    def hold():
        with lock_run(run):
            ready.set()
            release.wait(60)

    holder = multiprocessing.get_context("fork").Process(target=hold)
    holder.start()
    try:
        assert ready.wait(30)
        before = sorted(p.name for p in (run / "evaluation").glob("*")) if (run / "evaluation").exists() else []
        with pytest.raises(RunInUse, match="in use by another process"):
            evaluate_runs(run, EvaluationSettings(episodes=2, max_steps=10, figures=False, export=False, progress=False))
        after = sorted(p.name for p in (run / "evaluation").glob("*")) if (run / "evaluation").exists() else []
        assert after == before
    finally:
        release.set()
        holder.join(30)


def test_table3_is_measured_in_the_paper_env_whatever_env_a_run_trained_in(tmp_path):
    """An env=act3 run (crash radius 15 m, bounds 800 m) is evaluated in the paper's env (10 m, 1000 m) unless
    in_training_env=true."""
    import json

    run_dir = tmp_path / "act3"
    out = run("-m", "inspection.train", "+obs=none", "env=act3", "train.total_steps=1500", "train.eval_episodes=0",
              "progress=false", f"hydra.run.dir={run_dir}")
    assert out.returncode == 0, out.stderr[-3000:]
    found = {}
    for extra in ([], ["in_training_env=true"]):
        out = run("-m", "inspection.evaluate", f"run={run_dir}", "episodes=2", "max_steps=20", "progress=false",
                  "figures=false", "export=false", *extra, cwd=tmp_path)
        assert out.returncode == 0, out.stderr[-3000:]
        found[bool(extra)] = json.loads((run_dir / "evaluation" / "metrics.json").read_text())["env_eval"]
    assert (found[False]["crash_radius"], found[False]["max_distance"], found[False]["reward"]) == (10.0, 1000.0, "paper")
    assert (found[True]["crash_radius"], found[True]["max_distance"], found[True]["reward"]) == (15.0, 800.0, "act3")
    assert found[False]["max_steps"] == found[True]["max_steps"] == 20


@pytest.mark.parametrize("folder", ["../elsewhere", "a/b", "", "checkpoints", ".."])
def test_an_evaluation_folder_that_is_no_plain_name_is_refused_before_any_work(tmp_path, folder):
    with pytest.raises(ValueError, match="folder must be a plain folder name"):
        evaluate_runs(tmp_path / "no-such-run", EvaluationSettings(folder=folder))
