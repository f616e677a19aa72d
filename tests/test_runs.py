"""Run folder names (inspection.runs): path-safe, unique per launch, and what Hydra makes of them."""

import os
import subprocess
import sys
import re
from pathlib import Path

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


# ------------------------------------------------------------------- stops
@pytest.mark.parametrize("first, second", [("SIGINT", "SIGINT"), ("SIGTERM", "SIGINT"), ("SIGUSR1", "SIGTERM")])
def test_a_stop_signal_is_a_request_and_a_second_one_stops_at_once(first, second):
    """runs.handling_stops: the first signal only records itself (the loop checkpoints at its next safe point); a
    second raises Stopped where the program is; the handlers before it come back."""
    import os
    import signal

    before = {number: signal.getsignal(number) for number in runs.STOP_SIGNALS}
    with runs.handling_stops():
        assert runs.stop_signal() is None
        os.kill(os.getpid(), getattr(signal, first))
        assert runs.stop_signal() == first  # delivered before os.kill returns (to this, the main thread)
        with pytest.raises(runs.Stopped) as stop:
            os.kill(os.getpid(), getattr(signal, second))
        assert stop.value.status == runs.STOPPED_STATUS == 75
        assert stop.value.line == f"stopped by a second signal ({second}) before the checkpoint of the first ({first})"
    assert runs.stop_signal() is None
    assert {number: signal.getsignal(number) for number in runs.STOP_SIGNALS} == before
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # Ctrl-C outside a run: Python's own


def test_a_handler_of_a_programs_own_gets_the_stop_signal_after_the_stop(capsys):
    """A job launched by submitit has submitit's handler on its signal (it requeues the Slurm job): the stop first
    writes its checkpoint and prints its line, then that handler runs, as it would have without us."""
    import os
    import signal

    heard = []
    before = signal.signal(signal.SIGUSR1, lambda number, frame: heard.append(number))
    try:
        with pytest.raises(runs.Stopped) as stop:
            with runs.handling_stops():
                os.kill(os.getpid(), signal.SIGUSR1)
                assert heard == []  # ours, for now
                raise runs.Stopped("stopped by SIGUSR1 after iteration 3: go on with: ...")
        assert heard == [signal.SIGUSR1] and stop.value.printed
        assert capsys.readouterr().err == "stopped by SIGUSR1 after iteration 3: go on with: ...\n"
        os.kill(os.getpid(), signal.SIGUSR1)  # the program's handler is back
        assert heard == [signal.SIGUSR1] * 2
    finally:
        signal.signal(signal.SIGUSR1, before)


# ------------------------------------------------------------------- refused writes
def test_a_write_to_a_full_disk_names_the_path_and_the_cause_and_keeps_the_previous_file(tmp_path):
    """/dev/full answers every write with ENOSPC, as a full file system does: the temporary file of the atomic
    write is made a link to it. (A file system that fills midway, where torch.save buries the error under its own
    "unexpected pos": tests/test_train.py, a 3 MiB tmpfs.)"""
    import errno
    import os

    import torch

    from inspection.checkpoint import save_checkpoint
    from inspection.runs import CannotWrite

    path = tmp_path / "checkpoints" / "last.pt"
    old = {"format": "inspection-ppo", "weights": torch.arange(4.0)}
    save_checkpoint(path, old)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.symlink_to("/dev/full")
    with pytest.raises(CannotWrite) as refused:
        save_checkpoint(path, {"format": "inspection-ppo", "weights": torch.zeros(100_000)})
    assert refused.value.errno == errno.ENOSPC
    assert str(refused.value) == f"cannot write {str(path)!r}: No space left on device"
    assert torch.equal(torch.load(path, weights_only=True)["weights"], old["weights"])  # the previous file stands
    assert not temporary.exists() and not os.path.lexists(temporary)
    with pytest.raises(CannotWrite) as refused:  # a file where a folder is needed
        runs.atomic_text(path / "inside.txt", "x")
    assert str(refused.value) == f"cannot write {str(path)!r}: File exists (a file where a folder is needed)"


# ------------------------------------------------------------------- a refused launch
HOLDER = r"""
import fcntl, os, sys
folder = sys.argv[1]
descriptor = os.open(os.path.join(folder, ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
os.write(descriptor, f"{os.getpid()}\n".encode())  # as runs.lock_run does
print("holding", flush=True)
sys.stdin.read()  # until the test closes it
"""


@pytest.mark.parametrize("resume", [None, "auto"])
def test_a_launch_refused_for_a_live_run_touches_nothing_of_it(tmp_path, resume):
    """A run's first moments after taking its lock: its folder holds only its record (.hydra), its log and the lock.
    A second launch into that folder is refused, and must leave every file of the first as it was (it used to
    remove the folder, or put its own overrides.yaml in place of the holder's)."""
    import os
    import subprocess
    import sys

    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    for name, text in (("config.yaml", "seed: 1\n"), ("hydra.yaml", "hydra: {}\n"), ("overrides.yaml", "- seed=1\n")):
        (run / ".hydra" / name).write_text(text)
    (run / "train.log").write_text("[the holder's first line]\n")
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(run)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline() == "holding\n"
        files = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
        stamps = {p: p.stat().st_mtime_ns for p in files}
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        env.pop("INSPECTION_TRACEBACK", None)
        refused = subprocess.run([sys.executable, "-m", "inspection.train", "+obs=none", "ppo=fast", "seed=2",
                                  *([f"train.resume={resume}"] if resume else []), f"hydra.run.dir={run}"],
                                 capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
        assert refused.returncode == 2
        assert refused.stderr.strip().splitlines() == [
            f"error: run folder 'run' is in use by another process (pid {holder.pid}): two processes must not write one "
            "run. Wait for it to end (or stop it), then try again."]
        assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == files
        assert {p: p.stat().st_mtime_ns for p in files} == stamps
        assert sorted(p.relative_to(run).as_posix() for p in run.rglob("*")) == sorted(
            p.relative_to(run).as_posix() for p in [*files, run / ".hydra"])  # nothing added
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)


def test_the_go_on_command_reads_as_the_user_typed_it(monkeypatch):
    """quote_numeric_group makes ``team=3`` Hydra's ``team='3'``; the command a stop prints gives it back as typed,
    and quotes what a shell needs quoted."""
    typed = ["+obs=none", "team=3", "team=1,2", "seed=3", "hydra.run.dir=a b"]
    monkeypatch.setattr(sys, "argv", ["prog", *runs.quote_numeric_group(typed, "team")])
    assert runs.quote_numeric_group(typed, "team")[1] == "team='3'"  # what Hydra gets
    # python -m <module> (run with -m) or python prog (in-process): the arguments follow either way
    assert runs.entry_command().endswith(" +obs=none team=3 team=1,2 seed=3 'hydra.run.dir=a b'")


def test_a_refused_write_in_a_background_thread_leaves_its_report_to_the_main_thread():
    """TensorBoard's event writer thread on a full disk keeps its error for the main thread (which ends in one line):
    with the entry points' hook, that thread prints nothing, while any other error of a thread keeps its
    traceback; ``INSPECTION_TRACEBACK=1`` keeps every traceback."""
    script = (
        "import errno, threading\n"
        "from inspection import runs\n"
        "task = runs.one_line_errors(lambda cfg: None)\n"
        "task(None)\n"
        "def fail(error):\n"
        "    t = threading.Thread(target=lambda: (_ for _ in ()).throw(error)); t.start(); t.join()\n"
        "fail(OSError(errno.ENOSPC, 'No space left on device'))\n"
        "print('--', flush=True)\n"
        "fail(ValueError('a bug'))\n"
    )
    ROOT = Path(__file__).resolve().parents[1]
    env = {**os.environ, "INSPECTION_TRACEBACK": "0", "PYTHONPATH": str(ROOT)}
    quiet = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=ROOT)
    assert quiet.returncode == 0, quiet.stderr
    assert "OSError" not in quiet.stderr and "ValueError: a bug" in quiet.stderr, quiet.stderr
    loud = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env={**env, "INSPECTION_TRACEBACK": "1"}, cwd=ROOT)
    assert "OSError: [Errno 28]" in loud.stderr and "ValueError: a bug" in loud.stderr, loud.stderr
