"""A checkpoint is data, not code: a stored composition that names anything but a registered transform, or
holds a nested ``_target_``, is refused by name through every reader of a checkpoint (load_policy, the
evaluation, the lab), before any work, with nothing run and no file touched; the same file runs only with the
explicit trust setting. Built from a shipped NNC, no training."""

import os
import subprocess
import sys

import pytest
import torch

from inspection import POLICIES_DIR
from inspection.checkpoint import load_checkpoint, load_policy, read_policy
from inspection.factory import UntrustedSpec, build_transform, register_transform, registered_transform
from inspection.rta.transform import SafetyFilter

SHIPPED = POLICIES_DIR / "baseline_none.pt"
TEAM = POLICIES_DIR / "team_3_all.pt"


class _Payload:
    """Unpickling this runs a shell command that creates ``marker`` (what torch.load(weights_only=False) allows)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _cases(tmp_path):
    """(name, malicious transform spec, the file its running would create or change)."""
    payload_marker = tmp_path / "payload_ran"
    payload = tmp_path / "payload.pt"
    torch.save(_Payload(payload_marker), payload)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    run_marker, nested_marker = tmp_path / "subprocess_ran", tmp_path / "nested_ran"
    return [
        ("torch.load", {"_target_": "torch.load", "f": str(payload), "weights_only": False}, payload_marker),
        ("builtins.open", {"_target_": "builtins.open", "file": str(victim), "mode": "w"}, victim),
        ("subprocess.run", {"_target_": "subprocess.run", "args": ["touch", str(run_marker)]}, run_marker),
        ("subprocess.run", {"_target_": "inspection.rta.transform.SafetyFilter",  # nested inside an option
                            "discrete_dt": {"_target_": "subprocess.run", "args": ["touch", str(nested_marker)]}},
         nested_marker),
    ]


def _malicious_run(tmp_path, spec, name="run", team=False):
    """A run folder whose checkpoint is the shipped NNC (``team``: the shipped team of 3, in the one format: its
    composition stored as one deputy's) with ``spec`` in a transform slot of its own."""
    checkpoint = {k: v for k, v in load_checkpoint(TEAM).items() if k not in ("path", "env")} if team else \
        torch.load(SHIPPED, weights_only=True)
    checkpoint["composition"]["transforms"]["mine"] = spec
    run = tmp_path / name
    (run / "checkpoints").mkdir(parents=True)
    torch.save(checkpoint, run / "checkpoints" / "last.pt")
    return run


def _untouched(effect) -> bool:
    return effect.read_text() == "precious" if effect.name == "victim.txt" else not effect.exists()


def _snapshot(folder):
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*")}


def test_load_policy_refuses_each_by_name_and_runs_nothing(tmp_path):
    for i, (name, spec, effect) in enumerate(_cases(tmp_path)):
        run = _malicious_run(tmp_path, spec, f"run{i}")
        before = _snapshot(tmp_path)
        with pytest.raises(UntrustedSpec) as error:
            load_policy(run)
        message = str(error.value)
        assert name in message and "'mine'" in message and "trust" in message, message
        assert "\n" not in message
        assert _untouched(effect) and _snapshot(tmp_path) == before, name


def test_a_team_checkpoint_is_refused_the_same_and_runs_only_when_trusted(tmp_path):
    """A team's stored composition is read by the same rules: each case refused by name, nothing run; trusted, the
    file's torch.load of a pickle runs its shell command."""
    for i, (name, spec, effect) in enumerate(_cases(tmp_path)):
        run = _malicious_run(tmp_path, spec, f"team{i}", team=True)
        before = _snapshot(tmp_path)
        for read in (load_policy, lambda path: read_policy(load_checkpoint(path))):
            with pytest.raises(UntrustedSpec) as error:
                read(run)
            message = str(error.value)
            assert name in message and "'mine'" in message and "trust" in message and "\n" not in message, message
            assert _untouched(effect) and _snapshot(tmp_path) == before, name
    _, spec, marker = _cases(tmp_path)[0]
    composition = read_policy(load_checkpoint(_malicious_run(tmp_path, spec, "team", team=True)),
                              trusted=True).composition
    with pytest.raises(ValueError, match="not a torchrl Transform"):
        composition.build(1)
    assert marker.exists()


def test_trusted_runs_the_same_file(tmp_path):
    """The explicit trust setting is a real switch: the file's torch.load of a pickle runs its shell command (and
    then is no transform; Hydra's own target policy stops subprocess.run, not this)."""
    _, spec, marker = _cases(tmp_path)[0]
    policy = load_policy(_malicious_run(tmp_path, spec), trusted=True)
    with pytest.raises(ValueError, match="not a torchrl Transform"):
        policy.composition.build(1)
    assert marker.exists()


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


@pytest.mark.integration
def test_the_evaluation_and_the_lab_refuse_each_in_one_line(tmp_path):
    for i, (name, spec, effect) in enumerate(_cases(tmp_path)):
        run = _malicious_run(tmp_path, spec, f"run{i}")
        before = _snapshot(tmp_path)
        for entry in (["inspection.evaluate", f"run={run}", "episodes=2", "max_steps=5", "progress=false",
                       f"hydra.run.dir={tmp_path / 'evaluate'}"],
                      ["inspection.lab", "+experiment=1", f"policy_path={run}", "duration=20", "progress=false",
                       f"hydra.run.dir={tmp_path / 'lab'}"]):
            out = _cli(*entry, cwd=tmp_path)
            lines = out.stderr.strip().splitlines()
            assert out.returncode == 2, (entry[0], out.stderr[-2000:])
            assert len(lines) == 1 and name in lines[0] and "trust=true" in lines[0], (entry[0], out.stderr)
            assert _untouched(effect) and _snapshot(tmp_path) == before, (entry[0], name)


@pytest.mark.integration
def test_the_evaluation_refuses_each_in_a_team_checkpoint_in_one_line(tmp_path):
    for i, (name, spec, effect) in enumerate(_cases(tmp_path)):
        run = _malicious_run(tmp_path, spec, f"team{i}", team=True)
        before = _snapshot(tmp_path)
        out = _cli("inspection.evaluate", f"run={run}", "episodes=2", "max_steps=5", "progress=false",
                   f"hydra.run.dir={tmp_path / 'evaluate'}", cwd=tmp_path)
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2, out.stderr[-2000:]
        assert len(lines) == 1 and name in lines[0] and "'mine'" in lines[0] and "trust=true" in lines[0], out.stderr
        assert _untouched(effect) and _snapshot(tmp_path) == before, name


@pytest.mark.integration
def test_the_evaluation_runs_the_file_only_when_trusted(tmp_path):
    _, spec, marker = _cases(tmp_path)[0]
    run = _malicious_run(tmp_path, spec)
    out = _cli("inspection.evaluate", f"run={run}", "episodes=2", "max_steps=5", "progress=false", "trust=true",
               f"hydra.run.dir={tmp_path / 'evaluate'}", cwd=tmp_path)
    assert out.returncode == 2 and "not a torchrl Transform" in out.stderr, out.stderr[-2000:]
    assert marker.exists()


def test_a_team_checkpoint_holding_a_target_is_refused(tmp_path):
    """A team checkpoint keeps env keywords, not transforms; a Hydra node among them is refused all the same."""
    marker = tmp_path / "ran"
    checkpoint = torch.load(TEAM, weights_only=True)
    checkpoint["env"]["reward"] = {"_target_": "subprocess.run", "args": ["touch", str(marker)]}
    torch.save(checkpoint, tmp_path / "last.pt")
    with pytest.raises(ValueError, match="_target_"):
        load_policy(tmp_path / "last.pt")
    assert not marker.exists()


def test_only_transform_classes_of_the_registered_packages_are_registered():
    assert registered_transform("inspection.rta.transform.SafetyFilter") is SafetyFilter
    assert registered_transform("torchrl.envs.transforms.transforms.InitTracker").__name__ == "InitTracker"
    for target in ("inspection.factory.make_env",  # ours, but no Transform class
                   "inspection.runs.atomic_write", "torchrl.envs.TransformedEnv", "os.system",
                   "inspection.lab.__main__.main", "torch.load", "inspection.rta.transform.SafetyFilter.__init__",
                   "SafetyFilter", "", None, 3):
        with pytest.raises(UntrustedSpec):
            registered_transform(target)


def test_a_registered_class_of_ones_own_replays(tmp_path):
    class Mine(SafetyFilter):
        pass

    spec = {"_target_": f"{Mine.__module__}.{Mine.__qualname__}"}
    with pytest.raises(UntrustedSpec):
        build_transform(spec, trusted=False)
    register_transform(Mine)
    assert type(build_transform(spec, trusted=False)) is Mine
    with pytest.raises(ValueError, match="Transform subclass"):
        register_transform(os.system)


def test_an_untrusted_spec_is_built_like_hydra_builds_it():
    """The same options make the same filter through either path (the stored path skips Hydra only)."""
    spec = {"_target_": "inspection.rta.transform.SafetyFilter", "discrete_dt": 10.0, "enabled": True}
    trusted, stored = build_transform(spec), build_transform(spec, trusted=False)
    assert type(trusted) is type(stored) and trusted.rta.discrete_dt == stored.rta.discrete_dt == 10.0
