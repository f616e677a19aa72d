import os

import torch

# Two cores are shared by the whole suite; keep torch from oversubscribing them (one thread per xdist worker).
torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else max(1, min(2, os.cpu_count() or 1)))


from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

OUTPUTS = Path(__file__).resolve().parents[1] / "outputs"


@pytest.hookimpl(tryfirst=True)  # before -m deselects by marks
def pytest_collection_modifyitems(config, items):
    """The test tiers (README "Test"): a test without an ``integration``, ``slow`` or ``cluster`` mark is a ``unit``
    test."""
    for item in items:
        if all(item.get_closest_marker(name) is None for name in ("integration", "slow", "cluster")):
            item.add_marker(pytest.mark.unit)


def _run_folders() -> set[Path]:
    """outputs/<kind>/<date>/<run> (and the levels above): what an entry point launched in the repo adds."""
    return {p for pattern in ("*", "*/*", "*/*/*") for p in OUTPUTS.glob(pattern)}


@pytest.fixture(autouse=True, scope="session")
def the_session_writes_nothing_into_the_repos_outputs():
    """The same for the whole session, module fixtures included (they start before a test's own check)."""
    before = _run_folders()
    yield
    added = sorted(str(p.relative_to(OUTPUTS)) for p in _run_folders() - before)
    assert not added, f"the test session wrote into the repository's outputs/: {added}"


@pytest.fixture(autouse=True)
def writes_nothing_into_the_repos_outputs(the_session_writes_nothing_into_the_repos_outputs):
    """Tests write into temporary folders only (hydra.run.dir=<tmp> or cwd=<tmp>), never into outputs/."""
    before = _run_folders()
    yield
    added = sorted(str(p.relative_to(OUTPUTS)) for p in _run_folders() - before)
    assert not added, f"this test wrote into the repository's outputs/: {added}"


@pytest.fixture
def one_thread():
    """One torch thread for the test: the lab's tensors are tiny, extra threads only contend."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def experiment_config(i: int) -> dict:
    """conf/experiment/<i>.yaml as a dict, composed with its defaults as Hydra composes it."""
    from inspection.lab.emulator import experiment_config as composed

    return composed(i)


@pytest.fixture(autouse=True)
def the_test_leaves_the_standard_streams_as_it_found_them(request):
    """A test (or a library it drives in this process) that leaves sys.stdout / sys.stderr replaced or closed
    breaks every later test that prints, and pytest's own report at the end ("lost sys.stderr"): put them
    back and say which test did it."""
    import sys
    import warnings

    before = sys.stdout, sys.stderr
    yield
    for name, stream in zip(("stdout", "stderr"), before):
        now = getattr(sys, name)
        if now is not stream or getattr(now, "closed", False):
            setattr(sys, name, stream if not getattr(stream, "closed", False) else getattr(sys, f"__{name}__"))
            warnings.warn(f"{request.node.nodeid} left sys.{name} replaced or closed; restored", stacklevel=1)


def train_one_iteration(task: str, run_dir: Path, repo: Path, *overrides: str):
    """``python -m inspection.train +obs=all env=<task> <overrides>``, one tiny iteration into ``run_dir``; returns
    the process (the tasks' integration tests: tests/test_weighted.py, tests/test_sixdof.py)."""
    import subprocess
    import sys

    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "inspection.train", "+obs=all", f"env={task}", "ppo=fast", "ppo.num_envs=4",
         "ppo.batch_size=64", "ppo.minibatch_size=64", "ppo.epochs=1", "train.total_steps=64", "train.eval_episodes=2",
         "env.max_steps=16", "progress=false", "num_threads=1", f"hydra.run.dir={run_dir}", *overrides],
        cwd=repo, env=env, capture_output=True, text=True, timeout=300)


def evaluate_briefly(run_dir: Path, out: Path, repo: Path, env: dict | None = None, episodes: int = 2, rta: str = "off"):
    """``python -m inspection.evaluate run=<run_dir>``, ``episodes`` episodes of 8 steps with the filter ``rta``, no
    figures or export, Hydra's folder in ``out``; asserts it exits 0 and prints a weighted task's W line; returns the
    process."""
    import re
    import subprocess
    import sys

    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"} if env is None else env
    done = subprocess.run(
        [sys.executable, "-m", "inspection.evaluate", f"run={run_dir}", f"episodes={episodes}", "max_steps=8",
         f"rta_settings=[{rta}]", "figures=false", "export=false", "progress=false", f"hydra.run.dir={out}"],
        cwd=repo, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    assert re.search(r"n_p [\d.]+, W [01]\.\d{3}, ΔV", done.stdout + done.stderr), done.stdout[-2000:]
    return done
