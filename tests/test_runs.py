"""Run folder names (inspection.runs): path-safe, unique per launch, and what Hydra makes of them."""

import re

import pytest

from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from inspection.progress import show_bar
from inspection import runs
import inspection.train  # noqa: F401  (registers the resolvers, as the entry points do)
from inspection import CONFIG_DIR

pytestmark = pytest.mark.integration  # the entry points, run as a user runs them (README: test tiers)

SAFE = re.compile(r"[A-Za-z0-9._-]+")


def test_path_safe_keeps_only_characters_an_override_value_takes_unquoted():
    assert runs.path_safe("+obs-all_seed-3") == "obs-all_seed-3"
    assert runs.path_safe("+experiment-'2'_loop-closed") == "experiment-2_loop-closed"
    assert runs.path_safe("rta-[false,true]_x-a b=c") == "rta-false-true-_x-a-b-c"
    assert runs.path_safe("policy_path-/tmp/p/none.pt") == "policy_path-tmp-p-none.pt"
    assert runs.path_safe(".hidden") == "hidden"
    long = runs.path_safe("k-" + "v" * 300)
    assert len(long) == runs.MAX_NAME and SAFE.fullmatch(long) and long != runs.path_safe("k-" + "v" * 299)
    assert runs.join_name("12-00-00-abcdef", "") == "12-00-00-abcdef"
    assert runs.join_name(3, "+obs-all") == "3_obs-all"


def _dirs(config_name: str, *overrides: str) -> dict:
    from inspection import schema
    from inspection.lab import schema as lab_schema

    schema.register()
    lab_schema.register()  # the lab's config schema (its entry point registers it; a test on its own must too)
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config_name, overrides=list(overrides), return_hydra_config=True)
    OmegaConf.update(cfg, "hydra.job.num", 0, force_add=True)
    return {"run": cfg.hydra.run.dir, "sweep": cfg.hydra.sweep.dir, "subdir": cfg.hydra.sweep.subdir}


def test_each_entry_point_names_its_folders_safely_and_uniquely():
    for name, overrides in (("train", ["+obs=all", "seed=3", "num_threads=1"]),
                            ("evaluate", ["run=outputs/train/x", "episodes=5"]),
                            ("lab", ["+experiment='2'", "seed=1", "loop=closed"])):
        first, second = _dirs(name, *overrides), _dirs(name, *overrides)
        assert first["run"] != second["run"] and first["sweep"] != second["sweep"]  # a fresh id per launch
        for value in first.values():
            assert all(SAFE.fullmatch(part) for part in value.split("/")), value
    assert _dirs("train", "+obs=all", "seed=3", "num_threads=1")["run"].endswith("_obs-all_seed-3")
    assert _dirs("lab", "+experiment='2'", "seed=1")["subdir"] == "0_experiment-2_seed-1"
    assert _dirs("evaluate", "run=outputs/train/x", "episodes=5")["run"].endswith("_episodes-5")


def test_progress_auto_shows_in_a_terminal_only_and_never_in_ci(monkeypatch):
    import io
    import os
    import sys

    import pytest

    main, secondary = os.openpty()
    terminal = os.fdopen(secondary, "w")
    try:
        monkeypatch.delenv("CI", raising=False)
        monkeypatch.setattr(sys, "stderr", terminal)
        assert show_bar("auto")
        monkeypatch.setenv("CI", "true")
        assert not show_bar("auto") and show_bar(True)
        monkeypatch.delenv("CI")
        monkeypatch.setattr(sys, "stderr", io.StringIO())
        assert not show_bar("auto") and not show_bar(False) and show_bar(True)
        with pytest.raises(ValueError, match="progress must be one of \\[true, false, 'auto'\\], got 'yes'"):
            show_bar("yes")
    finally:
        terminal.close()
        os.close(main)


def test_a_write_that_dies_midway_leaves_the_previous_file(tmp_path):
    """runs.atomic_write: an exception inside the write, or a SIGKILL of the writing process, leaves the file as
    it was and (for the exception) no temporary; every figure, table and checkpoint goes through it."""
    import signal
    import subprocess
    import sys

    from inspection.runs import atomic_text, atomic_write

    path = atomic_text(tmp_path / "table.md", "old\n")

    def dies(file):
        file.write(b"half of the new ")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        atomic_write(path, dies)
    assert path.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == ["table.md"]
    # a real kill -9 in the middle of the write: the previous file stands (a temporary may remain, never the file)
    script = ("import os, signal, sys\nfrom inspection.runs import atomic_write\n"
              "def write(f):\n    f.write(b'half'); f.flush(); os.kill(os.getpid(), signal.SIGKILL)\n"
              f"atomic_write({str(path)!r}, write)\n")
    killed = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert killed.returncode == -signal.SIGKILL
    assert path.read_text() == "old\n"
