"""The launcher behind ``hydra/launcher=slurm`` (docs/cluster.md).

``hydra_plugins.inspection_slurm.slurm_launcher.SlurmLauncher`` hands everything to :func:`launch`."""

from __future__ import annotations

import logging
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from inspection.runs import shown

log = logging.getLogger(__name__)

QUEUE_POLL_MAX_S = 30.0  # squeue at 2, 4, 8, 16 s after the submission, then every 30 s: one call for the whole array
RESULT_POLL_S = 1.0  # how often the result files are looked for (a file system check, no Slurm call)
GONE_POLLS = 2  # a job missing from squeue this many polls in a row without a result has ended without one
ENDED = "ended"  # the state of a job that left the queue when Slurm no longer remembers it (MinJobAge)


def submitit_launcher(params: dict, hydra_context, task_function, config):
    """hydra-submitit-launcher's Slurm launcher with ``params``, set up."""
    from hydra_plugins.hydra_submitit_launcher.submitit_launcher import SlurmLauncher

    launcher = SlurmLauncher(**params)
    launcher.setup(hydra_context=hydra_context, task_function=task_function, config=config)
    return launcher


class Job:
    """An array task: the plugin's job, its failure last in the error file, a requeue from its checkpoint."""

    def __init__(self, launcher):
        self.launcher = launcher

    def __call__(self, overrides: list[str], *rest):
        from hydra.core.utils import JobStatus

        result = self.launcher(overrides, *rest)
        if result.status == JobStatus.FAILED:
            error = failure(result)
            traceback.print_exception(type(error), error, error.__traceback__, file=sys.stderr)
            sys.stderr.flush()
        return result

    def checkpoint(self, overrides: list[str], *rest):
        """submitit's call on Slurm's signal: the job to requeue, with :func:`requeued_overrides`."""
        import submitit

        return submitit.helpers.DelayedSubmission(self, requeued_overrides(overrides, self.launcher.config), *rest)


def failure(result) -> BaseException:
    """The exception a failed Hydra job ended with."""
    try:
        result.return_value
    except BaseException as error:  # noqa: BLE001 - the job's own exception, whatever it is
        return error
    raise ValueError(f"the job did not fail (status {result.status})")


def requeued_overrides(overrides: list[str], config) -> list[str]:
    """A requeued job's overrides, with ``train.resume=auto`` where the entry point has it and the job gave none."""
    from omegaconf import OmegaConf

    given = any(o.lstrip("+~").startswith("train.resume=") for o in overrides)
    if given or OmegaConf.select(config, "train", default=None) is None or "resume" not in config.train:
        return list(overrides)
    return [*overrides, "train.resume=auto"]


def queue_states(array_ids: list[str]) -> dict[str, str] | None:
    """``{job id: state}`` of the array tasks still queued; ``None`` when squeue does not answer."""
    out = subprocess.run(["squeue", "-h", "-r", "-o", "%i|%T", "-j", ",".join(array_ids)], capture_output=True,
                         text=True)
    if out.returncode != 0:
        return {} if "Invalid job id" in out.stderr else None
    rows = (line.strip().partition("|") for line in out.stdout.splitlines())
    return {job_id: state for job_id, _, state in rows if state}


def ended_state(job_id: str) -> str:
    """A job's final state by ``scontrol`` (``FAILED (exit 2)``, ``TIMEOUT``...), :data:`ENDED` once forgotten."""
    out = subprocess.run(["scontrol", "show", "job", "-o", job_id], capture_output=True, text=True)
    fields = dict(item.partition("=")[::2] for item in out.stdout.split()) if out.returncode == 0 else {}
    state = fields.get("JobState", ENDED)
    code = fields.get("ExitCode", "0:0").partition(":")[0]
    return state if code in ("", "0") else f"{state} (exit {code})"


def last_line(path: Path) -> str:
    """The last non-empty line of a job's error file that is not submitit's own, or ``""``."""
    try:
        lines = [line.strip() for line in path.read_text(errors="replace").splitlines()
                 if line.strip() and not line.startswith("submitit ")]
    except OSError:
        return ""
    return lines[-1] if lines else ""


@dataclass
class Outcome:
    """How one job of the sweep ended."""

    number: int
    overrides: str
    job_id: str
    finished: bool
    result: object = None  # the job's hydra JobReturn, when it left one
    reason: str = ""  # why it failed: the state and the error's last line
    log: str = ""  # its error file

    def line(self) -> str:
        head = f"#{self.number} {self.job_id} {self.overrides}"
        if self.finished:
            return f"finished  {head} -> {shown(self.result.hydra_cfg.hydra.runtime.output_dir)}"
        return f"failed    {head}: {self.reason} (log: {shown(self.log)})"


def _outcome(job, number: int, overrides: str) -> Outcome:
    """The outcome of an ended job (a result file, or gone from the queue without one)."""
    from hydra.core.utils import JobStatus

    outcome = Outcome(number, overrides, job.job_id, finished=False, log=str(job.paths.stderr))
    if not job.paths.result_pickle.exists():
        outcome.reason = ended_state(job.job_id)
        line = last_line(job.paths.stderr)
        outcome.reason += f": {line}" if line else ", no result"
        return outcome
    try:
        outcome.result = job.results()[0]
    except Exception as error:  # submitit's own failure (the job's exception outside Hydra, a requeue refused)
        outcome.reason = last_line(job.paths.stderr) or str(error).strip().splitlines()[-1]
        return outcome
    if outcome.result.status == JobStatus.FAILED:
        error = failure(outcome.result)
        outcome.reason = f"{type(error).__name__}: " + (str(error).strip().splitlines() or [""])[0]
        return outcome
    outcome.finished = True
    return outcome


def wait(jobs: list, numbers: list[int], overrides: list[str]) -> list[Outcome]:
    """Wait until every job has a result or left the queue, logging each as it ends."""
    outcomes: dict[int, Outcome] = {}
    missing = {i: 0 for i in range(len(jobs))}  # polls in a row that squeue did not list the job
    array_ids = sorted({job.job_id.split("_")[0] for job in jobs})
    started = next_queue = time.monotonic()
    while len(outcomes) < len(jobs):
        ended = [i for i in missing if jobs[i].paths.result_pickle.exists()]
        if time.monotonic() >= next_queue:
            states = queue_states(array_ids)
            delay = min(QUEUE_POLL_MAX_S, max(2.0, (time.monotonic() - started) / 2))
            if states is not None:
                for i in missing:
                    missing[i] = 0 if jobs[i].job_id in states else missing[i] + 1
                ended += [i for i, count in missing.items() if count >= GONE_POLLS and i not in ended]
                if any(0 < count < GONE_POLLS for count in missing.values()):
                    delay = 2.0  # one gone from the queue: its result file, if it wrote one, shows by then
            next_queue = time.monotonic() + delay
        for i in ended:
            missing.pop(i)
            outcomes[i] = _outcome(jobs[i], numbers[i], overrides[i])
            log.info("%s (%d of %d jobs ended)", outcomes[i].line(), len(outcomes), len(jobs))
        if len(outcomes) < len(jobs):
            time.sleep(RESULT_POLL_S)
    return [outcomes[i] for i in range(len(jobs))]


def summary(sweep_dir: str, outcomes: list[Outcome]) -> str:
    """The sweep in a few lines: how many finished and failed, then one line per job."""
    failed = sum(not o.finished for o in outcomes)
    head = f"sweep {shown(sweep_dir)}: {len(outcomes) - failed} of {len(outcomes)} jobs finished"
    head += f", {failed} failed" if failed else ""
    return "\n".join([head, *(f"  {o.line()}" for o in outcomes)])


def _executor(launcher):
    """The submitit executor of the plugin's settings (as ``BaseSubmititLauncher.launch`` builds it)."""
    import submitit
    from hydra_plugins.hydra_submitit_launcher.config import BaseQueueConf
    from omegaconf import OmegaConf

    params = launcher.params
    init_keys = {"submitit_folder", "max_num_timeout"}
    executor = submitit.AutoExecutor(cluster="slurm", folder=params["submitit_folder"],
                                     slurm_max_num_timeout=params["max_num_timeout"])
    shared = set(OmegaConf.structured(BaseQueueConf).keys())
    executor.update_parameters(**{key if key in shared else f"slurm_{key}": value for key, value in params.items()
                                  if key not in init_keys})
    return executor


def launch(launcher, job_overrides, initial_job_idx: int) -> list:
    """Submit the sweep as one job array, :func:`wait`, print the :func:`summary`; the Hydra results when all
    finished, else exit status 1."""
    from hydra.core.singleton import Singleton
    from hydra.core.utils import filter_overrides

    sweep_dir = Path(str(launcher.config.hydra.sweep.dir))
    sweep_dir.mkdir(parents=True, exist_ok=True)
    if "mode" in launcher.config.hydra.sweep:  # as the plugin does
        sweep_dir.chmod(int(str(launcher.config.hydra.sweep.mode), 8))
    numbers = [initial_job_idx + i for i in range(len(job_overrides))]
    texts = [" ".join(filter_overrides(o)) for o in job_overrides]
    arguments = [(list(o), "hydra.sweep.dir", n, f"job_id_for_{n}", Singleton.get_state())
                 for o, n in zip(job_overrides, numbers)]
    jobs = _executor(launcher).map_array(Job(launcher), *zip(*arguments))
    log.info("submitted %d jobs as Slurm array %s into %s; their logs:", len(jobs), jobs[0].job_id.split("_")[0],
             shown(sweep_dir))
    for job, number, text in zip(jobs, numbers, texts):
        log.info("  #%d %s %s: %s", number, job.job_id, text, shown(job.paths.stdout))
    outcomes = wait(jobs, numbers, texts)
    print(summary(sweep_dir, outcomes), flush=True)
    if not all(o.finished for o in outcomes):
        raise SystemExit(1)
    return [o.result for o in outcomes]
