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
             "experiment.rta_settings=[on]", "progress=false", *extra, f"hydra.run.dir={run}"],
            cwd=REPO, capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stderr[-2000:]
        summaries[name] = json.loads((run / "summary.json").read_text())
    assert summaries["continuous"]["rta_options"]["discrete_dt"] is None
    assert summaries["discrete"]["rta_options"]["discrete_dt"] == 0.2
    assert summaries["discrete"]["delta_v"] != summaries["continuous"]["delta_v"]
    assert summaries["discrete"]["min_distance_m"] >= 10.0 - 1e-6


@pytest.mark.integration
def test_a_third_observation_variant_is_one_table_entry_and_one_config(tmp_path, monkeypatch):
    """pos_only (the position alone, 3 inputs): an entry in inspection.task.OBSERVATIONS and a conf/obs file
    (here in a searched folder of the test's own). It trains a few iterations and evaluates."""
    from inspection import task
    from inspection import evaluate, trainer

    monkeypatch.setitem(task.OBSERVATIONS, "pos_only", ("position",))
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
# below; the entry points of floor 6 do not reach into each other. The lab's parts that training composes (its
# physics, its noise and its loop in the training env, lab_noise=on | closed_loop) sit low; its entry points on top.
FLOORS = {
    0: ("dynamics", "attitude", "rta.attitude", "chief", "stacked", "rta.cbf", "rta.qp", "rta.least_violation", "rta.robust", "rta.filter",
        "controllers", "runs", "results", "progress", "conf", "slurm", "constants", "task", "lab", "lab.frames", "lab.mocap", "lab.quadrotor",
        "lab.lab_rta", "lab.setup"),
    1: ("env", "rollout", "plots", "tensorboard", "selection", "collect"),
    2: ("transforms", "rta.transform", "rta", "lab.loop", "lab.estimator", "lab.noise", "lab.in_the_loop"),
    3: ("networks", "team"),
    4: ("factory", "gym", "team.networks"),
    5: ("checkpoint", "export", "team.pettingzoo", "schema", "ppo", "lagrangian"),
    6: ("trainer", "report", "team.checkpoint"),
    6.2: ("study",),  # the learning study's section of the report (reproduce's scale.ways)
    7: ("team.train", "population", "sac"),  # teams of deputies, populations, SAC: built on the trainer's parts
    7.5: ("train", "evaluate"),  # the entry points over one deputy's and a team's parts (a population's too)
    8: ("lab.figures",),
    9: ("lab.schema",),
    10: ("lab.team",),
    11: ("lab.emulator",),
    12: ("lab.__main__", "lab.robustness"),
    13: ("reproduce",),  # drives train, evaluate, the lab and the report
    14: ("team.reproduce",),  # the entry point it was: one line naming inspection.reproduce's scales
}
ENTRY_FLOORS = (6, 7.5)  # modules on these floors do not reach into each other (entry points and the loop they share)
UNIFIED = 7.5  # the entry points of one deputy and of a team: they may hand a team's run to the team's parts
# The team's modules: the single deputy's never reference them, so its entry points do not load the team's stack.
TEAM = ("team", "lab.team")

# Each primary config (conf/<name>.yaml) is its entry point's; the files of a group are composed by every entry
# point whose defaults list names the group or that takes it appended (+obs=all), and sit on the lowest of their
# floors: a _target_ they name is built there (conf/lab_noise/* by train, so LabNoise must be on train's floor).
PRIMARY_CONFIGS = {"train": "train", "evaluate": "evaluate", "reproduce": "reproduce", "lab": "lab.__main__"}
APPENDED_GROUPS = {"train": ("obs",), "lab": ("experiment",)}


def _floor(module: str) -> int | None:
    """The floor of ``inspection.<module>`` (its own, or that of the nearest package listed)."""
    name = module.removeprefix("inspection.").removesuffix(".__init__")
    while name:
        for floor, names in FLOORS.items():
            if name in names:
                return floor
        name = name.rpartition(".")[0]
    return None


def _in_team(name: str) -> bool:
    name = name.removeprefix("inspection.")
    return any(name == t or name.startswith(t + ".") for t in TEAM)


def _conf_homes() -> dict[str, list[str]]:
    """The entry modules that compose each primary config (``train.yaml``) and each group (``lab_noise``)."""
    import yaml

    homes = {}
    for name, module in PRIMARY_CONFIGS.items():
        homes.setdefault(f"{name}.yaml", []).append(module)
        defaults = yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text()).get("defaults", [])
        groups = [next(iter(d)).removeprefix("override ").removeprefix("optional ") for d in defaults
                  if isinstance(d, dict)]
        for group in [*groups, *APPENDED_GROUPS.get(name, ())]:
            homes.setdefault(group, []).append(module)
    return homes


def _conf_home(relative: str) -> tuple[str, int, bool] | None:
    """(source name, floor, a team file) of ``conf/<relative>``: its entry points' lowest floor; None: no entry
    point composes it."""
    path = Path(relative)
    modules = _conf_homes().get(path.name if len(path.parts) == 1 else path.parent.as_posix())
    if not modules:
        return None
    return f"conf/{relative}", min(_floor(m) for m in modules), all(_in_team(m) for m in modules)


def _module_named(dotted: str) -> str:
    """The module of a dotted name: ``inspection.lab.noise.LabNoise`` -> ``inspection.lab.noise``."""
    return dotted.rpartition(".")[0] if dotted.rpartition(".")[2][:1].isupper() else dotted


def _references(path: Path) -> set[str]:
    """The inspection modules a file imports at run time or names in a dotted string (a ``_target_``); of a YAML
    file, the modules its ``_target_`` values name."""
    import ast

    if path.suffix == ".yaml":
        import yaml

        names, todo = set(), [yaml.safe_load(path.read_text())]
        while todo:
            node = todo.pop()
            if isinstance(node, dict):
                target = node.get("_target_")
                if isinstance(target, str) and re.fullmatch(r"inspection(\.\w+)+", target):
                    names.add(_module_named(target))
                todo += list(node.values())
            elif isinstance(node, list):
                todo += node
        return names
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
            names.add(_module_named(node.value))
    return names


DISPATCHES: set = {  # no arrow up: the entry point train sits above the population it hands a job to
    # the one load_policy builds a team's network (lazily: a deputy's run never loads it)
    ("checkpoint", "team.networks"),
}


def _arrow(source: str, floor: int, team: bool, target: str) -> str | None:
    """What is wrong with ``source`` (a module or a conf file on ``floor``; ``team``: one of the team's)
    referencing ``target`` (``inspection.<module>``), or None."""
    name, to = target.removeprefix("inspection."), _floor(target)
    if to is None or (source, name) in DISPATCHES:
        return None
    if to > floor:
        return f"{source} (floor {floor}) -> {target} (floor {to}): up a floor"
    if to == floor and floor in ENTRY_FLOORS and name != source:
        return f"{source} -> {target}: one entry point reaching into another"
    if _in_team(name) and not team and floor != UNIFIED:
        return f"{source} -> {target}: the single deputy loading the team's modules"
    return None


def _sources() -> dict[str, tuple[Path, int | None, bool]]:
    """Every module and conf file: (path, floor, a team one)."""
    package = REPO / "inspection"
    modules = {".".join(p.relative_to(package).with_suffix("").parts): p for p in package.rglob("*.py")}
    modules.pop("__init__")
    sources = {m: (p, _floor(m), _in_team(m)) for m, p in modules.items()}
    for path in sorted(CONFIG_DIR.rglob("*.yaml")):
        home = _conf_home(path.relative_to(CONFIG_DIR).as_posix())
        sources[f"conf/{path.relative_to(CONFIG_DIR).as_posix()}"] = (path, *(home[1:] if home else (None, False)))
    return sources


def test_no_module_is_longer_than_600_lines():
    """A module that outgrows 600 lines holds more than one job (the house rule of issue 33)."""
    lengths = {str(p.relative_to(REPO)): len(p.read_text().splitlines()) for p in (REPO / "inspection").rglob("*.py")}
    assert lengths and not {p: n for p, n in lengths.items() if n > 600}, sorted(lengths.items(), key=lambda x: -x[1])[:3]


def test_layers_import_one_way():
    """No arrow runs up: not by an import, not by a dotted name in code (a factory naming a lab transform), not by
    a ``_target_`` in a config (train building a transform of the lab's top floor); the single deputy loads
    nothing of the team's."""
    sources = _sources()
    unplaced = [name for name, (_, floor, _) in sources.items() if floor is None]
    assert not unplaced, f"give these a floor (FLOORS; a conf file: PRIMARY_CONFIGS or APPENDED_GROUPS): {unplaced}"
    arrows = [arrow for name, (path, floor, team) in sources.items() for target in _references(path)
              if (arrow := _arrow(name, floor, team, target))]
    assert not arrows, "arrows that run up:\n" + "\n".join(arrows)


@pytest.mark.parametrize("name, source, home", [
    ("probe.py", "from inspection.train import dashboard_layout", "evaluate"),  # evaluate reaching into train
    ("probe.py", "from inspection import train", "population"),  # the library reaching into the entry point above it
    ("probe.py", "from inspection import trainer", "ppo"),  # the loss reaching into the loop that uses it
    ("probe.py", "from inspection.factory import make_env", "networks"),  # a network class building envs
    ("probe.py", "from inspection.lab.emulator import LabSetup", "lab.in_the_loop"),
    ("probe.py", "LAB_NOISE = 'inspection.lab.emulator.LabSetup'", "factory"),  # a _target_ string of the top floor
    # issue 33: the lab's schema importing the team lab, which imports the lab's schema
    ("probe.py", "from inspection.lab.team import SeparationParams", "lab.schema"),
    # issue 33: the single deputy's schema importing the team's stack, which every entry point then loads
    ("probe.py", "from inspection.team.checkpoint import load_team_checkpoint", "schema"),
    ("probe.py", "from inspection.team.networks import POLICIES", "schema"),
    # issue 33: a training config naming a transform of the lab's top floor, which train instantiates
    ("lab_noise/probe.yaml", "lab_noise:\n  _target_: inspection.lab.emulator.Probe\n", "conf"),
    ("rta/probe.yaml", "_target_: inspection.lab.robustness.Probe\n", "conf"),
    ("env/probe.yaml", "wrapped: {inner: [{_target_: inspection.evaluate.Probe}]}\n", "conf"),
])
def test_the_layer_check_catches_each_arrow(tmp_path, name, source, home):
    path = tmp_path / name
    path.parent.mkdir(exist_ok=True)
    path.write_text(source)
    where = _conf_home(name) if home == "conf" else (home, _floor(home), _in_team(home))
    arrows = [a for t in _references(path) if (a := _arrow(*where, t))]
    assert arrows, _references(path)


def test_a_file_of_a_group_no_entry_point_composes_has_no_floor():
    assert _conf_home("lab_noise/on.yaml")[1:] == (7.5, False)  # train's and evaluate's floor
    assert _conf_home("experiment/2.yaml")[1:] == (12, False)  # the lab's
    assert _conf_home("team/3.yaml")[1:] == (7.5, False)  # train composes it: one deputy or a team
    assert _conf_home("nowhere/probe.yaml") is None


def _private_reaches(path: Path) -> list[str]:
    """Where a module uses another module's underscore names: ``from m import _name``, or ``x._name`` on anything
    but ``self``, ``cls`` or ``super()`` for a ``_name`` the module does not define itself (a def, a class, an
    assignment, ``self._name = ...``). Dunders are no one's private."""
    import ast

    tree = ast.parse(path.read_text())
    own = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            own.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            own.add(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store) and \
                isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
            own.add(node.attr)

    def private(name: str) -> bool:
        return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))

    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            found += [f"from {node.module} import {a.name}" for a in node.names if private(a.name)]
        elif isinstance(node, ast.Attribute) and private(node.attr) and node.attr not in own:
            base = node.value
            if isinstance(base, ast.Name) and base.id in ("self", "cls"):
                continue
            if isinstance(base, ast.Call) and getattr(base.func, "id", None) == "super":
                continue
            found.append(ast.unparse(node))
    return sorted(set(found))


# issue 33 (item 4): inspection/population.py still imports the checkpoint's old private spelling (that file is
# another change's); drop the entry when it imports ``non_finite_tensors``
# logging's FileHandler opens a delayed stream only through _open: a stop's line goes to the log without emit, whose
# own error report would print a traceback on a full disk (runs._to_log_files)
PRIVATE_ALLOWED = {("runs", "handler._open")}


def test_no_module_reaches_into_another_modules_private_names():
    """What a module takes from another is that module's public API (documented: what it takes and returns), never
    an underscore name: renaming a private helper must not break a second module."""
    package = REPO / "inspection"
    reaches = [f"{module}: {reach}" for path in sorted(package.rglob("*.py"))
               for module in [".".join(path.relative_to(package).with_suffix("").parts)]
               for reach in _private_reaches(path) if (module, reach) not in PRIVATE_ALLOWED]
    assert not reaches, "private names used across modules:\n" + "\n".join(reaches)


@pytest.mark.parametrize("source, reach", [
    ("from inspection.env import _check_choice\n", "from inspection.env import _check_choice"),
    ("def f(rta, G, b, u):\n    return rta._solve(G, b, u, continuous=True)\n", "rta._solve"),
    ("def f(rta):\n    return rta._general\n", "rta._general"),
    ("class T:\n    def f(self, mocap):\n        self.mocap._history.clear()\n", "self.mocap._history"),
])
def test_the_private_check_catches_each_reach(tmp_path, source, reach):
    path = tmp_path / "probe.py"
    path.write_text(source)
    assert _private_reaches(path) == [reach]


def test_the_private_check_leaves_a_module_its_own_names(tmp_path):
    path = tmp_path / "probe.py"
    path.write_text("class M:\n    def __init__(self):\n        self._history = []\n"
                    "    def take(self, other):\n        self._history = list(other._history) + [type(other).__name__]\n"
                    "    def _reset(self, td):\n        return super()._reset(td)\n")
    assert _private_reaches(path) == []


def test_code_reads_a_config_as_hydra_composes_it_also_inside_an_entry_point(tmp_path):
    """``runs.composed_group`` (the lab's experiments, the paper env of the team evaluation and the report): the
    group's file through Hydra, its defaults list merged and its ``${...}`` resolved; inside another running Hydra
    (an entry point's stage) it reads inspection's configs and puts that Hydra back."""
    from hydra.core.global_hydra import GlobalHydra

    from inspection import runs

    (tmp_path / "app.yaml").write_text("answer: 42\n")
    runs._composed_group.cache_clear()  # compose now, inside the other Hydra
    with initialize_config_dir(config_dir=str(tmp_path), version_base="1.3"):
        experiment = runs.composed_group("experiment", 4)
        paper = runs.composed_group("env", "paper")
        assert compose("app").answer == 42  # the running Hydra, back
    assert not GlobalHydra.instance().is_initialized()
    # paper Table 4, experiment 4: baseline_all, S_p = 300, S_t = 20; the start every experiment shares comes first
    assert list(experiment)[:2] == ["initial_state", "sun_angle"] and "defaults" not in experiment
    assert experiment["initial_state"] == [21.8, -11.3, 41.8, 0.0, 0.0, 0.0] and experiment["sun_angle"] == 3.42
    assert (experiment["id"], experiment["policy"], experiment["position_scale"], experiment["time_scale"]) == \
        (4, "baseline_all", 300.0, 20.0)
    assert paper == {"reward": "paper", "illumination": True, "crash_radius": 10.0, "max_distance": 1000.0,
                     "max_steps": 1223, "dt": 10.0}  # the paper's env: 1223 steps of 10 s, r_max 1000 m
    with pytest.raises(ValueError, match="conf/experiment has no option '7'"):
        runs.composed_group("experiment", 7)


def test_only_hydra_reads_the_configs():
    """A config is read through Hydra only (an entry point's composition, or ``runs.composed_group``): no other
    module names ``inspection.CONFIG_DIR``, beside which a bare YAML read would skip the defaults lists and the
    ``${...}`` (``conf/env/paper.yaml``'s episode length is one)."""
    import ast

    readers = []
    for path in sorted((REPO / "inspection").rglob("*.py")):
        tree = ast.parse(path.read_text())
        names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)} | \
            {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)} | \
            {a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
        if "CONFIG_DIR" in names:
            readers.append(path.relative_to(REPO).as_posix())
    assert readers == ["inspection/__init__.py", "inspection/runs.py"], readers


def test_each_shared_number_has_one_definition():
    """The paper's 1223 steps, its 1000 m bound and the evaluation seed 2024 are written in inspection/constants.py
    only: the code imports them, the configs read them as ``${inspection.const:NAME}``, and they compose to the
    paper's values."""
    import ast

    import yaml

    found = []
    for path in sorted((REPO / "inspection").rglob("*.py")):
        if path.name == "constants.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and type(node.value) is int and node.value in (1223, 2024):
                found.append(f"{path.name}:{node.lineno}: {node.value}")
            elif isinstance(node, ast.arguments):
                args = node.posonlyargs + node.args
                pairs = [*zip(args[len(args) - len(node.defaults):], node.defaults),
                         *zip(node.kwonlyargs, node.kw_defaults)]
                found += [f"{path.name}:{d.lineno}: max_distance = {d.value}" for a, d in pairs
                          if a.arg == "max_distance" and isinstance(d, ast.Constant)]
            elif isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant) and \
                    any(getattr(t, "id", None) == "MAX_DISTANCE" for t in node.targets):
                found.append(f"{path.name}:{node.lineno}: MAX_DISTANCE = {node.value.value}")
    for path in sorted(CONFIG_DIR.rglob("*.yaml")):
        todo = [("", yaml.safe_load(path.read_text()))]
        while todo:
            key, node = todo.pop()
            if isinstance(node, dict):
                todo += list(node.items())
            elif isinstance(node, list):
                todo += [(key, n) for n in node]
            elif (type(node) is int and node in (1223, 2024)) or (key == "max_distance" and node == 1000):
                found.append(f"{path.relative_to(CONFIG_DIR)}: {key}: {node}")
    assert not found, "write these as inspection.constants' names:\n" + "\n".join(found)
    train, evaluate = composed("train", "+obs=all"), composed("evaluate", "run=x")
    assert (train.env.max_steps, train.env.max_distance, evaluate.seed) == (1223, 1000.0, 2024)
    assert composed("train", "+obs=all", "env=act3").env.max_steps == 1223
    with pytest.raises(Exception, match="inspection.const must name one of"):
        OmegaConf.to_container(OmegaConf.create({"x": "${inspection.const:EPISODE_STEP}"}), resolve=True)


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


@pytest.mark.integration
def test_the_lab_speaks_while_it_flies_the_comparison_without_the_filter(tmp_path):
    """Experiment 2 flies twice (with the filter, then without it): both runs report their ticks, piped."""
    result = subprocess.run(
        [sys.executable, "-m", "inspection.lab", "+experiment=2", "duration=100", "figures=false", "progress=false",
         f"hydra.run.dir={tmp_path / 'run'}"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    lines = (result.stdout + result.stderr).splitlines()
    assert [line for line in lines if "open loop: 500/500 ticks" in line], lines
    assert [line for line in lines if "open loop without the filter: 500/500 ticks" in line], lines


@pytest.mark.parametrize("name", ["train", "evaluate", "reproduce", "lab"])
def test_every_plain_key_of_an_entry_config_can_be_set_from_the_command_line(name):
    """A key written in an entry point's YAML is set as ``key=value``; one that shares its name with a config group
    cannot be (a key ``obs`` beside the obs group: ``obs=none`` fails, "No match in the defaults list"). Each key of
    the file's body, set to its own value, composes."""
    import yaml

    if name == "lab":
        from inspection.lab import schema as lab_schema
        lab_schema.register()
    body = yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text())
    plain = {k: v for k, v in body.items() if k not in ("defaults", "hydra") and not isinstance(v, dict)}
    assert plain, f"{name}.yaml has no plain keys"
    groups = sorted(p.name for p in CONFIG_DIR.iterdir() if p.is_dir() and p.name in plain)
    assert not groups, f"{name}.yaml's keys {groups} share their names with config groups: key=value cannot set them"
    for key, value in plain.items():
        if isinstance(value, str) and (value.startswith("${") or value == "???"):
            continue  # an interpolation or a required value: their own tests
        text = "null" if value is None else f"'{value}'" if isinstance(value, str) else json.dumps(value)
        try:
            composed(name, f"{key}={text}")
        except Exception as error:  # noqa: BLE001 - the key is the message
            raise AssertionError(f"{name}: {key}={text} does not compose: {error}") from None
