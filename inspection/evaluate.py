"""Evaluate trained NNCs into the paper's Table 3; select the baseline and best NNCs; figures; export.

    python -m inspection.evaluate run=outputs/multirun/2026-12-12/10-00-00   # a sweep (or one run folder)

For every run folder under ``run`` (a folder holding ``checkpoints/last.pt``) it plays ``episodes``
deterministic episodes from the fixed ``seed`` with the RTA off and on, and writes into
``<run>/evaluation/``: ``metrics.json``, ``metrics.csv``, ``episodes.csv`` (one row per episode),
figures of the first episode and the exported policy. Into ``<run root>/evaluation/``: ``table3.md`` (laid
out like the paper's Table 3, mean ± std), ``runs.csv``, ``selected.yaml`` (read by the lab experiments) and
box plots across seeds.

TensorBoard: into the run folder itself (one event file ``*.evaluation``, replaced by the next evaluation),
so that the run's one HParams row (written by :mod:`inspection.train`) gets these metrics beside its
training hparams; the episode index is the step. Per RTA mode ``<rta>`` (off | on):
``evaluation/rta_<rta>/episode/<metric>`` (each episode), ``evaluation/rta_<rta>/mean/<metric>`` (the running
mean; its last point is the Table 3 mean, the HParams column), for the metrics of ``metrics.csv``, and the
histograms ``evaluation_distribution/rta_<rta>/{reward, num_inspected, delta_v, min_distance}``. The end-of-training
evaluation of :mod:`inspection.train` is tagged ``train_eval/`` (another seed, fewer episodes): never mixed.
The custom-scalars layout is :func:`inspection.tensorboard.dashboard_layout`, written into every run folder.

Selection, per observation variant, on the RTA-off evaluation: **best** = the highest mean reward;
**baseline** = the run of median mean reward (the lower median, the best excluded when there are two or
more runs). The paper's baseline NNCs are ordinary members of the population, which orbit the chief and
inspect nearly everything at a higher ΔV, not its worst; the median is a reproducible stand-in for "a
typical NNC".
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import re
import subprocess
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import torch
import yaml
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torch.utils.tensorboard import SummaryWriter

from inspection import plots
from inspection.checkpoint import find_runs, load_checkpoint, load_policy, save_checkpoint, slim
from inspection.factory import Composition, transform_enabled
from inspection.runs import atomic_text, atomic_write
from inspection.networks import DeterministicPolicy
from inspection.rollout import PAPER_TABLE_3, run_episodes, summarize
from inspection.progress import Progress, check_every, show_bar
from inspection.runs import cli, discarded_on_failure, lock_run, one_line_errors, register_resolvers, shown
from inspection.tensorboard import EVALUATION_PREFIX, dashboard_layout, write_episode_series
from inspection.transforms import observation_scale

log = logging.getLogger(__name__)

# (per-episode key, Table 3 label); the first four are the paper's columns.
METRICS = (
    ("num_inspected", "n_p"),
    ("delta_v", "ΔV (m/s)"),
    ("success", "success"),
    ("reward", "reward"),
    ("min_distance", "min distance (m)"),
    ("max_speed", "max speed (m/s)"),
    ("rta_intervention_rate", "RTA intervention rate"),
    ("rta_infeasible", "RTA infeasible steps"),
)


# ------------------------------------------------------------------- export
class ExportedPolicy(nn.Module):
    """The deterministic NNC with its docs/observations_and_reward.md normalization folded in: raw observation → thrust (N)."""

    def __init__(self, policy: DeterministicPolicy):
        super().__init__()
        self.network = policy.network
        self.register_buffer("scale", observation_scale(policy.obs, policy.sun_angle_obs).to(torch.float32))

    def forward(self, raw_observation: torch.Tensor) -> torch.Tensor:
        return self.network(raw_observation.to(torch.float32) * self.scale)[..., :3].clamp(-1.0, 1.0)


def export_policy(policy: DeterministicPolicy, folder: Path) -> dict[str, str]:
    """Write ``policy.pt2`` (``torch.export``; run it with ``torch.export.load(path).module()``) and, where
    the exporter works, ``policy.onnx`` (``torch.onnx.export(..., dynamo=True)``, which needs onnxscript);
    both take a batch of any size. Say what happened."""
    module = ExportedPolicy(policy).eval()
    example = torch.zeros(2, policy.observation_size)  # a batch of 1 would be specialized to a constant
    batch = {0: torch.export.Dim("batch")}
    notes = {}
    program = torch.export.export(module, (example,), dynamic_shapes=(batch,))
    atomic_write(folder / "policy.pt2", lambda f: torch.export.save(program, f))
    notes["torch_export"] = "policy.pt2"
    try:
        with _quiet_onnx_exporter():
            onnx_program = torch.onnx.export(module, (example,), input_names=["observation"], output_names=["action"],
                                             dynamic_shapes=(batch,), dynamo=True, verbose=False)
        with tempfile.TemporaryDirectory() as scratch:  # ONNXProgram.save wants a path
            onnx_program.save(str(Path(scratch) / "policy.onnx"))
            data = (Path(scratch) / "policy.onnx").read_bytes()
        atomic_write(folder / "policy.onnx", lambda f: f.write(data))
        notes["onnx"] = "policy.onnx"
    except Exception as error:  # the exporter needs the optional onnx and onnxscript packages
        notes["onnx"] = f"not exported: {type(error).__name__}: {error}".splitlines()[0]
    return notes


@contextlib.contextmanager
def _quiet_onnx_exporter():
    """Silence what torch 2.13's ONNX exporter says about itself, not about our model: a warning per
    torchvision operator it skips when torchvision is absent, and a FutureWarning its own decomposition
    pass raises on torch's pytree ``LeafSpec``."""
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)", category=FutureWarning)
            yield
    finally:
        registration.setLevel(level)


# ------------------------------------------------------------------- ship
SHIPPED_NAMES = ("baseline_none.pt", "best_none.pt", "baseline_all.pt", "best_all.pt", "selected.yaml")


def tracked_by_git(paths: Sequence[Path]) -> list[Path]:
    """Those of ``paths`` that exist and that git tracks (none outside a git work tree, or without git)."""
    tracked = []
    for path in paths:
        if not path.is_file():
            continue
        try:
            result = subprocess.run(["git", "ls-files", "--error-unmatch", "--", path.name], cwd=path.parent,
                                    capture_output=True)
        except OSError:  # no git here
            return []
        if result.returncode == 0:
            tracked.append(path)
    return tracked


def check_ship_folder(folder: str | Path, overwrite: bool = False) -> None:
    """Refuse to overwrite shipped NNCs that git tracks (the lab's defaults in ``policies/``) unless told to."""
    if overwrite:
        return
    tracked = tracked_by_git([Path(folder) / name for name in SHIPPED_NAMES])
    if tracked:
        raise FileExistsError(
            f"ship={str(folder)} would overwrite files tracked by git: {', '.join(str(p) for p in tracked)}. "
            "Add ship_overwrite=true to replace them, or ship into another folder (ship=<folder>)."
        )


def ship_selected(selected: Mapping[str, Mapping], folder: str | Path, overwrite: bool = False) -> list[Path]:
    """Write the selected NNCs as slim checkpoints ``<folder>/<name>.pt`` (policy weights, normalization,
    config; no critic, optimizer or RNG state) plus ``<folder>/selected.yaml`` naming their sources.

    Files that git tracks there are replaced only with ``overwrite`` (:func:`check_ship_folder`)."""

    check_ship_folder(folder, overwrite)
    folder = Path(folder)
    written, sources = [], {}
    for name, choice in selected.items():
        checkpoint = load_checkpoint(choice["run"])
        written.append(save_checkpoint(folder / f"{name}.pt", slim(checkpoint)))
        sources[name] = {"path": f"{name}.pt", "source": str(choice["run"]), "reward": float(choice["reward"]),
                         "seed": checkpoint["config"].get("seed"), "steps": checkpoint.get("collected_steps")}
    atomic_text(folder / "selected.yaml", yaml.safe_dump(sources, sort_keys=False))
    return written


# ------------------------------------------------------------------- files


def _csv(rows: Sequence[Mapping]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def run_info(run: Path, policy: DeterministicPolicy) -> dict:
    """What identifies a run in the tables: name, obs, seed, preset, env and training rta."""
    config = policy.config or {}
    choices = policy.metadata.get("choices") or {}
    return {
        "run": str(run),
        "name": run.name,
        "obs": policy.obs,
        "seed": config.get("seed"),
        "preset": choices.get("ppo", "?"),
        "env": choices.get("env", "?"),
        "train_rta": "on" if policy.composition.enabled("rta") else "off",
        "steps": policy.metadata.get("collected_steps"),
    }


# ----------------------------------------------------------------- selection
def select(rows: Sequence[Mapping]) -> dict[str, dict]:
    """``best``/``baseline`` per obs variant from the RTA-off rows (see the module docstring)."""
    selected = {}
    for obs in dict.fromkeys(r["obs"] for r in rows):  # every variant present, in the order of the rows
        runs = sorted((r for r in rows if r["obs"] == obs and r["rta"] == "off"), key=lambda r: r["reward"])
        if not runs:
            continue
        best = runs[-1]
        pool = runs[:-1] or runs
        baseline = pool[(len(pool) - 1) // 2]
        selected[f"best_{obs}"] = {"run": best["run"], "reward": best["reward"]}
        selected[f"baseline_{obs}"] = {"run": baseline["run"], "reward": baseline["reward"]}
    return selected


def table3(rows: Sequence[Mapping], selected: Mapping[str, Mapping]) -> str:
    """Markdown: the selected NNCs laid out like the paper's Table 3 beside it, then every run."""

    def cell(row, key, percent=False):
        if percent:
            return f"{100 * row[key]:.0f} %"
        return f"{row[key]:.3g} ± {row[key + '_std']:.3g}"

    lines = ["# Table 3: NNC performance", "",
             "| NNC | RTA | n_p | ΔV (m/s) | success | reward | paper n_p | paper ΔV | paper success | paper reward |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    by_run = {(r["run"], r["rta"]): r for r in rows}
    for label in ("baseline none", "best none", "baseline all", "best all"):
        choice = selected.get(label.replace(" ", "_"))
        if choice is None:
            continue
        p = PAPER_TABLE_3[label]
        paper = [f"{p[0][0]} ± {p[0][1]}", f"{p[1][0]} ± {p[1][1]}", f"{p[2]} %", f"{p[3][0]} ± {p[3][1]}"]
        for rta in ("off", "on"):
            row = by_run.get((choice["run"], rta))
            if row is None:
                continue
            ours = [cell(row, "num_inspected"), cell(row, "delta_v"), cell(row, "success", True), cell(row, "reward")]
            lines.append(f"| {label} ({row['name']}) | {rta} | " + " | ".join(ours + (paper if rta == "off" else ["", "", "", ""])) + " |")
    if not selected and rows:
        lines += ["", "No selection: it is made on the RTA-off evaluation, and this one ran only "
                      f"rta_modes={sorted({r['rta'] for r in rows})} (every run is below)."]
    alone = [obs for obs in ("none", "all")
             if f"best_{obs}" in selected and selected[f"best_{obs}"]["run"] == selected[f"baseline_{obs}"]["run"]]
    if alone:
        lines += ["", f"Note: only one run with obs {' and '.join(alone)}: its baseline and best are that same run "
                      "(the selection needs several seeds per variant; the paper trained 10)."]
    lines += ["", "## Every run", "",
              "| run | obs | seed | preset | RTA | " + " | ".join(label for _, label in METRICS) + " |",
              "|---|---|---|---|---|" + "---|" * len(METRICS)]
    for r in rows:
        values = [cell(r, key, key == "success") for key, _ in METRICS]
        lines.append(f"| {r['name']} | {r['obs']} | {r['seed']} | {r['preset']} | {r['rta']} | " + " | ".join(values) + " |")
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------- tensorboard
EVENT_SUFFIX = ".evaluation"
DEFAULT_FOLDER = "evaluation"  # <run>/evaluation/ and <root>/evaluation/
FOLDER_NAME = re.compile(r"[A-Za-z0-9._-]+")


def write_tensorboard(run: Path, per_mode: Mapping[str, Mapping[str, torch.Tensor]],
                      folder: str = DEFAULT_FOLDER) -> Path:
    """The evaluation's TensorBoard file in the run folder (see the module docstring); the previous
    evaluation's file is replaced. ``per_mode``: RTA mode ("off" | "on") -> per-episode metrics [episodes].
    An evaluation into another ``folder`` keeps its own file (suffix ``.<folder>``) and tags (``<folder>/...``)."""
    suffix = EVENT_SUFFIX if folder == DEFAULT_FOLDER else f".{folder}"
    prefix = EVALUATION_PREFIX if folder == DEFAULT_FOLDER else folder + "/rta_{rta}"
    for old in run.glob(f"events.out.tfevents.*{suffix}"):
        old.unlink()
    writer = SummaryWriter(log_dir=str(run), filename_suffix=suffix)
    for rta, metrics in per_mode.items():
        write_episode_series(writer, prefix.format(rta=rta), metrics, [key for key, _ in METRICS])
    writer.add_custom_scalars(dashboard_layout())  # also for runs trained before train wrote it
    writer.close()
    return max(run.glob(f"events.out.tfevents.*{suffix}"), key=lambda path: path.stat().st_mtime)


# --------------------------------------------------------------------- main
SAFETY_FILTER = {"_target_": "inspection.rta.transform.SafetyFilter"}  # the RTA-on mode's filter by default


@dataclass(frozen=True)
class EvaluationSettings:
    """How :func:`evaluate_runs` evaluates. Each run's env is its stored composition (the checkpoint's
    ``composition``: base env keywords and transforms by slot) replayed with these replacements:

    - ``env``: ``InspectionEnv`` keywords merged over the run's (the CLI's default: the paper's env, crash radius
      10 m, bounds 1000 m, illumination on, so that runs trained in other envs stand on one footing); ``None``
      keeps each run's own. ``max_steps`` shortens the episodes (wins over ``env["max_steps"]``).
    - ``transforms``: slot -> spec, replacing those slots (e.g. ``lab_noise`` switched off: the paper's env has
      none, whatever the run trained with); a slot not named keeps the run's own transform.
    - ``rta``: the modes, "off" and/or "on"; ``rta_spec`` the filter of the RTA-on mode (a ``SafetyFilter``
      spec; its state keys default to those of the run's own ``rta`` slot, so a run trained on measured
      states is filtered on them, when ``transforms`` replaces none). The RTA-off mode switches the slot off.
    - ``ship``: a folder to write the selected NNCs into (:func:`ship_selected`), whose git-tracked files are
      replaced only with ``ship_overwrite``. ``folder``: the results' folder name, in each run and in the root.
    """

    episodes: int = 100
    seed: int = 2024
    rta: Sequence[str] = ("off", "on")
    rta_spec: Mapping = field(default_factory=lambda: dict(SAFETY_FILTER))
    transforms: Mapping = field(default_factory=dict)
    env: Mapping | None = None
    max_steps: int | None = None
    obs: str | None = None
    record: int = 1
    figures: bool = True
    export: bool = True
    progress: bool | str = "auto"
    progress_every: float = 30.0
    ship: str | Path | None = None
    ship_overwrite: bool = False
    folder: str = DEFAULT_FOLDER

    def __post_init__(self):
        folder, episodes, seed = self.folder, self.episodes, self.seed
        if not (isinstance(folder, str) and FOLDER_NAME.fullmatch(folder) and folder not in (".", "..", "checkpoints")):
            raise ValueError(f"folder must be a plain folder name (letters, digits, '.', '_', '-'; not 'checkpoints'), "
                             f"got {folder!r}")
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        if isinstance(self.rta, str) or not self.rta or any(r not in ("off", "on") for r in self.rta):
            raise ValueError(f"rta_modes must list one or both of ['off', 'on'], got {self.rta!r}")
        object.__setattr__(self, "rta", tuple(dict.fromkeys(self.rta)))
        if self.env is not None and not isinstance(self.env, Mapping):
            raise ValueError(f"env must be a mapping of InspectionEnv keywords or None, got {self.env!r}")
        if not isinstance(self.rta_spec, Mapping) or "_target_" not in self.rta_spec:
            raise ValueError(f"rta_spec must be a transform spec with _target_, got {self.rta_spec!r}")
        if not isinstance(self.transforms, Mapping):
            raise ValueError(f"transforms must map slot names to transform specs, got {self.transforms!r}")
        show_bar(self.progress)  # a bad setting fails here, before any work
        check_every(self.progress_every)

    def composition(self, stored: Composition, rta: str) -> Composition:
        """The env of one run in one RTA mode: its stored composition with this evaluation's replacements."""
        env = {**(self.env or {}), **({} if self.max_steps is None else {"max_steps": self.max_steps})}
        spec = {**dict(self.rta_spec), "enabled": rta == "on"}
        own = stored.transforms.get("rta")
        if rta == "on" and not self.transforms and isinstance(own, Mapping):
            # every transform of the run is kept: filter the state its own filter read (measured, with lab noise)
            spec = {**{k: own[k] for k in ("position_key", "velocity_key") if k in own}, **spec}
        return stored.replace(env, **dict(self.transforms), rta=spec)


def evaluate_runs(root: str | Path, settings: EvaluationSettings | None = None) -> dict:
    """Evaluate every run under ``root`` (see :class:`EvaluationSettings`); write the per-run and per-sweep
    files; return the rows, the selection and the folder written."""
    settings = settings or EvaluationSettings()
    if settings.ship is not None:
        check_ship_folder(settings.ship, settings.ship_overwrite)  # before the evaluation, not after it
    root = Path(root)
    runs = find_runs(root)
    # Load every policy before writing anything: a bad checkpoint stops the whole job with no output.
    policies = [(run, load_policy(run, settings.obs)) for run in runs]
    with contextlib.ExitStack() as locks:  # one writer per run: a training or another evaluation holds it
        for run in runs:
            locks.enter_context(lock_run(run))
        return _evaluate_locked(root, policies, settings)


def _evaluate_locked(root: Path, policies, settings: EvaluationSettings) -> dict:
    rows, groups = [], {}
    jobs = [(run, policy, rta) for run, policy in policies for rta in settings.rta]
    log.info("evaluating %d run(s), RTA %s, %d episodes each, into %s and <run>/%s", len(policies),
             " and ".join(settings.rta), settings.episodes, shown(root / settings.folder), settings.folder)
    progress = Progress(len(jobs), f"evaluate {settings.episodes} episodes", unit="evaluation", setting=settings.progress,
                        every=settings.progress_every, logger=log)
    per_run: dict[Path, dict] = {}
    for run, policy, rta in jobs:
        composition = settings.composition(policy.composition, rta)
        eval_env = composition.build(settings.episodes, seed=settings.seed)
        metrics, recorded = run_episodes(policy, eval_env, settings.record)
        info = run_info(run, policy)
        summary = summarize(metrics)
        rows.append({**info, "rta": rta, "episodes": settings.episodes, **summary})
        entry = per_run.setdefault(run, {"info": info, "results": {}, "episodes": [], "recorded": {}, "metrics": {},
                                         "composition": {}})
        entry["results"][rta] = summary
        entry["metrics"][rta] = metrics
        entry["recorded"][rta] = recorded
        entry["composition"][rta] = composition.to_dict()
        for i in range(settings.episodes):
            entry["episodes"].append({"rta": rta, "episode": i, **{k: float(v[i]) for k, v in metrics.items()}})
        progress.update(1, run=f"{run.name} rta={rta}", n_p=round(summary["num_inspected"], 1),
                        reward=round(summary["reward"], 2))
    progress.close()

    folder = settings.folder
    for run, entry in per_run.items():
        out = run / folder
        info = entry["info"]
        policy = dict(policies)[run]
        first = next(iter(entry["composition"].values()))
        noise = first["transforms"].get("lab_noise")
        result = {**info, "episodes": settings.episodes, "seed_eval": settings.seed,
                  "rta_options": dict(settings.rta_spec), "env_eval": first["env"],
                  "lab_noise_eval": noise if transform_enabled(noise) else None,
                  "composition_eval": entry["composition"], "results": entry["results"]}
        if settings.export:
            result["export"] = export_policy(policy, out)
        atomic_text(out / "metrics.json", json.dumps(result, indent=2))
        atomic_text(out / "metrics.csv", _csv([r for r in rows if r["run"] == str(run)]))
        atomic_text(out / "episodes.csv", _csv(entry["episodes"]))
        write_tensorboard(run, entry["metrics"], folder)
        for rta_name in entry["results"]:
            if settings.figures and entry["recorded"][rta_name]:
                # the trial id of the HParams tab (obs, seed, preset), not the run's long folder name
                title = f"obs {info['obs']}, seed {info['seed']}, {info['preset']} preset: RTA {rta_name}"
                plots.save(plots.episode_figure(entry["recorded"][rta_name][0], title), out / "figures" / f"episode_rta_{rta_name}")
        groups.setdefault(f"{info['obs']}", {k: [] for k, _ in METRICS})
        for key, _ in METRICS:
            groups[info["obs"]][key].append(entry["results"]["off" if "off" in entry["results"] else "on"][key])

    out = root / folder
    selected = select(rows)
    atomic_text(out / "table3.md", table3(rows, selected))
    atomic_text(out / "runs.csv", _csv(rows))
    atomic_text(out / "selected.yaml", yaml.safe_dump({"episodes": settings.episodes, "seed": settings.seed, **selected},
                                                      sort_keys=False))
    if settings.figures:
        plots.save(plots.metric_boxplots(groups, METRICS[:4]), out / "boxplots")
    if settings.ship is not None:
        ship_selected(selected, settings.ship, settings.ship_overwrite)
    return {"rows": rows, "selected": selected, "folder": out}


def settings_from_config(cfg: DictConfig) -> EvaluationSettings:
    """The CLI's settings: the env group's env and no lab noise (the paper's), or each run's own env and
    lab noise with ``in_training_env=true``; a lab_noise group that is on replaces the run's in either case.
    The rta group is the RTA-on mode's filter; ``rta=off`` drops that mode."""
    if not isinstance(cfg.in_training_env, bool):
        raise ValueError(f"in_training_env must be true or false, got {cfg.in_training_env!r}")
    rta_spec = OmegaConf.to_container(cfg.rta, resolve=True)
    noise = OmegaConf.to_container(cfg.lab_noise, resolve=True)
    keep_own_noise = cfg.in_training_env and not transform_enabled(noise)
    modes = [m for m in cfg.rta_modes if transform_enabled(rta_spec) or m == "off"]
    return EvaluationSettings(
        episodes=cfg.episodes, seed=cfg.seed, rta=tuple(modes),
        rta_spec={k: v for k, v in rta_spec.items() if k != "enabled"},
        transforms={} if keep_own_noise else {"lab_noise": noise},
        env=None if cfg.in_training_env else OmegaConf.to_container(cfg.env, resolve=True),
        max_steps=cfg.max_steps, obs=cfg.obs, record=cfg.record, figures=cfg.figures, export=cfg.export,
        progress=cfg.progress, progress_every=cfg.progress_every, ship=cfg.ship, ship_overwrite=cfg.ship_overwrite, folder=cfg.folder)


register_resolvers()  # before @hydra.main composes conf/evaluate.yaml


@hydra.main(version_base="1.3", config_path="conf", config_name="evaluate")
@one_line_errors
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(int(cfg.num_threads))
    with discarded_on_failure():  # a failed evaluation leaves no folder of its own behind
        result = evaluate_runs(cfg.run, settings_from_config(cfg))
    print((result["folder"] / "table3.md").read_text())
    print(f"wrote {result['folder']} (table3.md, runs.csv, selected.yaml) and */evaluation/ per run")


if __name__ == "__main__":
    cli(main)
