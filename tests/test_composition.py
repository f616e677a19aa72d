"""One composition: every entry point builds its env (or, in the lab, its filter) from the same config groups,
and the same override means the same everywhere. Real Hydra configs, real entry points."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from inspection import CONFIG_DIR
from inspection import factory, schema
from inspection.lab.noise import LabNoise
from inspection.rta.transform import SafetyFilter

REPO = Path(__file__).resolve().parents[1]
CONF = str(CONFIG_DIR)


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


@pytest.mark.integration
def test_the_same_option_reaches_the_filter_in_evaluate(tmp_path):
    """A tiny run, then the evaluation with rta.discrete_dt=10.0: the RTA-on evaluation used that filter."""
    run = tmp_path / "run"
    args = ["+obs=none", "train.total_steps=1500", "train.eval_episodes=0", "progress=false", "num_threads=1",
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


@pytest.mark.integration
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


@pytest.mark.integration
def test_a_third_observation_variant_is_one_table_entry_and_one_config(tmp_path, monkeypatch):
    """pos_only (the position alone, 3 inputs): an entry in inspection.env.OBSERVATIONS and a conf/obs file
    (here in a searched folder of the test's own). It trains a few iterations and evaluates."""
    from inspection import env as env_module
    from inspection import evaluate, trainer

    monkeypatch.setitem(env_module.OBSERVATIONS, "pos_only", ("position",))
    extra = tmp_path / "conf"
    (extra / "obs").mkdir(parents=True)
    (extra / "obs" / "pos_only.yaml").write_text("variant: pos_only\nsun_angle_obs: wrapped\n")
    cfg = composed("train", "+obs=pos_only", f"hydra.searchpath=[file://{extra}]", "ppo=fast", "ppo.num_envs=8",
                   "ppo.batch_size=512", "ppo.minibatch_size=256", "ppo.epochs=2", "train.total_steps=1024",
                   "train.eval_episodes=2", "progress=false")
    cfg = trainer.validate(cfg)
    run = tmp_path / "run"
    summary = trainer.train(cfg, run, choices={"obs": "pos_only"})
    assert summary["eval"]["length"] > 0
    settings = evaluate.EvaluationSettings(episodes=3, max_steps=30, figures=False, export=False, progress=False)
    result = evaluate.evaluate_runs(run, settings)
    assert {row["obs"] for row in result["rows"]} == {"pos_only"}
    from inspection.checkpoint import load_policy

    policy = load_policy(run)
    assert policy.observation_size == 3
    assert policy.composition.build(2, seed=0).reset()["observation"].shape == (2, 3)


# Every module's floor: a module imports (or names by a ``_target_``-style string) only modules on its floor or
# below; the entry points of floor 6 do not reach into each other. The lab sits on them, the reproduction on top.
FLOORS = {
    0: ("dynamics", "chief", "rta.cbf", "rta.qp", "rta.robust", "rta.filter", "controllers", "runs", "results",
        "progress", "conf", "slurm"),
    1: ("env", "rollout", "plots", "tensorboard", "selection", "collect"),
    2: ("transforms", "rta.transform", "rta", "team.env"),
    3: ("networks", "team", "team.rollout", "team.transforms"),
    4: ("factory", "gym", "team.networks"),
    5: ("checkpoint", "export", "team.pettingzoo", "schema", "ppo"),
    6: ("trainer", "report", "team.checkpoint"),
    7: ("team.train", "team.evaluate", "population"),  # teams of deputies, populations: built on the trainer's parts
    7.5: ("train", "evaluate"),  # the entry points over one deputy's and a team's parts (a population's too)
    8: ("lab.frames", "lab.mocap", "lab.quadrotor", "lab.lab_rta", "lab.figures"),
    9: ("lab", "lab.setup", "lab.loop", "lab.noise", "lab.estimator", "lab.schema"),
    10: ("lab.in_the_loop",),
    11: ("lab.emulator",),
    12: ("lab.__main__", "lab.robustness"),
    13: ("reproduce",),  # drives train, evaluate, the lab and the report
    14: ("team.reproduce",),  # drives the team's train and evaluate through reproduce's launcher
}
ENTRY_FLOORS = (6, 7.5)  # modules on these floors do not reach into each other (entry points and the loop they share)


def _floor(module: str) -> int | None:
    """The floor of ``inspection.<module>`` (its own, or that of the nearest package listed)."""
    name = module.removeprefix("inspection.").removesuffix(".__init__")
    while name:
        for floor, names in FLOORS.items():
            if name in names:
                return floor
        name = name.rpartition(".")[0]
    return None


def _references(path: Path) -> set[str]:
    """The inspection modules a file imports at run time or names in a dotted string (a ``_target_``)."""
    import ast

    tree = ast.parse(path.read_text())
    typing_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                   and getattr(node.test, "id", None) == "TYPE_CHECKING" for n in ast.walk(node)}
    names = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("inspection."):
            names.add(node.module)
        elif isinstance(node, ast.ImportFrom) and node.module == "inspection":  # from inspection import train
            names |= {f"inspection.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            names |= {a.name for a in node.names if a.name.startswith("inspection.")}
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and \
                re.fullmatch(r"inspection(\.\w+)+", node.value):
            names.add(node.value.rpartition(".")[0] if node.value.rpartition(".")[2][:1].isupper() else node.value)
    return names


DISPATCHES: set = set()  # no arrow up: the entry point train sits above the population it hands a job to


def test_layers_import_one_way():
    """No arrow runs up: not by an import, not by a dotted name in code (a factory naming a lab transform)."""
    package = REPO / "inspection"
    modules = {".".join(p.relative_to(package).with_suffix("").parts): p for p in package.rglob("*.py")}
    modules.pop("__init__")
    unplaced = [m for m in modules if _floor(m) is None]
    assert not unplaced, f"give these modules a floor in FLOORS: {unplaced}"
    upward = []
    for module, path in modules.items():
        for target in _references(path):
            floor, mine = _floor(target), _floor(module)
            if floor is None:
                continue
            if (module, target.removeprefix("inspection.")) in DISPATCHES:
                continue
            if floor > mine or (floor == mine and mine in ENTRY_FLOORS and target.removeprefix("inspection.") != module):
                upward.append(f"{module} (floor {mine}) -> {target} (floor {floor})")
    assert not upward, "arrows that run up:\n" + "\n".join(upward)


@pytest.mark.parametrize("source, arrow", [
    ("from inspection.train import dashboard_layout", "evaluate"),  # evaluate reaching into train
    ("from inspection import train", "population"),  # the library reaching into the entry point that uses it
    ("from inspection.factory import make_env", "networks"),  # a network class building envs
    ("from inspection.lab.emulator import LabSetup", "lab/in_the_loop"),
    ("LAB_NOISE = 'inspection.lab.noise.LabNoise'", "factory"),  # a _target_ string of the top floor
])
def test_the_layer_check_catches_each_arrow(tmp_path, source, arrow):
    module = arrow.replace("/", ".")
    path = tmp_path / "probe.py"
    path.write_text(source + "\n")
    found = _references(path)
    assert any(_floor(t) > _floor(module) or (_floor(t) == _floor(module) and _floor(t) in ENTRY_FLOORS) for t in found), found


PROBE = '''
from torchrl.envs.transforms import Transform


class ScaledThrust(Transform):
    """Test only: the action the base env receives is the policy's times ``factor``."""

    def __init__(self, factor: float):
        super().__init__(in_keys_inv=["action"], out_keys_inv=["action"])
        self.factor = factor

    def _inv_apply_transform(self, action):
        return action * self.factor
'''


@pytest.mark.integration
def test_a_transform_trained_with_is_replayed_by_the_evaluation(tmp_path):
    """A transform named only by this test's _target_ (the thrust scaled to zero) is stored in the checkpoint and
    rebuilt by ``inspection.evaluate``: every evaluated episode spends exactly no ΔV (the NNC alone does)."""
    (tmp_path / "probe_module.py").write_text(PROBE)
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    run_dir = tmp_path / "run"
    trained = subprocess.run(
        [sys.executable, "-m", "inspection.train", "+obs=none", "ppo=fast", "train.total_steps=512", "ppo.num_envs=8",
         "ppo.batch_size=512", "ppo.minibatch_size=256", "ppo.epochs=1", "train.eval_episodes=2",
         "+transforms.probe={_target_: probe_module.ScaledThrust, factor: 0.0}", f"hydra.run.dir={run_dir}"],
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert trained.returncode == 0, trained.stderr[-3000:]
    evaluate = [sys.executable, "-m", "inspection.evaluate", f"run={run_dir}", "episodes=3", "max_steps=30",
                "figures=false", "export=false", f"hydra.run.dir={tmp_path / 'eval'}"]
    # a class no registered package defines is code the checkpoint names: refused unless the user trusts the file
    refused = subprocess.run(evaluate, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert refused.returncode == 2 and "probe_module.ScaledThrust" in refused.stderr, refused.stderr[-3000:]
    assert not (run_dir / "evaluation").exists()
    evaluated = subprocess.run([*evaluate, "trust=true"], capture_output=True, text=True, timeout=300, env=env,
                               cwd=tmp_path)
    assert evaluated.returncode == 0, evaluated.stderr[-3000:]
    metrics = json.loads((run_dir / "evaluation" / "metrics.json").read_text())
    for mode in ("off", "on"):
        assert metrics["composition_eval"][mode]["transforms"]["probe"]["_target_"] == "probe_module.ScaledThrust"
        assert metrics["results"][mode]["delta_v"] == 0.0 and metrics["results"][mode]["delta_v_std"] == 0.0
    # the same NNC without the probe spends ΔV: the zero above is the probe's doing
    from inspection.checkpoint import load_policy
    from inspection.rollout import evaluate

    policy = load_policy(run_dir, trusted=True)
    alone = evaluate(policy, policy.composition.replace({"max_steps": 30}, probe=None).build(3, seed=2024))
    assert alone["delta_v"].min() > 0
