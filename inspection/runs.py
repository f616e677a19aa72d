"""Run folders of the Hydra entry points: the lock, atomic writes, stop signals, failed starts, one-line errors.

Why: docs/training.md#stopping-and-going-on.
"""

from __future__ import annotations

import contextlib
import copy
import errno
import fcntl
import functools
import hashlib
import logging
import os
import re
import secrets
import shlex
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from omegaconf import OmegaConf

from inspection.constants import constant, renamed

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"
MAX_NAME = 120  # characters of a folder name (file systems allow 255 bytes)
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
_TEMPORARY = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp$")  # save_checkpoint's ``.<name>.<pid>.tmp``


STOPPED_STATUS = 75  # the exit status of a run stopped by a signal (sysexits' EX_TEMPFAIL: go on later)
WRITE_FAILED_STATUS = 1  # the exit status of a write the system refused (one line; other failures: a traceback)
# SIGUSR2: submitit's before a Slurm time limit; its handler (the requeue) runs after the checkpoint
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2)


class RunInUse(RuntimeError):
    """Another live process holds the run folder."""


class CannotWrite(OSError):
    """The system refused to write ``filename`` (``strerror``: the cause, ``errno`` its number)."""

    def __str__(self) -> str:
        return f"cannot write {shown(self.filename)!r}: {self.strerror}"


class Stopped(BaseException):
    """A command ended early: ``line`` (what happened, how to go on), exit ``status``. A ``BaseException``, so that
    a sweep's launcher stops."""

    def __init__(self, line: str, status: int = STOPPED_STATUS):
        super().__init__(line)
        self.line, self.status, self.printed = line, status, False


def path_safe(text: str) -> str:
    """``text`` in letters, digits, ``.``, ``_``, ``-`` (``+obs-all`` -> ``obs-all``), never hidden, <= 120 chars."""
    text = _UNSAFE.sub("-", re.sub(r"[+~'\"]", "", str(text)))
    text = re.sub(r"-{2,}", "-", text).strip("-_.")
    if len(text) > MAX_NAME:  # keep it unique: a digest of the whole stands in for the cut tail
        text = text[: MAX_NAME - 7] + "-" + hashlib.sha1(text.encode()).hexdigest()[:6]
    return text


def join_name(*parts) -> str:
    return "_".join(p for p in (path_safe(part) for part in parts if part is not None) if p)


def resumable_folder(resume: str | None) -> Path | None:
    """The run folder of a ``train.resume`` value when it holds a checkpoint, else ``None``."""
    if resume is None or str(resume) == "":
        return None
    path = Path(str(resume)).expanduser()
    if path.is_file():
        path = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    elif path.name == "checkpoints":
        path = path.parent
    return path if (path / "checkpoints").is_dir() else None


def register_resolvers() -> None:
    """Register (idempotent) the resolvers ``inspection.run_id`` (6 hex digits a launch), ``join``, ``resume_dir``,
    ``const``, ``variant``."""
    OmegaConf.register_new_resolver("inspection.run_id", lambda: secrets.token_hex(3), use_cache=True, replace=True)
    OmegaConf.register_new_resolver("inspection.join", join_name, replace=True)
    # a resumed run's folder (a Path: never falsy), else the new one
    OmegaConf.register_new_resolver("inspection.resume_dir", lambda resume, new: str(resumable_folder(resume) or new),
                                    replace=True)
    OmegaConf.register_new_resolver("inspection.const", constant, replace=True)
    OmegaConf.register_new_resolver("inspection.variant", _task_variant, replace=True)


def _task_variant(task: str, variant: str) -> str:
    """``${inspection.variant:${env.task},all}``: :func:`inspection.task.task_variant`."""
    from inspection.task import task_variant  # torch, only when a config asks

    return task_variant(task, variant)


def composed_group(group: str, option: str | int, primary: str | None = None) -> dict:
    """The group's node of ``+<group>=<option>`` as Hydra composes it (resolved, plain containers), also inside a
    running entry point; ``primary``: onto ``conf/<primary>.yaml``. ``ValueError`` for an unknown option."""
    if not re.fullmatch(r"[\w.-]+", str(option)) or not re.fullmatch(r"[\w/]+", group):
        raise ValueError(f"a config group and option are names ([A-Za-z0-9_.-]), got {group!r} and {option!r}")
    return copy.deepcopy(_composed_group(group, str(option), primary))


@functools.cache
def _composed_group(group: str, option: str, primary: str | None) -> dict:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import MissingConfigException

    from inspection import CONFIG_DIR

    register_resolvers()
    running = GlobalHydra.instance().hydra  # an entry point's, while one runs
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            cfg = compose(primary, overrides=[f"+{group}='{option}'"])
    except MissingConfigException:
        raise ValueError(f"conf/{group} has no option {option!r}") from None
    finally:
        if running is not None:
            GlobalHydra.instance().clear()
            GlobalHydra.instance().initialize(running)
    node = OmegaConf.select(cfg, group.replace("/", "."))
    return OmegaConf.to_container(node, resolve=True)


def shown(path: str | Path) -> str:
    """``path`` relative to the working directory when below it, else absolute."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _holder(lock_file: Path) -> str:
    try:
        return lock_file.read_text().strip() or "unknown"
    except OSError:
        return "unknown"


@contextlib.contextmanager
def lock_run(folder: str | Path) -> Iterator[Path]:
    """Hold ``<folder>/.lock`` while the block writes the run; :class:`RunInUse` if a live process has it."""
    folder = Path(folder)
    lock_file = folder / LOCK_NAME
    try:
        folder.mkdir(parents=True, exist_ok=True)
        descriptor = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as error:
        if not _write_refused(error):
            raise
        raise _refused(lock_file if error.filename is None else Path(error.filename), error) from None
    try:
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            if error.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            raise RunInUse(
                f"run folder {shown(folder)!r} is in use by another process (pid {_holder(lock_file)}): two processes "
                "must not write one run. Wait for it to end (or stop it), then try again."
            ) from None
        os.ftruncate(descriptor, 0)
        os.write(descriptor, f"{os.getpid()}\n".encode())
        yield folder
    finally:
        os.close(descriptor)  # releases the lock; the file stays (removing it would race a waiting process)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_orphaned_temporaries(folder: str | Path) -> None:
    """Delete the ``.<name>.<pid>.tmp`` files that dead processes left in ``folder`` mid-write."""
    folder = Path(folder)
    for path in sorted(folder.glob(".*.tmp")) if folder.is_dir() else []:
        match = _TEMPORARY.match(path.name)
        if match and int(match["pid"]) != os.getpid() and not _alive(int(match["pid"])):
            path.unlink(missing_ok=True)
            log.info("removed %s, left by process %s, which died while writing it", path, match["pid"])


START_FILES = (".hydra", LOCK_NAME)  # what a launch writes before the work (with its log file)


def own_files(folder: str | Path, log_name: str) -> set[str]:
    """The files of ``folder`` (recursively, relative paths) other than a launch's record, log and lock."""
    folder = Path(folder)
    if not folder.is_dir():
        return set()
    skipped = (*START_FILES, log_name)
    return {str(p.relative_to(folder)) for p in folder.rglob("*")
            if not p.is_dir() and p.relative_to(folder).parts[0] not in skipped}


def _remove_empty_parents(folder: Path) -> None:
    """Remove the empty folders above ``folder`` up to the working directory (else only its parent)."""
    cwd = Path.cwd().resolve()
    folder = folder.resolve()
    parents = list(folder.parents)
    below = cwd in parents
    for parent in parents[:parents.index(cwd)] if below else parents[:1]:
        try:
            parent.rmdir()  # only if empty
        except OSError:
            return


def discard_failed_start(output_dir: str | Path, output_subdir: str | None, log_name: str,
                         before: set[str] | None = None, folder: bool = True) -> None:
    """Remove what a launch that wrote nothing of its own created: a new run's folder, or a resumed run's record
    ``output_subdir`` while its files are ``before``. Hold the lock (``folder=False``: only the record goes)."""
    output_dir = Path(output_dir)
    if not output_dir.is_dir():
        return
    record = Path(output_subdir) if output_subdir else None
    if record is not None and record.parts[:1] == (".hydra",) and len(record.parts) > 1:
        if before is None or own_files(output_dir, log_name) == before:
            shutil.rmtree(output_dir / record, ignore_errors=True)
        with contextlib.suppress(OSError):
            (output_dir / ".hydra").rmdir()  # only if no other launch recorded itself
        if (output_dir / ".hydra").exists():
            return
    if folder and not own_files(output_dir, log_name):
        shutil.rmtree(output_dir, ignore_errors=True)
        _remove_empty_parents(output_dir)


def record_subdir(resume) -> str:
    """Where a launch records its config: ``.hydra`` of a new run, ``.hydra/resume-<stamp>`` of a resumed one."""
    if resumable_folder(resume) is None:
        return ".hydra"
    return f".hydra/resume-{time.strftime('%Y-%m-%d_%H-%M-%S')}-{secrets.token_hex(3)}"


def record_launch(folder: str | Path, subdir: str, task_cfg) -> None:
    """Write Hydra's record of this launch (``config.yaml``, ``hydra.yaml``, ``overrides.yaml``) to
    ``<folder>/<subdir>``."""
    from hydra.core.hydra_config import HydraConfig

    hydra = HydraConfig.get()
    where = Path(folder) / subdir
    atomic_text(where / "config.yaml", OmegaConf.to_yaml(task_cfg))
    atomic_text(where / "hydra.yaml", OmegaConf.to_yaml(OmegaConf.create({"hydra": hydra})))
    atomic_text(where / "overrides.yaml", OmegaConf.to_yaml(OmegaConf.create(list(hydra.overrides.task))))


@contextlib.contextmanager
def discarded_on_failure() -> Iterator[None]:
    """In a Hydra job, on an exception: :func:`discard_failed_start`, then re-raise."""
    from hydra.core.hydra_config import HydraConfig

    try:
        yield
    except BaseException as error:
        hydra = HydraConfig.get()
        discard_failed_start(hydra.runtime.output_dir, hydra.output_subdir, f"{hydra.job.name}.log",
                             folder=not isinstance(error, RunInUse))
        raise


class _Watched:
    """A file whose ``write`` keeps its OSError, for a serializer (``torch.save``) that raises its own instead."""

    def __init__(self, file):
        self.file, self.error = file, None

    def write(self, data):
        try:
            return self.file.write(data)
        except OSError as error:
            self.error = error
            raise

    def __getattr__(self, name):
        return getattr(self.file, name)


def _refused(path: Path, error: OSError) -> CannotWrite:
    cause = error.strerror or os.strerror(error.errno or 0)
    if error.errno in (errno.EEXIST, errno.ENOTDIR):
        cause += " (a file where a folder is needed)"
    return CannotWrite(error.errno, cause, str(error.filename or path))


def atomic_write(path: str | Path, write) -> Path:
    """Write ``path`` by ``write(file)`` (binary) beside it, fsync, ``os.replace``: a kill leaves the previous file or
    none; a refused write raises :class:`CannotWrite`."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    watched = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(temporary, "wb") as file:
            watched = _Watched(file)
            write(watched)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except OSError as error:
        raise _refused(path if error.filename is None else Path(error.filename), error) from None
    except Exception:
        if watched is not None and watched.error is not None:
            raise _refused(path, watched.error) from None
        raise
    finally:
        with contextlib.suppress(OSError):
            temporary.unlink(missing_ok=True)
    return path


def atomic_text(path: str | Path, text: str) -> Path:
    """:func:`atomic_write` of ``text`` (UTF-8)."""
    return atomic_write(path, lambda file: file.write(text.encode()))


def check_writable(folder: str | Path) -> None:
    """Make ``folder`` and write (and remove) a probe: :class:`CannotWrite` before any work where it cannot be."""
    folder = Path(folder)
    probe = folder / f".probe.{os.getpid()}.tmp"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with open(probe, "wb") as file:
            file.write(b"probe")
            file.flush()
            os.fsync(file.fileno())
    except OSError as error:
        raise _refused(folder if error.filename is None else Path(error.filename), error) from None
    finally:
        with contextlib.suppress(OSError):
            probe.unlink(missing_ok=True)


_received: list[str] = []  # the stop signals received since handling_stops began (signals are process-wide)


def stop_signal() -> str | None:
    """The name of the first stop signal received (``"SIGINT"``...), else ``None``."""
    return _received[0] if _received else None


@contextlib.contextmanager
def handling_stops(signals=STOP_SIGNALS) -> Iterator[None]:
    """In the block the first of ``signals`` is a request (:func:`stop_signal`), the second raises :class:`Stopped`;
    a handler before (submitit's requeue) is called after the stop. No-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handle(number, frame):
        name = signal.Signals(number).name
        _received.append(name)
        if len(_received) > 1:
            raise Stopped(f"stopped by a second signal ({name}) before the checkpoint of the first ({_received[0]})")

    _received.clear()
    previous = {number: signal.signal(number, handle) for number in signals
                if signal.getsignal(number) is not signal.SIG_IGN}
    try:
        yield
    except Stopped as stop:
        number = signal.Signals[_received[0]] if _received else None
        handler = previous.get(number)
        for signalnum, before in previous.items():
            signal.signal(signalnum, before)
        if callable(handler) and handler is not signal.default_int_handler:
            print(stop.line, file=sys.stderr)
            stop.printed = True
            handler(number, None)
        raise
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        _received.clear()


_QUOTED_GROUP = re.compile(r"^\+{0,2}[\w.]+=(?:'\d+',)*'\d+'$")  # team='3' (quote_numeric_group's)


def entry_command(*arguments: str) -> str:
    """``python -m <this entry module> <arguments>``; without arguments, the command line of this launch."""
    main = sys.modules.get("__main__")
    module = getattr(getattr(main, "__spec__", None), "name", None)
    program = ["python", "-m", module] if module else ["python", sys.argv[0]]  # run as a script, or in-process
    typed = [_QUOTED_GROUP.sub(lambda m: m.group(0).replace("'", ""), arg) for arg in arguments or sys.argv[1:]]
    return " ".join([*program, *map(shlex.quote, typed)])  # team=3 as the user typed it, not quote_numeric_group's


def error_line(error: BaseException) -> str:
    """``"error: ..."``, one line for a user's mistake (Hydra's errors with the key, our ValueErrors)."""
    parts, seen = [], error
    while seen is not None and len(parts) < 3:
        lines = [line.strip() for line in str(seen).splitlines() if line.strip()]
        key = next((line for line in lines if line.startswith("full_key:")), None)
        text = (lines[0] if lines else type(seen).__name__) + (f" ({key})" if key and key != lines[0] else "")
        heading = next((i for i, line in enumerate(lines) if line.startswith("Available options")), None)
        if heading is not None:  # Hydra's missing group option: the options follow, one a line
            after = lines[heading + 1:]
            options = after[:next((i for i, o in enumerate(after) if o.endswith(":")), len(after))]
            text += f"; available: {', '.join(options)}"
        if text not in parts:
            parts.append(text)
        seen = seen.__cause__
    return "error: " + ": ".join(parts)


def _user_errors() -> tuple[type[BaseException], ...]:
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    return HydraException, OmegaConfBaseException, ValueError, FileNotFoundError, RunInUse


def _traces_asked() -> bool:
    return os.environ.get("INSPECTION_TRACEBACK", "") not in ("", "0")


# what the system says when it refuses a write: no access, a read-only or full file system, a file in the way
_WRITE_ERRNOS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.ENOTDIR,
                 errno.EEXIST, errno.EISDIR}


def _write_refused(error: BaseException) -> bool:
    return isinstance(error, CannotWrite) or (isinstance(error, OSError) and error.errno in _WRITE_ERRNOS
                                              and not isinstance(error, FileNotFoundError))


def _to_log_files(line: str) -> None:
    """``line`` into the job's log files too, silently not where they cannot be written."""
    record = logging.LogRecord("inspection", logging.WARNING, __file__, 0, line, None, None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            with contextlib.suppress(Exception):
                stream = handler.stream or handler._open()
                stream.write(handler.format(record) + handler.terminator)
                stream.flush()


def _ended(error: BaseException) -> SystemExit | None:
    """Print ``error``'s line, return its ``SystemExit`` (docs/training.md#exit-statuses); None: keep the traceback."""
    if isinstance(error, Stopped):
        line, status = error.line, error.status
        _to_log_files(line)
        if error.printed:
            return SystemExit(status)
    elif _write_refused(error):
        if not isinstance(error, CannotWrite):
            error = _refused(Path(error.filename or "?"), error)
        line, status = f"error: {error}", WRITE_FAILED_STATUS
    elif isinstance(error, _user_errors()):
        line, status = error_line(error), 2
    else:
        return None
    print(line, file=sys.stderr)
    return SystemExit(status)


def _quiet_refused_writes_in_threads() -> None:
    """No traceback for a refused write in a background thread (TensorBoard's writer): the main thread reports it."""
    previous = threading.excepthook
    if getattr(previous, "quiet_refused_writes", False):
        return

    def hook(args):
        if not _write_refused(args.exc_value):
            previous(args)

    hook.quiet_refused_writes = True
    threading.excepthook = hook


def one_line_errors(task):
    """Decorate a Hydra task to end as :func:`_ended` says; ``INSPECTION_TRACEBACK=1``: every traceback but a stop's."""
    @functools.wraps(task)
    def run(cfg):
        if not _traces_asked():
            _quiet_refused_writes_in_threads()
        try:
            return task(cfg)
        except (Stopped, Exception) as error:
            if _traces_asked() and not isinstance(error, Stopped):
                raise
            ending = _ended(error)
            if ending is None:
                raise
            raise ending from None

    return run


def quote_numeric_group(argv: list[str], group: str) -> list[str]:
    """``argv`` with ``group``'s numeric options quoted (``team=none,2`` -> ``team='none','2'``) for Hydra."""
    pattern = re.compile(rf"(\+{{0,2}}{re.escape(group)})=((?:-?\d+|none)(?:,(?:-?\d+|none))*)")
    quoted = []
    for arg in argv:
        match = pattern.fullmatch(arg)
        if match:
            arg = match.group(1) + "=" + ",".join(f"'{name}'" for name in match.group(2).split(","))
        quoted.append(arg)
    return quoted


def cli(main) -> None:
    """Run a Hydra ``main``: a config that does not compose or an old spelling ends in one line, status 2; a folder
    Hydra cannot make, status 1."""
    if renamed(sys.argv[1:]):
        raise SystemExit(print(renamed(sys.argv[1:]), file=sys.stderr) or 2)
    if _traces_asked():
        return main()
    os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra re-raises its composition errors to us instead of printing them
    try:
        main()
    except (Stopped, Exception) as error:
        ending = _ended(error)
        if ending is None:
            raise
        raise ending from None
    finally:
        os.environ.pop("HYDRA_FULL_ERROR", None)
