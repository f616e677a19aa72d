"""One composition: every entry point builds its env (or, in the lab, its filter) from the same config groups,
and the same override means the same everywhere. Real Hydra configs, real entry points."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from inspection import factory, schema
from inspection.lab.noise import LabNoise
from inspection.rta.transform import SafetyFilter

REPO = Path(__file__).resolve().parents[1]
CONF = str(REPO / "conf")


def composed(name: str, *overrides: str):
    schema.register()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name=name, overrides=list(overrides))


def built(cfg) -> list:
    env = factory.make_env(cfg.obs.variant, 2, env=OmegaConf.to_container(cfg.env, resolve=True),
                           transforms=OmegaConf.to_container(cfg.transforms, resolve=True), seed=0)
    return list(env.transform)


def test_train_builds_its_env_from_the_transforms_list():
    plain = built(composed("train", "+obs=all"))
    assert not any(isinstance(t, (SafetyFilter, LabNoise)) for t in plain)
    chain = built(composed("train", "+obs=all", "rta=on", "rta.discrete_dt=10.0", "lab_noise=on"))
    kinds = [type(t) for t in chain]
    assert kinds.index(LabNoise) < kinds.index(SafetyFilter)  # noise first: the filter sees the measured state
    f = next(t for t in chain if isinstance(t, SafetyFilter))
    assert f.rta.discrete_dt == 10.0 and f.position_key == "measured_position"


def test_a_transform_can_be_switched_off_or_replaced_in_config():
    cfg = composed("train", "+obs=none", "rta=on", "rta.enabled=false")
    assert not any(isinstance(t, SafetyFilter) for t in built(cfg))
    with pytest.raises(ValueError, match="_target_"):
        factory.make_env("none", 1, transforms=[{"solver": "exact"}])


def test_the_same_option_reaches_the_filter_in_evaluate(tmp_path):
    """A tiny run, then the evaluation with rta.discrete_dt=10.0: the RTA-on evaluation used that filter."""
    run = tmp_path / "run"
    args = ["+obs=none", "train.total_steps=1500", "train.eval_episodes=0", "train.progress=false", "num_threads=1",
            f"hydra.run.dir={run}"]
    subprocess.run([sys.executable, "-m", "inspection.train", *args], cwd=REPO, check=True, capture_output=True)
    result = subprocess.run(
        [sys.executable, "-m", "inspection.evaluate", f"run={run}", "episodes=2", "max_steps=20", "figures=false",
         "export=false", "rta.discrete_dt=10.0", "progress=false", f"hydra.run.dir={tmp_path / 'eval'}"],
        cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    metrics = json.loads((run / "evaluation" / "metrics.json").read_text())
    assert metrics["rta_options"]["discrete_dt"] == 10.0 and set(metrics["results"]) == {"off", "on"}
    # rta=off: only the RTA-off evaluation
    result = subprocess.run(
        [sys.executable, "-m", "inspection.evaluate", f"run={run}", "episodes=2", "max_steps=20", "figures=false",
         "export=false", "rta=off", "progress=false", f"hydra.run.dir={tmp_path / 'eval2'}"],
        cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert set(json.loads((run / "evaluation" / "metrics.json").read_text())["results"]) == {"off"}


def test_the_same_option_reaches_the_filter_in_the_lab(tmp_path):
    """Experiment 2 (LQR + RTA) with the filter's discrete-time rows at the lab tick: the run records that
    filter, and it flies differently from the continuous rows."""
    summaries = {}
    for name, extra in (("continuous", []), ("discrete", ["rta.discrete_dt=0.2"])):
        run = tmp_path / name
        result = subprocess.run(
            [sys.executable, "-m", "inspection.lab", "+experiment=2", "duration=300", "figures=false",
             "compare_without_rta=false", "progress=false", *extra, f"hydra.run.dir={run}"],
            cwd=REPO, capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stderr[-2000:]
        summaries[name] = json.loads((run / "summary.json").read_text())
    assert summaries["continuous"]["rta_options"]["discrete_dt"] is None
    assert summaries["discrete"]["rta_options"]["discrete_dt"] == 0.2
    assert summaries["discrete"]["delta_v"] != summaries["continuous"]["delta_v"]
    assert summaries["discrete"]["min_distance_m"] >= 10.0 - 1e-6


def test_a_third_observation_variant_is_one_table_entry_and_one_config(tmp_path, monkeypatch):
    """pos_only (the position alone, 3 inputs): an entry in inspection.env.OBSERVATIONS and a conf/obs file
    (here in a searched folder of the test's own). It trains a few iterations and evaluates."""
    from inspection import env as env_module
    from inspection import evaluate, train

    monkeypatch.setitem(env_module.OBSERVATIONS, "pos_only", ("position",))
    extra = tmp_path / "conf"
    (extra / "obs").mkdir(parents=True)
    (extra / "obs" / "pos_only.yaml").write_text("variant: pos_only\nsun_angle_obs: wrapped\n")
    cfg = composed("train", "+obs=pos_only", f"hydra.searchpath=[file://{extra}]", "ppo=fast", "ppo.num_envs=8",
                   "ppo.batch_size=512", "ppo.minibatch_size=256", "ppo.epochs=2", "train.total_steps=1024",
                   "train.eval_episodes=2", "train.progress=false")
    train.validate(cfg)
    run = tmp_path / "run"
    summary = train.train(cfg, run, choices={"obs": "pos_only"})
    assert summary["eval"]["length"] > 0
    result = evaluate.evaluate_runs(run, episodes=3, max_steps=30, figures=False, export=False, progress=False)
    assert {row["obs"] for row in result["rows"]} == {"pos_only"}
    from inspection.checkpoint import load_policy

    policy = load_policy(run)
    assert policy.observation_size == 3
    assert policy.make_env(2, seed=0).reset()["observation"].shape == (2, 3)


def test_layers_import_one_way():
    """dynamics, chief and the filter's core at the bottom; env and transforms above; training, evaluation and
    the lab on top. Nothing outside inspection/lab imports it; the bottom imports nothing above it."""
    import ast

    package = REPO / "inspection"

    def imports(path: Path) -> set[str]:
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
                names |= {f"{node.module}.{a.name}" for a in node.names}
            elif isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
        return {n for n in names if n.startswith("inspection")}

    above = ("inspection.env", "inspection.factory", "inspection.train", "inspection.evaluate", "inspection.lab",
             "inspection.networks", "inspection.checkpoint", "inspection.rollout", "inspection.transforms")
    for path in package.rglob("*.py"):
        found = imports(path)
        if "lab" not in path.relative_to(package).parts:
            assert not any(n.startswith("inspection.lab") for n in found), (path, found)
        if path.name in ("dynamics.py", "chief.py") or path.parent.name == "rta" and path.name in ("cbf.py", "qp.py", "filter.py"):
            assert not any(n.startswith(above) for n in found), (path, found)
