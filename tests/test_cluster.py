"""Sweeps on a real Slurm (the ``cluster`` tier, docs/cluster.md): ``pytest -m cluster``.

The session fixture starts the one-node cluster of ``scripts/slurm_local.sh`` (installing it on a Debian machine
where it is missing) and fails when it cannot: the tier is run on purpose, never skipped. Every test launches
``python -m inspection.train -m hydra/launcher=slurm ...`` as a user does, and reads what Slurm left: the run
folders, the TensorBoard events, each job's Slurm output files, the launching command's summary.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from inspection.checkpoint import load_checkpoint

pytestmark = pytest.mark.cluster

REPO = Path(__file__).resolve().parents[1]
BATCH = 1024  # steps per iteration of SMALL: 8 envs x 128 steps
SMALL = ["ppo=fast", "ppo.num_envs=8", f"ppo.batch_size={BATCH}", "ppo.minibatch_size=512", "ppo.epochs=2",
         "train.eval_episodes=0", "progress_every=0.01"]  # a progress line every iteration


@pytest.fixture(scope="session")
def slurm():
    """The local cluster, started (or found running) by the script a user runs."""
    result = subprocess.run(["bash", str(REPO / "scripts" / "slurm_local.sh"), "start"], capture_output=True, text=True,
                            timeout=900)
    if result.returncode != 0:
        pytest.fail(f"scripts/slurm_local.sh start failed ({result.returncode}):\n{result.stdout}\n{result.stderr}")
    partition = subprocess.run(["sinfo", "-h", "-o", "%P %a"], capture_output=True, text=True, check=True).stdout
    assert "local* up" in partition, partition


@pytest.fixture(autouse=True)
def no_job_outlives_its_test(tmp_path):
    """A test that fails midway leaves no job of its own on the cluster (its jobs run in its temporary folder)."""
    yield
    queued = subprocess.run(["squeue", "-h", "-o", "%A %Z"], capture_output=True, text=True).stdout.split("\n")
    mine = [line.split()[0] for line in queued if line.strip() and line.split()[1].startswith(str(tmp_path))]
    if mine:
        subprocess.run(["scancel", *mine])


def command(*args: str) -> list[str]:
    return [sys.executable, "-m", "inspection.train", "-m", "hydra/launcher=slurm", *args]


def environment() -> dict:
    # the jobs inherit the launching command's environment (sbatch --export=ALL), the source tree on PYTHONPATH too
    return {**os.environ, "HYDRA_FULL_ERROR": "0", "PYTHONPATH": str(REPO)}


def sweep(cwd: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(command(*args), cwd=cwd, env=environment(), capture_output=True, text=True, timeout=timeout)


def job_logs(output: str) -> dict[int, Path]:
    """``{job number: its Slurm output file}`` from the launching command's lines ``#<n> <id> <overrides>: <file>``
    (``<id>``: ``<array>_<n>``, or the job's own id when the sweep is one job)."""
    return {int(n): Path(path) for n, path in re.findall(r"#(\d+) \d+(?:_\d+)? .*?: (\S+_log\.out)$", output, re.M)}


def run_folders(sweep_dir: Path) -> list[Path]:
    return sorted(p for p in sweep_dir.iterdir() if p.is_dir() and not p.name.startswith("."))


def loss_steps(run: Path) -> list[int]:
    events = EventAccumulator(str(run), size_guidance={"scalars": 0})
    events.Reload()
    return [event.step for event in events.Scalars("loss/objective")]


def loss_values(run: Path) -> dict[int, float]:
    events = EventAccumulator(str(run), size_guidance={"scalars": 0})
    events.Reload()
    return {event.step: event.value for event in events.Scalars("loss/objective")}


def project_lines(log: Path) -> list[str]:
    """The job's own lines of its Slurm output, without submitit's."""
    return [line for line in log.read_text().splitlines() if line.strip() and "submitit" not in line]


def test_a_two_seed_sweep_runs_as_a_job_array(slurm, tmp_path):
    result = sweep(tmp_path, "+obs=all", "seed=0,1", *SMALL, f"train.total_steps={3 * BATCH}",
                   "hydra.sweep.dir=sweep")
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "sweep sweep: 2 of 2 jobs finished" in result.stdout
    assert "sacct" not in output and "accounting" not in output  # nothing about the cluster keeping no accounting
    runs = run_folders(tmp_path / "sweep")
    assert [r.name[:2] + r.name[-6:] for r in runs] == ["0_seed-0", "1_seed-1"]
    for seed, run in enumerate(runs):
        checkpoint = load_checkpoint(run)
        assert checkpoint["finished"] and checkpoint["collected_steps"] == 3 * BATCH
        assert checkpoint["config"]["seed"] == seed
        assert loss_steps(run) == [BATCH, 2 * BATCH, 3 * BATCH]  # one point per iteration, step = steps collected
    logs = job_logs(output)
    assert sorted(logs) == [0, 1]
    array = logs[0].parent.name.split("_")[0]
    script = (tmp_path / "sweep" / ".submitit" / array / f"{array}_submission.sh").read_text()
    assert "#SBATCH --array=0-1%2" in script and "#SBATCH --cpus-per-task=1" in script
    for seed, log in logs.items():
        lines = project_lines(tmp_path / log)
        # the folder first, then a plain progress line per iteration (no terminal: no bar), the last at the end
        assert lines[0].endswith(f"run {runs[seed].relative_to(tmp_path)}: obs=all seed={seed} ppo=fast rta=off, "
                                 f"3 iterations of {BATCH} steps on cpu, threads=1"), lines[0]
        progress = [line for line in lines if f"train obs=all seed={seed}: " in line]
        assert [re.search(r": (\d+)/3072 steps", line).group(1) for line in progress] == ["1024", "2048", "3072"]
        assert lines[-1] == f"wrote {runs[seed].relative_to(tmp_path)} (checkpoints/last.pt, TensorBoard events)"


def test_a_population_trains_as_one_slurm_job(slurm, tmp_path):
    result = sweep(tmp_path, "+obs=none", "seed=4", "train.population=2", *SMALL, f"train.total_steps={2 * BATCH}",
                   "hydra.sweep.dir=sweep")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "sweep sweep: 1 of 1 jobs finished" in result.stdout
    (job,) = run_folders(tmp_path / "sweep")
    lines = project_lines(tmp_path / job_logs(result.stdout)[0])
    assert f"population {job.relative_to(tmp_path)}: 2 members (seed-4, seed-5) of obs=none ppo=fast rta=off" in lines[0]
    for seed in (4, 5):  # members seed..seed+K-1, each a run folder of its own
        member = job / f"seed-{seed}"
        checkpoint = load_checkpoint(member)
        assert checkpoint["finished"] and checkpoint["collected_steps"] == 2 * BATCH
        assert checkpoint["config"]["seed"] == seed
        assert loss_steps(member) == [BATCH, 2 * BATCH]


def test_two_jobs_in_one_folder_one_is_refused_by_the_run_lock(slurm, tmp_path):
    """Two array tasks, one folder (``hydra.sweep.subdir`` without the job number): the run lock holds across the
    two Slurm jobs; the one refused ends its error file with the one-line error naming the holder's pid."""
    cpus = int(subprocess.run(["sinfo", "-h", "-o", "%c"], capture_output=True, text=True).stdout.split()[0])
    assert cpus >= 2, f"two jobs at once need 2 CPUs on the node, it has {cpus}"
    steps = 30 * BATCH  # long enough that the second job starts while the first trains
    result = sweep(tmp_path, "+obs=none", "seed=0,1", *SMALL, f"train.total_steps={steps}", "hydra.sweep.dir=sweep",
                   "hydra.sweep.subdir=same")
    output = result.stdout + result.stderr
    assert result.returncode == 1, output
    assert "sweep sweep: 1 of 2 jobs finished, 1 failed" in result.stdout
    run = tmp_path / "sweep" / "same"
    left = sorted(p.name for p in run.iterdir())
    checkpoint = load_checkpoint(run)
    assert checkpoint["finished"] and checkpoint["collected_steps"] == steps
    winner = checkpoint["config"]["seed"]
    events = list(run.glob("events.out.tfevents.*"))
    assert len(events) == 1, f"one events file in {run}, found {left}"
    (events,) = events
    pid = events.name.split(".")[-2]  # the writer's process: events.out.tfevents.<time>.<host>.<pid>.0
    refused = job_logs(output)[1 - winner].with_name(job_logs(output)[1 - winner].name.replace(".out", ".err"))
    error = (f"error: run folder 'sweep/same' is in use by another process (pid {pid}): two processes must not "
             "write one run. Wait for it to end (or stop it), then try again.")
    assert (tmp_path / refused).read_text().splitlines()[-1] == error
    failed = [line for line in result.stdout.splitlines() if line.startswith("  failed ")]
    assert len(failed) == 1 and f"#{1 - winner} " in failed[0] and f"FAILED (exit 2): {error}" in failed[0]


def test_a_job_that_fails_with_an_exception_ends_its_error_file_with_it(slurm, tmp_path):
    """Hydra hands a job's exception back to the launching command only; the launcher writes it into the job's own
    error file too, and the summary names it."""
    broken = "+transforms.broken={_target_: torchrl.envs.transforms.RenameTransform, in_keys: [nothing], out_keys: [x]}"
    result = sweep(tmp_path, "+obs=none", "seed=0", *SMALL, f"train.total_steps={BATCH}", broken, "hydra.sweep.dir=sweep")
    output = result.stdout + result.stderr
    assert result.returncode == 1, output
    error_file = tmp_path / job_logs(output)[0].with_name(job_logs(output)[0].name.replace(".out", ".err"))
    lines = error_file.read_text().splitlines()
    assert "Traceback (most recent call last):" in lines
    assert lines[-1].startswith("KeyError: 'key \"nothing\" not found in TensorDict"), lines[-1]
    assert re.search(r"^  failed    #0 \d+ .*: KeyError: 'key \"nothing\" not found", result.stdout, re.M), result.stdout


def wait_for_checkpoint(run: Path, steps: int, process: subprocess.Popen, timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert process.poll() is None, process.communicate()
        path = run / "checkpoints" / "last.pt"
        if path.is_file() and load_checkpoint(run)["collected_steps"] >= steps:
            return
        time.sleep(0.5)
    raise AssertionError(f"no checkpoint of {steps} steps in {run} after {timeout} s")


def job_state(job_id: str) -> str:
    out = subprocess.run(["squeue", "-h", "-o", "%T", "-j", job_id], capture_output=True, text=True).stdout.strip()
    return out or "gone"


def resumed_at(log: Path) -> int:
    (match,) = re.findall(r"resuming \S+ at iteration (\d+), ", log.read_text())
    return int(match)


def test_scancel_then_the_same_command_goes_on_from_the_checkpoint(slurm, tmp_path):
    """``scancel`` mid-run: the launching command ends (no wait for a result that never comes) and says the job
    was cancelled; the same command again, with ``train.resume=auto`` in a fixed sweep folder, goes on from the
    last checkpoint. The first budget is far more than the job trains in the KillWait between scancel's SIGTERM
    and its SIGKILL, on any machine; the relaunch gives a smaller one (a budget may change on resume) to stay short."""
    args = ["+obs=none", "seed=0", *SMALL, "train.checkpoint_every=1", "train.resume=auto", "hydra.sweep.dir=sweep"]
    process = subprocess.Popen(command(*args, f"train.total_steps={1000 * BATCH}"), cwd=tmp_path, env=environment(),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        run = None
        deadline = time.monotonic() + 120
        while run is None and time.monotonic() < deadline:
            folders = run_folders(tmp_path / "sweep") if (tmp_path / "sweep").is_dir() else []
            run = folders[0] if folders else time.sleep(0.5)
        wait_for_checkpoint(run, 2 * BATCH, process)
        (job_id,) = [p.name for p in (tmp_path / "sweep" / ".submitit").iterdir() if p.is_dir()]  # one job: no array
        subprocess.run(["scancel", job_id], check=True)
        output, _ = process.communicate(timeout=180)
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            process.wait(timeout=30)
    assert process.returncode == 1, output
    assert "sweep sweep: 0 of 1 jobs finished, 1 failed" in output
    assert re.search(rf"failed    #0 {job_id} .*: CANCELLED", output), output
    stopped_at = load_checkpoint(run)["collected_steps"]
    assert stopped_at >= 2 * BATCH and not load_checkpoint(run)["finished"]

    steps = stopped_at + 3 * BATCH
    result = sweep(tmp_path, *args, f"train.total_steps={steps}")
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "sweep sweep: 1 of 1 jobs finished" in result.stdout
    assert resumed_at(tmp_path / job_logs(output)[0]) == stopped_at // BATCH
    checkpoint = load_checkpoint(run)
    assert checkpoint["finished"] and checkpoint["collected_steps"] == steps
    # one point per iteration: what the killed job logged after its last checkpoint is purged
    assert loss_steps(run) == list(range(BATCH, steps + 1, BATCH))


STEPS = 30 * BATCH
RESUMABLE = ["+obs=none", "seed=0", *SMALL, f"train.total_steps={STEPS}", "train.checkpoint_every=1"]


def test_submitits_signal_requeues_the_job_and_it_goes_on(slurm, tmp_path):
    """The signal Slurm sends ``signal_delay_s`` before the time limit (or on preemption), SIGUSR2 for submitit:
    training writes its checkpoint at the end of the iteration in progress, submitit requeues the job and, given no
    ``train.resume``, it goes on from that checkpoint (``train.resume=auto`` added by the launcher), to the full
    budget, in the same launching command: every TensorBoard step once, and up to the stop every logged loss bit for
    bit that of the same run trained without a stop."""
    process = subprocess.Popen(command(*RESUMABLE, "hydra.sweep.dir=sweep"), cwd=tmp_path, env=environment(),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list((tmp_path / "sweep").glob("0_*")) and time.monotonic() < deadline:
            time.sleep(0.5)
        (run,) = run_folders(tmp_path / "sweep")
        wait_for_checkpoint(run, 2 * BATCH, process)
        (job_id,) = [p.name for p in (tmp_path / "sweep" / ".submitit").iterdir() if p.is_dir()]  # one job: no array
        subprocess.run(["scancel", "--signal=USR2", job_id], check=True)
        deadline = time.monotonic() + 60
        while job_state(job_id) != "PENDING" and time.monotonic() < deadline:
            time.sleep(0.5)
        assert job_state(job_id) == "PENDING"  # requeued (it starts again cred_expire, 30 s here, later)
        stopped_at = load_checkpoint(run)["collected_steps"]
        output, _ = process.communicate(timeout=240)
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            process.wait(timeout=30)
    assert process.returncode == 0, output
    assert "sweep sweep: 1 of 1 jobs finished" in output
    log = tmp_path / job_logs(output)[0]
    assert "Caught signal SIGUSR2" in log.read_text() and "this job is preempted" in log.read_text()
    assert resumed_at(log) == stopped_at // BATCH >= 2
    checkpoint = load_checkpoint(run)
    assert checkpoint["finished"] and checkpoint["collected_steps"] == STEPS
    (record,) = (run / ".hydra").glob("resume-*/overrides.yaml")  # the requeued job's launch, beside the first's
    assert "train.resume=auto" in record.read_text()
    assert loss_steps(run) == list(range(BATCH, STEPS + 1, BATCH))  # no step twice, none missing
    alone = subprocess.run([sys.executable, "-m", "inspection.train", *RESUMABLE, "hydra.run.dir=alone"], cwd=tmp_path,
                           env=environment(), capture_output=True, text=True, timeout=300)
    assert alone.returncode == 0, alone.stderr[-2000:]
    uninterrupted = load_checkpoint(tmp_path / "alone")
    assert (uninterrupted["iteration"], uninterrupted["collected_steps"]) == (checkpoint["iteration"], STEPS)
    # up to the stop it is the same run, bit for bit; after it the episodes in flight start again (a checkpoint
    # holds the learner and the random streams, not the envs' mid-episode states), so it goes on as another sample
    ours, theirs = loss_values(run), loss_values(tmp_path / "alone")
    assert [ours[s] for s in sorted(ours) if s <= stopped_at] == [theirs[s] for s in sorted(theirs) if s <= stopped_at]
