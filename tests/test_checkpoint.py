"""Checkpoints that must not load, and what the loaders and the lab say about them: non-finite weights, symbolic
link loops, empty files, folders where a file belongs. Built from a shipped NNC, no training."""

import os
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir

from inspection import CONFIG_DIR, POLICIES_DIR
from inspection.checkpoint import CHECKPOINT_NAME, load_checkpoint, load_policy
from inspection.lab import __main__ as cli

SHIPPED = POLICIES_DIR / "baseline_none.pt"  # experiment 1's NNC (obs none)


def _compose(*overrides):
    with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
        return compose("lab", overrides=list(overrides))


def _spoiled(path, value: float, key: str = "2.weight"):
    """The shipped NNC with one weight of ``state_dict[key]`` set to ``value``, written to ``path``."""
    checkpoint = torch.load(SHIPPED, weights_only=True)
    weight = checkpoint["state_dict"][key].clone()
    weight[3, 4] = value
    checkpoint["state_dict"][key] = weight
    torch.save(checkpoint, path)
    return path


def lab(*args, cwd):
    return subprocess.run([sys.executable, "-m", "inspection.lab", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})


def error_line(stderr: str, path) -> str:
    """The last line of a failed entry point's stderr that names ``path`` (its message; a traceback may precede it)."""
    return next((line for line in reversed(stderr.splitlines()) if str(path) in line), "")


@pytest.mark.parametrize("value, kind", [(float("nan"), "NaN"), (float("inf"), "infinite")])
def test_non_finite_weights_are_refused_at_load_naming_file_and_tensor(tmp_path, value, kind):
    path = _spoiled(tmp_path / "spoiled.pt", value)
    for load in (load_checkpoint, load_policy):
        with pytest.raises(ValueError) as error:
            load(path)
        message = str(error.value)
        assert str(path) in message and "state_dict['2.weight']: 1 " + kind in message, message
    load_policy(SHIPPED)  # the shipped one itself is fine


@pytest.mark.integration
def test_the_lab_refuses_a_nan_policy_before_it_flies(tmp_path):
    path = _spoiled(tmp_path / "nan.pt", float("nan"))
    run = tmp_path / "run"
    result = lab("+experiment=1", f"policy_path={path}", "duration=20", "progress=false", f"hydra.run.dir={run}",
                 cwd=tmp_path)
    assert result.returncode != 0
    line = error_line(result.stderr, path)
    assert "non-finite weights" in line and "1 NaN" in line, result.stderr[-2000:]
    assert "action must be finite" not in result.stderr
    assert not run.exists(), "a refused launch leaves no run folder"  # no recording.npz of a run that never flew


def test_a_symlink_loop_is_named_as_one(tmp_path):
    loop = tmp_path / "loop"
    os.symlink(loop, loop)
    for given in (loop, loop / "checkpoints" / CHECKPOINT_NAME):
        with pytest.raises(FileNotFoundError) as error:
            load_policy(given)
        message = str(error.value)
        assert "symbolic link loop" in message and str(loop) in message and "no such" not in message, message


def test_a_dangling_symlink_names_its_target(tmp_path):
    link = tmp_path / "link.pt"
    os.symlink(tmp_path / "gone.pt", link)
    with pytest.raises(FileNotFoundError, match="symbolic link to .*gone.pt.*, which does not exist"):
        load_policy(link)


def test_an_empty_checkpoint_file_is_called_empty(tmp_path):
    empty = tmp_path / "empty.pt"
    empty.touch()
    with pytest.raises(ValueError, match=r"'.*empty.pt' is empty \(0 bytes\)"):
        load_policy(empty)


def test_a_folder_where_the_checkpoint_file_belongs_is_called_a_folder(tmp_path):
    (tmp_path / "run" / "checkpoints" / CHECKPOINT_NAME).mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=rf"checkpoints/{CHECKPOINT_NAME}' is a folder, not a checkpoint file"):
        load_policy(tmp_path / "run")


@pytest.mark.integration
def test_the_lab_names_the_policy_path_it_was_given(tmp_path):
    missing = tmp_path / "nothing.pt"
    with pytest.raises(FileNotFoundError) as error:
        cli.make_controller(_compose("+experiment='1'", f"policy_path={missing}"))
    message = str(error.value)
    assert f"policy_path={str(missing)!r}" in message and "baseline_none" not in message, message
    loop = tmp_path / "loop"
    os.symlink(loop, loop)
    with pytest.raises(FileNotFoundError, match=f"policy_path={str(loop)!r}.*symbolic link loop"):
        cli.make_controller(_compose("+experiment='1'", f"policy_path={loop}"))


@pytest.mark.integration
def test_the_lab_says_a_folder_given_as_selected_is_a_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match=f"selected={str(tmp_path)!r} is a folder, not a selected.yaml"):
        cli.make_controller(_compose("+experiment='1'", f"selected={tmp_path}"))


def test_a_checkpoint_write_killed_midway_leaves_the_previous_file(tmp_path):
    """save_checkpoint over an existing checkpoint, dying in the middle of the write (an exception raised while
    the new one is serialized, then a SIGKILL of the writing process there): the previous file is intact."""
    import signal

    from inspection.checkpoint import save_checkpoint

    path = tmp_path / "run" / "checkpoints" / CHECKPOINT_NAME
    save_checkpoint(path, {"iteration": 1, "x": torch.arange(4.0)})
    previous = path.read_bytes()

    class DiesWhenWritten:
        def __reduce__(self):
            raise RuntimeError("killed midway")

    with pytest.raises(RuntimeError, match="killed midway"):
        save_checkpoint(path, {"iteration": 2, "x": torch.zeros(1000), "tail": DiesWhenWritten()})
    assert path.read_bytes() == previous
    script = ("import os, signal, torch\nfrom inspection.checkpoint import save_checkpoint\n"
              "class Dies:\n    def __reduce__(self):\n        os.kill(os.getpid(), signal.SIGKILL)\n"
              f"save_checkpoint({str(path)!r}, {{'iteration': 3, 'x': torch.zeros(10**6), 'tail': Dies()}})\n")
    killed = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert path.read_bytes() == previous
    loaded = torch.load(path, weights_only=True)
    assert loaded["iteration"] == 1 and torch.equal(loaded["x"], torch.arange(4.0))
