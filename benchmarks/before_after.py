"""Two commits side by side: the same results bit for bit, and the speed as ratios in one process (issue 33).

    python benchmarks/before_after.py --before <rev> [--after HEAD]               # everything, full size
    python benchmarks/before_after.py --before HEAD --after HEAD --quick          # the same at small sizes
    python benchmarks/before_after.py --before <rev> --only a,speed --write       # some checks, stamped JSON

Each commit is checked out into a temporary ``git worktree`` (under a temporary folder, removed at the end): the
checkout this script runs from is not touched. ``--before`` defaults to the merge base of ``--after`` and main.

**Bit for bit.** Each check runs one command in each worktree (a subprocess with ``PYTHONPATH`` and cwd the
worktree, its outputs in a temporary folder per side), one side after the other, then compares what they wrote:

a. ``table3``: the four shipped NNCs (the before commit's ``inspection/policies/*.pt``, the same files for both
   sides, each as a run folder) evaluated by ``inspection.evaluate`` over 100 episodes in the paper env, RTA off
   and on: ``runs.csv``, each run's ``episodes.csv`` and ``metrics.json``, the numbers of ``table3.md``;
b. ``train``: a 65,536-step fast training at seed 0 (``inspection.train``): every TensorBoard scalar (tag, step,
   value) and the final weights;
c. ``team``: a team of 3's smoke study (``inspection.reproduce scale=team_smoke``; a commit that still has
   ``conf/team_reproduce.yaml`` runs ``inspection.team.reproduce team_scale=smoke``, :data:`TEAM_STUDY_BEFORE`): the
   numbers of the report's table lines, every ``*.csv`` and ``metrics.json`` of the evaluation, every run's
   TensorBoard scalars and weights (the runs' folder ``teams/``, or the older ``train/``, as the base of the names);
d. ``lab``: the lab's experiment 2, both of its loops (``inspection.lab``): every number of ``summary.json``
   (interventions, minimum distance, ...) and every array of the recordings.

Wall-clock timings (``perf/`` tags, ``wall_seconds`` keys: ``--ignore``) are not compared. Numbers are compared exactly (a float read from text is compared as a float, so ``1.0`` and ``1`` agree; NaN
equals NaN). Each check prints one verdict line, the first differences and the largest absolute difference.
Paths of the side's folders are replaced by placeholders before comparing. A command is a template per side
(``--<check>-cmd-before``, ``--<check>-cmd-after``: for an after commit that spells an entry point otherwise) with
the placeholders ``{python}``, ``{out}`` (the side's output folder) and the sizes (``{episodes}``, ``{max_steps}``,
``{steps}``, ``{eval_episodes}``, ``{seeds}``, ``{duration}``, ``{runs}``: the folder of the NNCs' run folders).

**Speed** (``speed``): in this one process, the before worktree's ``inspection`` is imported, its objects taken, the
package removed from ``sys.modules`` and the after worktree's imported: each side's objects run through their own
module globals (the code files are printed, and each side's modules are put back in ``sys.modules`` while it runs,
so a lazy import inside a function finds its own side). Before and after repeats are interleaved (the order
alternating, after one untimed call each) and the median of the per-repeat ratios after / before is reported: the
single env's steps/s with obs none and all, the team env's deputy-steps/s (M = 3), the single filter's states/s and
the team filter's deputy-states/s in both modes (benchmarks/team_filter.py's mix), the deputy-episodes/s of a
shipped NNC's and of the shipped team's deterministic episodes (team filter off and decentralized), and a short
training's steps/s (``inspection.trainer.train`` on the composed ``ppo=fast`` config). Each side's objects come from
small factories (:data:`FACTORIES`) that look for the names each commit has (``hasattr``): add one when a name
moves; a row whose part a side lacks is skipped with the reason.

``--quick`` runs the same comparisons at small sizes (a few episodes and steps). ``--write [PATH]`` writes a
stamped JSON (default ``results/before_after.json``; run ``python benchmarks/results_index.py`` after adding one).
Exit status 1 when a check differs.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import importlib
import inspect
import io
import json
import math
import os
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHOWN = 5  # differences printed per check
SIDE_PACKAGES = ("inspection", "conf", "hydra_plugins")  # what each worktree brings and sys.modules must not mix
NNCS = ("baseline_none", "best_none", "baseline_all", "best_all")
IGNORED = r"^perf/|wall_seconds|wall_time"  # wall-clock timings (tags, keys, columns): they differ run to run

COMMANDS = {
    "a": "{python} -m inspection.evaluate run={runs} episodes={episodes} max_steps={max_steps} figures=false "
         "export=false progress=false hydra.run.dir={out}/hydra",
    "b": "{python} -m inspection.train +obs=all ppo=fast seed=0 train.total_steps={steps} "
         "train.eval_episodes={eval_episodes} progress=false hydra.run.dir={out}/run",
    "c": "{python} -m inspection.reproduce scale=team_smoke scale.teams.sizes=[3] seeds={seeds} root={out}/team "
         "progress=false",
    "d": "{python} -m inspection.lab +experiment=2 loop=paper duration={duration} figures=false progress=false "
         "hydra.run.dir={out}/lab",
}
TEAM_STUDY_BEFORE = ("{python} -m inspection.team.reproduce team_scale=smoke team_scale.team_sizes=[3] "
                     "team_scale.seeds={seeds} root={out}/team progress=false")
NAMES = {"a": "table3", "b": "train", "c": "team", "d": "lab"}
SIZES = {  # (full, quick)
    "episodes": (100, 4), "max_steps": ("null", 60), "steps": (65536, 16384), "eval_episodes": (20, 2),
    "seeds": (2, 1), "duration": (3000.0, 200.0),
}


# -------------------------------------------------------------------- git worktrees
def git(*args: str, cwd: Path = REPO) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


def resolve(rev: str) -> str | None:
    """The commit hash of ``rev``, None when it names none."""
    try:
        return git("rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
    except subprocess.CalledProcessError:
        return None


@contextlib.contextmanager
def worktrees(commits: dict[str, str], root: Path):
    """``{side: path}`` of a detached worktree of each commit under ``root``, removed on the way out."""
    made = {}
    try:
        for side, commit in commits.items():
            path = root / side
            git("worktree", "add", "--detach", "--quiet", str(path), commit)
            made[side] = path
        yield made
    finally:
        for path in made.values():
            subprocess.run(["git", "worktree", "remove", "--force", str(path)], cwd=REPO, capture_output=True)
        subprocess.run(["git", "worktree", "prune"], cwd=REPO, capture_output=True)


# -------------------------------------------------------------------- comparing
@dataclass
class Comparison:
    """What one check compared: the count of values, the differences (lines) and the largest numeric one."""
    compared: int = 0
    differences: list[str] = field(default_factory=list)
    count: int = 0  # differences, all of them (only the first few are kept as lines)
    max_abs: float = 0.0
    notes: list[str] = field(default_factory=list)
    ignore: str = IGNORED  # names (TensorBoard tags, JSON keys, columns, arrays) not compared

    def kept(self, names) -> list:
        return [name for name in names if not re.search(self.ignore, str(name))]

    def differ(self, where: str, before, after) -> None:
        self.count += 1
        if len(self.differences) < 50:
            self.differences.append(f"{where}: before {before!r}, after {after!r}")
        if isinstance(before, float) and isinstance(after, float) and math.isfinite(before) and math.isfinite(after):
            self.max_abs = max(self.max_abs, abs(before - after))

    def value(self, where: str, before, after) -> None:
        """One value of each side: numbers as floats when both read as numbers, else as they are."""
        self.compared += 1
        b, a = number(before), number(after)
        if b is not None and a is not None:
            if not (b == a or (math.isnan(b) and math.isnan(a))):
                self.differ(where, b, a)
        elif before != after:
            self.differ(where, before, after)

    def missing(self, where: str, side: str) -> None:
        self.count += 1
        self.differences.append(f"{where}: only {side} has it")

    def absent(self, what: str) -> None:
        self.count += 1
        self.differences.append(f"{what}: written by neither side (a command that writes elsewhere?)")


def number(value) -> float | None:
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return None
    return None


def paired(c: Comparison, before: dict, after: dict, where: str) -> list:
    """The keys both dicts have; a key only one has is a difference."""
    for key in before.keys() - after.keys():
        c.missing(f"{where}{key}", "before")
    for key in after.keys() - before.keys():
        c.missing(f"{where}{key}", "after")
    return sorted(before.keys() & after.keys(), key=str)


def unplaced(text: str, out: Path, worktree: Path) -> str:
    """``text`` with the side's own folders as placeholders, so the two sides' paths compare equal."""
    return text.replace(str(out), "<out>").replace(str(worktree), "<worktree>")


def compare_csv(c: Comparison, name: str, texts: tuple[str, str]) -> None:
    """Row by row, the columns both have (a column only one has is a note: a new output, not a new number)."""
    before, after = (list(csv.DictReader(io.StringIO(text))) for text in texts)
    if len(before) != len(after):
        c.differ(f"{name}: rows", len(before), len(after))
    if before and after and set(before[0]) != set(after[0]):
        c.notes.append(f"{name}: columns only before {sorted(set(before[0]) - set(after[0]))}, only after "
                       f"{sorted(set(after[0]) - set(before[0]))}")
    for i, (b, a) in enumerate(zip(before, after)):
        for column in c.kept(sorted(b.keys() & a.keys())):
            c.value(f"{name} row {i} {column}", b[column], a[column])


NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def compare_table_numbers(c: Comparison, name: str, texts: tuple[str, str]) -> None:
    """The numbers of a markdown file's table lines (those starting with ``|``), line by line."""
    before, after = ([line for line in text.splitlines() if line.startswith("|")] for text in texts)
    if len(before) != len(after):
        c.differ(f"{name}: table lines", len(before), len(after))
    for i, (b, a) in enumerate(zip(before, after)):
        nb, na = NUMBER.findall(b), NUMBER.findall(a)
        if len(nb) != len(na):
            c.differ(f"{name} line {i}", b, a)
            continue
        for j, (x, y) in enumerate(zip(nb, na)):
            c.value(f"{name} line {i} number {j} ({b[:40]}...)", x, y)


def flat_json(data, prefix: str = "") -> dict:
    if isinstance(data, dict):
        return {k: v for key, value in data.items() for k, v in flat_json(value, f"{prefix}{key}.").items()}
    if isinstance(data, list):
        return {k: v for i, value in enumerate(data) for k, v in flat_json(value, f"{prefix}{i}.").items()}
    return {prefix.rstrip("."): data}


def compare_json(c: Comparison, name: str, texts: tuple[str, str]) -> None:
    before, after = (flat_json(json.loads(text)) for text in texts)
    before, after = ({k: d[k] for k in c.kept(d)} for d in (before, after))
    for key in paired(c, before, after, f"{name}: "):
        c.value(f"{name}: {key}", before[key], after[key])


def compare_arrays(c: Comparison, name: str, before: dict, after: dict) -> None:
    """Arrays by name: dtype, shape and every element (NaN equals NaN)."""
    before, after = ({k: d[k] for k in c.kept(d)} for d in (before, after))
    for key in paired(c, before, after, f"{name}: "):
        b, a = np.asarray(before[key]), np.asarray(after[key])
        c.compared += b.size
        if b.shape != a.shape or b.dtype != a.dtype:
            c.differ(f"{name}: {key} shape, dtype", (b.shape, str(b.dtype)), (a.shape, str(a.dtype)))
            continue
        equal = (b == a) | ((b != b) & (a != a)) if b.dtype.kind in "fc" else (b == a)
        if not equal.all():
            index = tuple(int(i) for i in np.argwhere(~equal)[0])
            c.count += int((~equal).sum()) - 1
            c.differ(f"{name}: {key}{list(index)} ({int((~equal).sum())} of {b.size} differ)",
                     b[index].item(), a[index].item())
            if b.dtype.kind in "fiu":
                diff = np.abs(b.astype(np.float64) - a.astype(np.float64))[~equal]
                if np.isfinite(diff).any():
                    c.max_abs = max(c.max_abs, float(np.nanmax(diff[np.isfinite(diff)])))


def scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the event files directly in ``run``: tag -> [(step, value)] in the files' order."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    found: dict[str, list] = {}
    for events in sorted(run.glob("events.out.tfevents.*")):
        accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
        accumulator.Reload()
        for tag in accumulator.Tags()["scalars"]:
            found.setdefault(tag, []).extend((e.step, e.value) for e in accumulator.Scalars(tag))
    return found


def compare_scalars(c: Comparison, name: str, runs: tuple[Path, Path]) -> None:
    before, after = ({tag: found[tag] for tag in c.kept(found)} for found in map(scalars, runs))
    if not before and not after:
        c.absent(f"{name}: TensorBoard scalars")
    for tag in paired(c, before, after, f"{name}: tag "):
        b, a = before[tag], after[tag]
        if [s for s, _ in b] != [s for s, _ in a]:
            c.differ(f"{name}: {tag} steps", [s for s, _ in b][:8], [s for s, _ in a][:8])
            continue
        for (step, x), (_, y) in zip(b, a):
            c.value(f"{name}: {tag} at step {step}", x, y)


def compare_weights(c: Comparison, name: str, paths: tuple[Path, Path]) -> None:
    import torch

    before, after = (torch.load(p, map_location="cpu", weights_only=True) for p in paths)
    for part in ("state_dict", "value"):
        if part in before and part in after:
            compare_arrays(c, f"{name} {part}", {k: v.numpy() for k, v in before[part].items()},
                           {k: v.numpy() for k, v in after[part].items()})


def pairs(outs: tuple[Path, Path], pattern: str) -> list[tuple[str, Path, Path]]:
    """(relative name, before path, after path) of the files matching ``pattern`` under either side's folder."""
    found = [{str(p.relative_to(out)): p for p in sorted(out.glob(pattern))} for out in outs]
    return [(name, found[0].get(name), found[1].get(name)) for name in sorted(found[0].keys() | found[1].keys())]


def each_file(c: Comparison, outs, worktrees, pattern: str, compare) -> None:
    """``compare(c, name, (before_text, after_text))`` for every file matching ``pattern`` (paths unplaced)."""
    matched = pairs(outs, pattern)
    if not matched:
        c.absent(f"files {pattern}")
    for name, before, after in matched:
        if before is None or after is None:
            c.missing(name, "before" if after is None else "after")
            continue
        compare(c, name, tuple(unplaced(p.read_text(), out, wt) for p, out, wt in zip((before, after), outs, worktrees)))


# -------------------------------------------------------------------- the checks
def prepare_table3(out: Path, worktrees: dict[str, Path]) -> dict:
    """The before commit's four shipped NNCs as run folders ``<out>/nncs/<name>/checkpoints/last.pt``."""
    runs = out / "nncs"
    for name in NNCS:
        destination = runs / name / "checkpoints" / "last.pt"
        destination.parent.mkdir(parents=True)
        shutil.copyfile(worktrees["before"] / "inspection" / "policies" / f"{name}.pt", destination)
    return {"runs": runs}


def compare_table3(c: Comparison, outs, wts) -> None:
    each_file(c, outs, wts, "nncs/evaluation/runs.csv", compare_csv)
    each_file(c, outs, wts, "nncs/*/evaluation/episodes.csv", compare_csv)
    each_file(c, outs, wts, "nncs/*/evaluation/metrics.json", compare_json)
    each_file(c, outs, wts, "nncs/evaluation/table3.md", compare_table_numbers)


def compare_train(c: Comparison, outs, wts) -> None:
    compare_scalars(c, "events", (outs[0] / "run", outs[1] / "run"))
    last = tuple(out / "run" / "checkpoints" / "last.pt" for out in outs)
    if all(p.is_file() for p in last):
        compare_weights(c, "last.pt", last)
    else:
        c.absent("run/checkpoints/last.pt on one side or both")


def compare_team(c: Comparison, outs, wts) -> None:
    each_file(c, outs, wts, "team/report.md", compare_table_numbers)
    teams = tuple(out / "team" / ("teams" if (out / "team" / "teams").is_dir() else "train") for out in outs)
    each_file(c, teams, wts, "**/*evaluation*/**/*.csv", compare_csv)
    each_file(c, teams, wts, "**/*evaluation*/**/metrics.json", compare_json)
    for name, before, after in pairs(teams, "*/checkpoints/last.pt"):
        if before is None or after is None:
            c.missing(name, "before" if after is None else "after")
            continue
        compare_scalars(c, f"{before.parent.parent.name} events", (before.parent.parent, after.parent.parent))
        compare_weights(c, f"{before.parent.parent.name} last.pt", (before, after))


def compare_lab(c: Comparison, outs, wts) -> None:
    each_file(c, outs, wts, "lab/**/summary.json", compare_json)
    for name, before, after in pairs(outs, "lab/**/*.npz"):
        if before is None or after is None:
            c.missing(name, "before" if after is None else "after")
            continue
        with np.load(before) as b, np.load(after) as a:
            compare_arrays(c, name, dict(b), dict(a))


def sizes(quick: bool) -> dict:
    return {name: values[1 if quick else 0] for name, values in SIZES.items()}


def template(args, key: str, side: str, worktree: Path | None = None) -> str:
    if key == "c" and worktree is not None and (worktree / "inspection" / "conf" / "team_reproduce.yaml").is_file():
        return getattr(args, f"{NAMES[key]}_cmd_{side}") or TEAM_STUDY_BEFORE
    return getattr(args, f"{NAMES[key]}_cmd_{side}") or COMMANDS[key]


def run_check(key: str, args, commits: dict, wts: dict[str, Path], scratch: Path) -> dict:
    """One bit-for-bit check: the command in each worktree, one after the other, then the comparison."""
    outs = {side: scratch / f"{NAMES[key]}-{side}" for side in wts}
    record = {"name": NAMES[key], "commands": {}, "seconds": {}}
    for side, worktree in wts.items():
        outs[side].mkdir(parents=True)
        extra = prepare_table3(outs[side], wts) if key == "a" else {}
        command = shlex.split(template(args, key, side, worktree).format(python=shlex.quote(sys.executable), out=outs[side],
                                                               **sizes(args.quick), **extra))
        record["commands"][side] = unplaced(shlex.join(command), outs[side], worktree)
        started = time.perf_counter()
        done = subprocess.run(command, cwd=worktree, env={**os.environ, "PYTHONPATH": str(worktree),
                                                          "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"},
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        record["seconds"][side] = round(time.perf_counter() - started, 1)
        (outs[side] / "console.log").write_text(done.stdout)
        print(f"  {key} {NAMES[key]} {side} ({commits[side][:10]}): exit {done.returncode} after "
              f"{record['seconds'][side]} s: {record['commands'][side]}", flush=True)
        if done.returncode:
            record.update(verdict=f"FAILED on the {side} side (exit {done.returncode})",
                          output_tail=done.stdout[-3000:])
            print(f"{key} {NAMES[key]}: {record['verdict']}:\n{done.stdout[-3000:]}", flush=True)
            return record
    c = Comparison(ignore=args.ignore)
    pair, trees = (outs["before"], outs["after"]), (wts["before"], wts["after"])
    if key == "a":
        compare_table3(c, pair, trees)
    elif key == "b":
        compare_train(c, pair, trees)
    elif key == "c":
        compare_team(c, pair, trees)
    else:
        compare_lab(c, pair, trees)
    identical = c.count == 0 and c.compared > 0
    verdict = (f"identical ({c.compared} values)" if identical else
               f"NOTHING COMPARED ({c.count} expected outputs missing)" if c.compared == 0 else
               f"DIFFERENT: {c.count} of {c.compared} values, the largest numeric difference {c.max_abs:.3g}")
    record.update(verdict=verdict, identical=identical, compared=c.compared, differences=c.count,
                  max_abs_difference=c.max_abs, first_differences=c.differences[:SHOWN], notes=c.notes)
    print(f"{key} {NAMES[key]}: {verdict}", flush=True)
    for line in c.differences[:SHOWN] + c.notes:
        print(f"    {line}", flush=True)
    return record


# -------------------------------------------------------------------- two packages in one process
def single_env(obs: str, batch: int):
    from inspection.env import InspectionEnv

    return InspectionEnv(batch_size=[batch], obs=obs, seed=0)


def team_env(obs: str, batch: int, deputies: int):
    if importlib.util.find_spec("inspection.team") is not None:
        team = importlib.import_module("inspection.team")
        if hasattr(team, "TeamInspectionEnv"):
            return team.TeamInspectionEnv(batch_size=[batch], num_deputies=deputies, obs=obs, seed=0)
    from inspection.env import InspectionEnv  # one env class for M >= 1 deputies

    if "num_deputies" in inspect.signature(InspectionEnv.__init__).parameters:
        return InspectionEnv(batch_size=[batch], num_deputies=deputies, obs=obs, seed=0)
    raise LookupError("no team env found: add its factory to before_after.team_env")


def team_filter(mode: str):
    rta = importlib.import_module("inspection.rta")
    if hasattr(rta, "TeamRTA"):
        return rta.TeamRTA(mode)
    if "mode" in inspect.signature(rta.InspectionRTA).parameters:
        return rta.InspectionRTA(mode=mode)
    raise LookupError("no team filter found: add its factory to before_after.team_filter")


def single_filter():
    return importlib.import_module("inspection.rta").InspectionRTA()


def single_evaluation(path: Path, episodes: int, max_steps: int) -> Callable[[], int]:
    """``play()``: ``episodes`` deterministic episodes of the NNC at ``path`` in its replayed composition; returns
    the deputy-episodes played."""
    from inspection.checkpoint import load_policy
    from inspection.rollout import run_episodes

    policy = load_policy(path)
    composition = policy.composition.replace({"max_steps": max_steps})

    def play() -> int:
        run_episodes(policy, composition.build(episodes, seed=2024))
        return episodes

    return play


def team_evaluation(path: Path, episodes: int, max_steps: int, setting: str) -> Callable[[], int]:
    """``play()``: ``episodes`` deterministic team episodes of the team at ``path`` with the team filter
    ``setting`` in the paper env's reward, crash radius and bounds; returns the deputy-episodes played."""
    if importlib.util.find_spec("inspection.team.rollout") is not None:  # a team rollout of its own
        from inspection.team.rollout import run_team_episodes
    else:  # the one rollout, for any M
        from inspection.rollout import run_episodes as run_team_episodes

    if hasattr(importlib.import_module("inspection.team.checkpoint"), "load_team_policy"):  # before one load_policy
        from inspection.team.checkpoint import load_team_policy

        policy, keywords = load_team_policy(path)
    else:  # the one load_policy: the same policy, its keywords from its composition
        from inspection.checkpoint import load_policy

        policy = load_policy(path)
        keywords = {"obs": policy.obs, "sun_angle_obs": policy.sun_angle_obs, **policy.composition.env}
    if importlib.util.find_spec("inspection.team.evaluate") is not None:  # a team evaluation of its own
        from inspection.team.evaluate import evaluation_env
    else:  # the one evaluation's team env: InspectionEnv(num_deputies=M), the one SafetyFilter in a team mode
        from torchrl.envs import Compose, TransformedEnv

        from inspection.env import GROUP, InspectionEnv
        from inspection.rta.transform import SafetyFilter
        from inspection.runs import composed_group
        from inspection.transforms import observation_norm

        def evaluation_env(keywords, setting, episodes, seed, max_steps):
            paper = {k: v for k, v in composed_group("env", "paper").items()
                     if k in ("reward", "crash_radius", "max_distance")}
            base = InspectionEnv(batch_size=[episodes], seed=seed, **{**keywords, **paper, "max_steps": max_steps})
            chain = ([SafetyFilter(mode=setting)] if setting != "off" else []) + [observation_norm(group=GROUP)]
            return TransformedEnv(base, Compose(*chain))

    def play() -> int:
        run_team_episodes(policy, evaluation_env(keywords, setting, episodes, 2024, max_steps=max_steps))
        return episodes * keywords["num_deputies"]

    return play


def trainer(worktree: Path, overrides: list[str]) -> Callable[[Path], object]:
    """``train(run_dir)``: the side's trainer on its composed ``train`` config (composed, validated and resolved
    now, while this side's schemas and resolvers are the registered ones)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    importlib.import_module("inspection.train")  # registers the schemas and resolvers conf/train.yaml names
    loop = next((module for module in map(importlib.import_module, ("inspection.trainer", "inspection.train"))
                 if hasattr(module, "train") and hasattr(module, "validate")), None)
    if loop is None:
        raise LookupError("no train(cfg, run_dir) and validate(cfg) found: add them to before_after.trainer")
    with initialize_config_dir(config_dir=str(worktree / "inspection" / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    cfg = loop.validate(cfg)
    OmegaConf.resolve(cfg)
    return lambda run_dir: loop.train(cfg, run_dir)


FACTORIES = {"single_env": single_env, "team_env": team_env, "team_filter": team_filter,
             "single_filter": single_filter, "single_evaluation": single_evaluation, "team_evaluation": team_evaluation}


@dataclass
class Side:
    """One worktree's package in this process: its modules (put into ``sys.modules`` while it runs) and objects."""
    name: str
    worktree: Path
    modules: dict = field(default_factory=dict)
    objects: dict = field(default_factory=dict)


def side_modules() -> dict:
    return {k: v for k, v in sys.modules.items() if k.split(".")[0] in SIDE_PACKAGES}


class Sides:
    """Switches ``sys.modules`` and ``sys.path`` between the sides' packages."""

    def __init__(self):
        # no entry that holds a package of its own (PYTHONPATH, this checkout): each side's worktree comes first
        self.path = [p for p in sys.path if not (Path(p or ".") / "inspection").is_dir()]
        self.active: Side | None = None

    def activate(self, side: Side) -> None:
        if self.active is side:
            return
        if self.active is not None:
            self.active.modules = side_modules()  # with what it imported lazily since
        for name in side_modules():
            del sys.modules[name]
        sys.modules.update(side.modules)
        sys.path[:] = [str(side.worktree), *self.path]
        importlib.invalidate_caches()
        self.active = side

    def load(self, name: str, worktree: Path, train_overrides: list[str]) -> Side:
        side = Side(name, worktree)
        self.activate(side)
        package = importlib.import_module("inspection")
        where = Path(package.__file__).resolve()
        if not where.is_relative_to(worktree.resolve()):
            raise RuntimeError(f"the {name} side imported {where}, not its worktree {worktree}")
        side.objects = dict(FACTORIES)  # resolved inside their side: the names they import are its own
        try:
            side.objects["train"] = trainer(worktree, train_overrides)
        except Exception as error:  # an API this script does not know yet: that row is skipped, the others run
            side.objects["train"] = unavailable(f"the {name} side's training: {error!r}")
        from inspection.env import InspectionEnv

        side.objects["code"] = {"inspection": str(where), "InspectionEnv._step": InspectionEnv._step.__code__.co_filename}
        side.modules = side_modules()
        return side


def unavailable(message: str) -> Callable:
    def fail(*args, **kwargs):
        raise LookupError(message)

    return fail


def env_rate(env, steps: int, warmup: int = 5) -> float:
    """Agent-steps/s of ``env.step_and_maybe_reset`` with a fixed stream of random thrust (any action layout:
    one deputy's ``action`` [B, 3], a team's [B, M, 3])."""
    import torch

    key = env.action_keys[0]
    spec = env.full_action_spec[key]
    gen = torch.Generator().manual_seed(0)
    actions = [torch.rand(spec.shape, generator=gen, dtype=spec.dtype) * 0.2 - 0.1 for _ in range(steps + warmup)]
    td = env.reset()
    for i, action in enumerate(actions):
        if i == warmup:  # the first steps untimed: the episodes' starts, where the sensor's cache helps least
            start = time.perf_counter()
        td[key] = action
        _, td = env.step_and_maybe_reset(td)
    return math.prod(spec.shape[:-1]) * steps / (time.perf_counter() - start)


def per_side(sides: Sides, pair: list[Side], make: Callable[[Side], object]) -> dict:
    """``make(side)`` for each side with its package active (what it builds binds that side's modules)."""
    built = {}
    for side in pair:
        sides.activate(side)
        built[side.name] = make(side)
    return built


def interleaved(sides: Sides, pair: list[Side], measure: Callable[[Side], float], repeats: int) -> dict:
    """``measure(side)`` (a rate) for each side, ``repeats`` times, the order alternating, after one untimed call
    each (first-call costs: lazy imports, caches, the allocator); the median of the per-repeat ratios."""
    for side in pair:
        sides.activate(side)
        measure(side)
    rates = {side.name: [] for side in pair}
    for r in range(repeats):
        for side in (pair if r % 2 == 0 else pair[::-1]):
            sides.activate(side)
            rates[side.name].append(measure(side))
    ratios = [a / b for b, a in zip(rates["before"], rates["after"])]
    return {"ratio": round(statistics.median(ratios), 3), "ratios": [round(x, 3) for x in ratios],
            **{f"{name}_rates": [round(x, 1) for x in values] for name, values in rates.items()}}


def filter_rate(rta, states, u_des, calls: int = 3) -> float:
    """States/s of the filter ``rta``: the fastest of ``calls`` calls (one call is milliseconds: a shared machine's
    hiccup is the size of it)."""
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        rta(states, u_des)
        times.append(time.perf_counter() - start)
    return states[..., 0].numel() / min(times)


def speed(args, wts: dict[str, Path]) -> dict:
    """The speed rows (module doc), each a median ratio after / before measured interleaved in this process."""
    import torch

    from team_filter import team_states  # benchmarks/team_filter.py's mix (this checkout's, imported before the sides)

    torch.set_num_threads(args.threads)
    batch, steps, repeats = (256, 10, 2) if args.quick else (1024, 50, args.repeats)
    train_steps = 4096 if args.quick else 16384
    small = ["ppo.batch_size=2048", "ppo.minibatch_size=1024", "ppo.epochs=1"] if args.quick else []
    train_overrides = ["+obs=all", "ppo=fast", "seed=0", "train.eval_episodes=0", "progress=false", "num_threads=1",
                       f"train.total_steps={train_steps}", *small]
    deputies = 3
    states, u_des = team_states(batch // deputies, deputies)
    sides = Sides()
    pair = [sides.load(name, wts[name], train_overrides) for name in ("before", "after")]
    for side in pair:
        print(f"  speed {side.name}: {json.dumps(side.objects['code'])}", flush=True)
    if pair[0].objects["code"] == pair[1].objects["code"]:
        raise RuntimeError("both sides run the same code files: the second import did not replace the first")
    rows = {}

    def row(name: str, make, measure) -> None:
        try:
            built = per_side(sides, pair, make)
            rows[name] = interleaved(sides, pair, lambda side: measure(built[side.name]), repeats)
        except Exception as error:  # a side without the part (LookupError) or whose API moved: the other rows run
            rows[name] = {"skipped": repr(error)}
            print(f"speed {name}: skipped: {error!r}", flush=True)
            return
        r = rows[name]
        print(f"speed {name}: after / before {r['ratio']:.3f} (median of {r['ratios']}; per s before "
              f"{r['before_rates']}, after {r['after_rates']})", flush=True)

    for obs in ("none", "all"):
        row(f"single_env_obs_{obs}_steps_per_s", lambda side, obs=obs: side.objects["single_env"](obs, batch),
            lambda env: env_rate(env, steps))
    row(f"team_env_M{deputies}_obs_all_deputy_steps_per_s",
        lambda side: side.objects["team_env"]("all", batch // deputies, deputies), lambda env: env_rate(env, steps))
    row("single_filter_states_per_s", lambda side: side.objects["single_filter"](),
        lambda rta: filter_rate(rta, states.reshape(-1, 6), u_des.reshape(-1, 3)))
    for mode in ("decentralized", "centralized"):
        row(f"team_filter_{mode}_M{deputies}_deputy_states_per_s",
            lambda side, mode=mode: side.objects["team_filter"](mode), lambda rta: filter_rate(rta, states, u_des))

    def evaluation_rate(play) -> float:
        start = time.perf_counter()
        played = play()
        return played / (time.perf_counter() - start)

    shipped = wts["before"] / "inspection" / "policies"  # the same files for both sides
    episodes, max_steps = (4, 30) if args.quick else (32, 200)
    row("single_evaluation_deputy_episodes_per_s",
        lambda side: side.objects["single_evaluation"](shipped / "best_all.pt", episodes, max_steps), evaluation_rate)
    for setting in ("off", "decentralized"):
        row(f"team_evaluation_{setting}_deputy_episodes_per_s",
            lambda side, setting=setting: side.objects["team_evaluation"](shipped / "team_3_all.pt", episodes, max_steps,
                                                                          setting), evaluation_rate)

    def train_rate(train) -> float:
        with tempfile.TemporaryDirectory() as run, contextlib.redirect_stdout(io.StringIO()):
            start = time.perf_counter()
            train(Path(run))
            return train_steps / (time.perf_counter() - start)

    row("train_steps_per_s", lambda side: side.objects["train"], train_rate)
    return {"threads": args.threads, "batch": batch, "env_steps": steps, "repeats": repeats, "deputies": deputies,
            "train_overrides": train_overrides, "code": {side.name: side.objects["code"] for side in pair}, "rows": rows}


# -------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--before", default=None, help="the commit before the change (default: merge base of --after and main)")
    parser.add_argument("--after", default="HEAD", help="the commit after it (default HEAD)")
    parser.add_argument("--only", default="a,b,c,d,speed", help="checks, comma separated: a or table3, b or "
                        "train, c or team, d or lab, speed (default all)")
    parser.add_argument("--quick", action="store_true", help="every comparison at small sizes (a test run)")
    parser.add_argument("--write", nargs="?", const="results/before_after.json", default=None, metavar="PATH",
                        help="write the stamped JSON (default path results/before_after.json)")
    parser.add_argument("--ignore", default=IGNORED, help="names (TensorBoard tags, JSON keys, CSV columns, arrays) "
                        f"not compared, a regex (default {IGNORED!r})")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the speed rows (default 1)")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats of each speed row (default 5; --quick 2)")
    parser.add_argument("--keep", type=Path, default=None, help="a new folder to keep both sides' outputs in (default: removed)")
    for key, name in NAMES.items():
        for side in ("before", "after"):
            parser.add_argument(f"--{name}-cmd-{side}", default=None, metavar="TEMPLATE",
                                help=f"check {key}'s command on the {side} side (default {COMMANDS[key]!r})"
                                if side == "before" else argparse.SUPPRESS)
    args = parser.parse_args(argv)
    letters = {name: key for key, name in NAMES.items()}
    checks = [letters.get(c.strip(), c.strip()) for c in args.only.split(",") if c.strip()]
    allowed = [*NAMES, "speed"]
    if not checks or any(c not in allowed for c in checks):
        parser.error(f"--only must list some of {allowed}, got {args.only!r}")
    if args.threads < 1 or args.repeats < 1:
        parser.error(f"--threads and --repeats must be >= 1, got {args.threads} and {args.repeats}")
    if args.keep is not None and args.keep.exists():
        parser.error(f"--keep={str(args.keep)!r} exists: give a new folder")
    for key in [c for c in checks if c in NAMES]:  # a template with a placeholder of its own: refused before work
        for side in ("before", "after"):
            try:
                template(args, key, side).format(python="python", out="out", runs="runs", **sizes(args.quick))
            except (KeyError, IndexError, ValueError) as error:
                parser.error(f"--{NAMES[key]}-cmd-{side} may use the placeholders {{python}} {{out}} {{runs}} "
                             f"{' '.join('{%s}' % name for name in SIZES)}, got {template(args, key, side)!r} ({error!r})")
    after = resolve(args.after)
    before = resolve(args.before) if args.before else after and git("merge-base", "main", after)
    for name, rev, commit in (("--after", args.after, after), ("--before", args.before, before)):
        if commit is None:
            parser.error(f"{name} must name a commit here (a branch, tag or hash), got {rev!r}")
    commits = {"before": before, "after": after}
    if before == after and args.before is None:
        print(f"note: the merge base of {args.after} and main is {args.after} itself: both sides are one commit "
              "(give --before)", flush=True)
    # the stamp of this checkout, taken now: the speed rows replace this process's inspection package
    from inspection.results import write_results

    print(f"before {before[:12]} ({git('log', '-1', '--format=%s', before)[:80]})\n"
          f"after  {after[:12]} ({git('log', '-1', '--format=%s', after)[:80]})\n"
          f"checks {', '.join(checks)}{' (quick)' if args.quick else ''}", flush=True)
    started = time.perf_counter()
    results: dict = {"what": "two commits side by side: bit-for-bit outputs and speed ratios in one process",
                     "commits": commits, "quick": args.quick, "checks": {}}
    scratch = Path(tempfile.mkdtemp(prefix="before-after-"))
    try:
        with worktrees(commits, scratch / "worktrees") as wts:
            for key in [c for c in checks if c in NAMES]:
                results["checks"][NAMES[key]] = run_check(key, args, commits, wts, scratch / "outputs")
            if "speed" in checks:
                results["speed"] = speed(args, wts)
    finally:
        if args.keep is not None and (scratch / "outputs").exists():
            shutil.copytree(scratch / "outputs", args.keep)
        shutil.rmtree(scratch, ignore_errors=True)
    results["seconds"] = round(time.perf_counter() - started, 1)
    different = [name for name, r in results["checks"].items() if not r.get("identical")]
    if results["checks"]:
        print(f"{len(results['checks']) - len(different)} of {len(results['checks'])} checks identical"
              + (f"; not: {', '.join(different)}" if different else ""))
    print(f"{results['seconds']} s in all", flush=True)
    if args.write:
        print(f"wrote {write_results(args.write, results)} (then: python benchmarks/results_index.py)")
    return 1 if different else 0


if __name__ == "__main__":
    sys.exit(main())
