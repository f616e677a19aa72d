"""Run folders of the Hydra entry points: names that paste, one writer at a time, nothing left by a failed start.

Names. A run folder is ``<time>-<id>_<overrides>`` (``conf/*.yaml``, ``hydra.run.dir``), e.g.
``outputs/train/2026-12-13/20-51-14-3fa2c1_obs-all_seed-3``: ``<id>`` is random per launch, so two
launches in the same second never share a folder, and the overrides are spelled with ``-`` and ``_``
only, so that the printed path pastes into ``run=`` and ``train.resume=`` unquoted (Hydra's own
``override_dirname`` holds ``=`` and ``,``, which its override parser rejects). The resolvers the
configs use are registered by :func:`register_resolvers`, which every entry module calls before its
``@hydra.main`` (and so does every worker process that imports it, as joblib's and submitit's do):

- ``${inspection.run_id:}``: 6 random hex digits, drawn once per launch (cached, as Hydra's ``now``);
- ``${inspection.join:a,b,...}``: the non-empty parts made path-safe and joined with ``_``;
- ``${inspection.resume_dir:<train.resume>,<new folder>}``: the run folder being resumed, else the new one;
- ``${inspection.resume_subdir:<train.resume>,<stamp>}``: where Hydra records this launch's config:
  ``.hydra`` of a new run, ``.hydra/resume-<stamp>`` of a resumed one (its own ``.hydra`` stays);
- ``${inspection.const:NAME}``: a number the code shares with the configs (:mod:`inspection.constants`).

Code that reads a config outside an entry point's composition reads it through Hydra too
(:func:`composed_group`), never as a bare YAML file: the configs' ``${...}`` and defaults lists hold.

One writer. :func:`lock_run` holds an OS lock (``flock``) on ``<run>/.lock`` for as long as a process
writes the run; a second process is refused with the folder and the holder's pid. The kernel releases
the lock when its holder dies, however it dies (``kill -9`` included).

Atomic files. :func:`atomic_write` / :func:`atomic_text` write every file the entry points leave (checkpoints,
tables, figures, recordings) through a temporary file beside it and ``os.replace``: a process killed mid-write
leaves the previous file or none, never half of one.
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
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

from omegaconf import OmegaConf

from inspection.constants import constant

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"
MAX_NAME = 120  # characters of a folder name (file systems allow 255 bytes)
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
_TEMPORARY = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp$")  # save_checkpoint's ``.<name>.<pid>.tmp``


class RunInUse(RuntimeError):
    """Another live process holds the run folder."""


# ------------------------------------------------------------------- names
def path_safe(text: str) -> str:
    """``text`` with only letters, digits, ``.``, ``_`` and ``-``: ``+obs-all`` -> ``obs-all``; never hidden."""
    text = _UNSAFE.sub("-", re.sub(r"[+~'\"]", "", str(text)))
    text = re.sub(r"-{2,}", "-", text).strip("-_.")
    if len(text) > MAX_NAME:  # keep it unique: a digest of the whole stands in for the cut tail
        text = text[: MAX_NAME - 7] + "-" + hashlib.sha1(text.encode()).hexdigest()[:6]
    return text


def join_name(*parts) -> str:
    return "_".join(p for p in (path_safe(part) for part in parts if part is not None) if p)


def resumable_folder(resume: str | None) -> Path | None:
    """The run folder of a ``train.resume`` value (a run folder, its checkpoints folder or a checkpoint
    file) when it holds a checkpoint; ``None`` otherwise (training then reports what is wrong)."""
    if resume is None or str(resume) == "":
        return None
    path = Path(str(resume)).expanduser()
    if path.is_file():
        path = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    elif path.name == "checkpoints":
        path = path.parent
    return path if (path / "checkpoints").is_dir() else None


def _resume_dir(resume, new: str) -> str:
    folder = resumable_folder(resume)
    return new if folder is None else str(folder)


def _resume_subdir(resume, stamp: str) -> str:
    return ".hydra" if resumable_folder(resume) is None else f".hydra/resume-{path_safe(stamp)}"


def register_resolvers() -> None:
    """Register the ``inspection.*`` resolvers of ``conf/`` (idempotent)."""
    OmegaConf.register_new_resolver("inspection.run_id", lambda: secrets.token_hex(3), use_cache=True, replace=True)
    OmegaConf.register_new_resolver("inspection.join", join_name, replace=True)
    OmegaConf.register_new_resolver("inspection.resume_dir", _resume_dir, replace=True)
    OmegaConf.register_new_resolver("inspection.resume_subdir", _resume_subdir, replace=True)
    OmegaConf.register_new_resolver("inspection.const", constant, replace=True)


def composed_group(group: str, option: str | int) -> dict:
    """``conf/<group>/<option>.yaml`` as ``+<group>=<option>`` composes it (its defaults list merged in order, every
    ``${...}`` resolved), as plain containers: the group's node only (a file that also writes elsewhere, ``# @package
    _global_``, gives its own group's part). Composed by Hydra's compose API on :data:`inspection.CONFIG_DIR`, also
    inside a running entry point (whose Hydra is put back after). ``ValueError`` for an option no file has."""
    if not re.fullmatch(r"[\w.-]+", str(option)) or not re.fullmatch(r"[\w/]+", group):
        raise ValueError(f"a config group and option are names ([A-Za-z0-9_.-]), got {group!r} and {option!r}")
    return copy.deepcopy(_composed_group(group, str(option)))


@functools.cache
def _composed_group(group: str, option: str) -> dict:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import MissingConfigException

    from inspection import CONFIG_DIR

    register_resolvers()
    running = GlobalHydra.instance().hydra  # an entry point's, while one runs
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            cfg = compose(overrides=[f"+{group}='{option}'"])
    except MissingConfigException:
        raise ValueError(f"conf/{group} has no option {option!r}") from None
    finally:
        if running is not None:
            GlobalHydra.instance().clear()
            GlobalHydra.instance().initialize(running)
    node = OmegaConf.select(cfg, group.replace("/", "."))
    return OmegaConf.to_container(node, resolve=True)


def shown(path: str | Path) -> str:
    """``path`` relative to the working directory when it lies below it (as a user would type it)."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


# -------------------------------------------------------------------- lock
def _holder(lock_file: Path) -> str:
    try:
        return lock_file.read_text().strip() or "unknown"
    except OSError:
        return "unknown"


@contextlib.contextmanager
def lock_run(folder: str | Path) -> Iterator[Path]:
    """Hold ``<folder>/.lock`` while the block writes the run; :class:`RunInUse` if a live process has it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lock_file = folder / LOCK_NAME
    descriptor = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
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


def remove_orphaned_temporaries(folder: str | Path) -> list[Path]:
    """Delete the ``.<name>.<pid>.tmp`` files that dead processes left in ``folder`` mid-write."""
    removed = []
    folder = Path(folder)
    for path in sorted(folder.glob(".*.tmp")) if folder.is_dir() else []:
        match = _TEMPORARY.match(path.name)
        if match and int(match["pid"]) != os.getpid() and not _alive(int(match["pid"])):
            path.unlink(missing_ok=True)
            removed.append(path)
            log.info("removed %s, left by process %s, which died while writing it", path, match["pid"])
    return removed


# ------------------------------------------------------------- failed starts
def discard_failed_start(output_dir: str | Path, output_subdir: str | None, log_name: str) -> None:
    """Remove what Hydra created for a launch that failed before writing anything of its own.

    A new run folder holding only Hydra's record (``.hydra/``, ``<job>.log``) goes, and so does its date
    folder if that is left empty; in a resumed run only this launch's ``.hydra/resume-*`` record goes.
    """
    output_dir = Path(output_dir)
    if not output_dir.is_dir():
        return
    record = Path(output_subdir) if output_subdir else None
    if record is not None and record.parts[:1] == (".hydra",) and len(record.parts) > 1:
        shutil.rmtree(output_dir / record, ignore_errors=True)
        return
    if all(p.name in (".hydra", log_name, LOCK_NAME) for p in output_dir.iterdir()):
        shutil.rmtree(output_dir, ignore_errors=True)
        with contextlib.suppress(OSError):
            output_dir.parent.rmdir()  # only if empty


@contextlib.contextmanager
def discarded_on_failure() -> Iterator[None]:
    """Inside a Hydra job: on an exception, :func:`discard_failed_start` of the job's folder, then re-raise."""
    from hydra.core.hydra_config import HydraConfig

    try:
        yield
    except BaseException:
        hydra = HydraConfig.get()
        discard_failed_start(hydra.runtime.output_dir, hydra.output_subdir, f"{hydra.job.name}.log")
        raise


# ------------------------------------------------------------------- atomic files
def atomic_write(path: str | Path, write) -> Path:
    """Write ``path`` by ``write(file)`` (a binary file object) into a temporary file beside it, flushed to
    disk, then ``os.replace`` it into place (module doc); the temporary file never outlives a failure."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(temporary, "wb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def atomic_text(path: str | Path, text: str) -> Path:
    """:func:`atomic_write` of ``text`` (UTF-8)."""
    return atomic_write(path, lambda file: file.write(text.encode()))


# ------------------------------------------------------------------- the command line
def error_line(error: BaseException) -> str:
    """One line for a user's mistake: Hydra's composition errors (``seed=abc``: the override, what OmegaConf
    said and the key) and our own ValueErrors (the value and what is allowed), without a traceback."""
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


def one_line_errors(task):
    """Decorate a Hydra task function (under ``@hydra.main``): a user's mistake (a value out of range, a missing
    file, a run in use) ends the command with one line on stderr and exit status 2, before any work; any other
    error keeps its traceback. ``INSPECTION_TRACEBACK=1`` shows the traceback of every error."""
    import functools

    @functools.wraps(task)
    def run(cfg):
        try:
            return task(cfg)
        except _user_errors() as error:
            if _traces_asked():
                raise
            print(error_line(error), file=sys.stderr)
            raise SystemExit(2) from None

    return run


def quote_numeric_group(argv: list[str], group: str) -> list[str]:
    """Hydra parses ``team=3`` as an int, which a config-group override cannot be ("Config group override must be
    a string or a list. Got int"): quote the numeric option names of ``group``, ``team='3'``, ``team='1','2','3'``
    (``+`` prefixes kept)."""
    pattern = re.compile(rf"(\+{{0,2}}{re.escape(group)})=(\d+(?:,\d+)*)")
    quoted = []
    for arg in argv:
        match = pattern.fullmatch(arg)
        if match:
            arg = match.group(1) + "=" + ",".join(f"'{name}'" for name in match.group(2).split(","))
        quoted.append(arg)
    return quoted


def cli(main) -> None:
    """Run a Hydra ``main`` as a command: a config that does not compose (``seed=abc`` against a typed key, a group
    option that does not exist) ends with one line and exit status 2, not Hydra's report of several lines."""
    if _traces_asked():
        return main()
    os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra re-raises its composition errors to us instead of printing them
    try:
        main()
    except _user_errors() as error:
        print(error_line(error), file=sys.stderr)
        raise SystemExit(2) from None
    finally:
        os.environ.pop("HYDRA_FULL_ERROR", None)
