"""What inspection writes for TensorBoard: the tags, a run's HParams row, the custom-scalars layout.

The tags: docs/training.md#what-a-run-writes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig
from tensorboard.plugins.hparams import plugin_data_pb2
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams

EVAL_TAGS = ("reward", "num_inspected", "delta_v", "success", "crash", "out_of_bounds", "length")
# the two deterministic evaluations, never mixed: train's at the end of training and inspection.evaluate's
TRAIN_EVAL_PREFIX = "train_eval"
EVALUATION_PREFIX = "evaluation/rta_{rta}"
# the same in every run (TensorBoard shows the columns of one run's experiment)
HPARAMS_METRIC_KEYS = ("reward", "num_inspected", "delta_v", "success")
# those a run writes itself (a team's run has no others)
TRAINING_HPARAMS_METRICS = (tuple(f"{TRAIN_EVAL_PREFIX}/mean/{key}" for key in HPARAMS_METRIC_KEYS)
                            + ("episode/reward", "episode/success"))
HPARAMS_METRICS = (
    tuple(f"{EVALUATION_PREFIX.format(rta=rta)}/mean/{key}" for rta in ("off", "on") for key in HPARAMS_METRIC_KEYS)
    + TRAINING_HPARAMS_METRICS
)
HISTOGRAM_KEYS = ("reward", "num_inspected", "delta_v", "min_distance")
# shown by default (TensorBoard shows five, those marked "differs" first)
HPARAMS_SHOWN = ("obs", "seed", "preset", "env", "rta", "learn")
_SHORT = {"reward": "reward", "num_inspected": "n_p", "delta_v": "ΔV", "success": "success"}


def metric_display_name(tag: str) -> str:
    """HParams column header: ``evaluation/rta_off/mean/delta_v`` -> ``eval RTA off: ΔV``."""
    parts = tag.split("/")
    key = _SHORT.get(parts[-1], parts[-1])
    if parts[0] == "evaluation":
        return f"eval {parts[1].replace('rta_', 'RTA ')}: {key}"
    if parts[0] == TRAIN_EVAL_PREFIX:
        return f"train_eval: {key}"
    return f"training {parts[0]}: {key}"


def run_label(cfg: DictConfig, choices: dict) -> str:
    """A run's HParams trial id: ``<obs> s<seed> <preset>``, plus non-default env, rta, lab-noise choices
    (``all s3 paper rta-on``)."""
    label = f"{cfg.obs.variant} s{cfg.seed} {choices.get('ppo', '?')}"
    for group, default in (("env", "paper"), ("rta", "off"), ("lab_noise", "off")):
        if choices.get(group, default) != default:
            label += f" {group}-{choices[group]}"
    return label


def write_hparams(writer: SummaryWriter, cfg: DictConfig, choices: dict, device: torch.device) -> None:
    """The run's HPARAMS row, named by :func:`run_label`, with the :data:`HPARAMS_METRICS` columns."""
    ppo = cfg.ppo
    label = run_label(cfg, choices)
    values = {
        "name": label, "obs": cfg.obs.variant, "seed": cfg.seed, "preset": choices.get("ppo", "?"),
        "env": choices.get("env", "?"), "rta": choices.get("rta", "on" if cfg.rta.enabled else "off"),
        "learn": choices.get("learn", "env"), "lab_noise": choices.get("lab_noise", "off"),
        "reward": cfg.env.reward if isinstance(cfg.env.reward, str) else "custom", "num_envs": ppo.num_envs,
        "batch_size": ppo.batch_size, "minibatch_size": ppo.minibatch_size, "epochs": ppo.epochs, "lr": ppo.lr,
        "total_steps": cfg.train.total_steps, "device": str(device), "sun_angle_obs": cfg.obs.sun_angle_obs,
    }
    experiment, session_start, _ = hparams(values, {tag: 0.0 for tag in HPARAMS_METRICS})
    value = experiment.value[0]
    data = plugin_data_pb2.HParamsPluginData.FromString(value.metadata.plugin_data.content)
    for info in data.experiment.hparam_infos:
        info.differs = info.name in HPARAMS_SHOWN
    for info in data.experiment.metric_infos:
        info.display_name = metric_display_name(info.name.tag)
    value.metadata.plugin_data.content = data.SerializeToString()
    # the trial id shown in the HParams table: the short label, not the long folder name
    value = session_start.value[0]
    data = plugin_data_pb2.HParamsPluginData.FromString(value.metadata.plugin_data.content)
    data.session_start_info.group_name = label
    value.metadata.plugin_data.content = data.SerializeToString()
    writer.file_writer.add_summary(experiment)
    writer.file_writer.add_summary(session_start)
    writer.add_custom_scalars(dashboard_layout())


def dashboard_layout() -> dict:
    """The custom-scalars layout, the same in every run folder (TensorBoard merges them)."""
    labels = {"reward": "reward", "num_inspected": "n_p", "delta_v": "ΔV (m/s)", "success": "success"}
    return {
        "training (per env step)": {
            f"episode/{key}: {label}": ["Multiline", [f"^episode/{key}$"]] for key, label in labels.items()
        },
        **{
            f"inspection.evaluate, RTA {rta} (running mean over episodes; the last point is Table 3's mean)": {
                f"{label}, RTA {rta}": ["Multiline", [f"^evaluation/rta_{rta}/mean/{key}$"]] for key, label in labels.items()
            } for rta in ("off", "on")
        },
        "inspection.evaluate (each episode)": {
            f"{label}, RTA {rta}": ["Multiline", [f"^evaluation/rta_{rta}/episode/{key}$"]]
            for key, label in labels.items() for rta in ("off", "on")
        },
        "train_eval: the end-of-training evaluation (train.eval_seed; running mean over episodes)": {
            f"{label}": ["Multiline", [f"^{TRAIN_EVAL_PREFIX}/mean/{key}$"]] for key, label in labels.items()
        },
    }


def write_episode_series(writer: SummaryWriter, prefix: str, metrics: dict[str, torch.Tensor],
                         keys=EVAL_TAGS) -> None:
    """Metrics [n] as ``<prefix>/episode/<key>``, their running mean ``<prefix>/mean/<key>``, and histograms."""
    for key in keys:
        if key not in metrics:
            continue
        values = metrics[key].double().reshape(-1)
        running = values.cumsum(0) / torch.arange(1, values.numel() + 1, dtype=torch.float64)
        for i, (value, mean) in enumerate(zip(values.tolist(), running.tolist())):
            writer.add_scalar(f"{prefix}/episode/{key}", value, i)
            writer.add_scalar(f"{prefix}/mean/{key}", mean, i)
        if values.numel() and key in HISTOGRAM_KEYS:
            writer.add_histogram(distribution_tag(prefix, key), values.float(), 0)


def distribution_tag(prefix: str, key: str) -> str:
    """``train_eval`` -> ``train_eval_distribution/<key>``, ``evaluation/rta_off`` ->
    ``evaluation_distribution/rta_off/<key>``: a TIME SERIES group of its own."""
    head, _, tail = prefix.partition("/")
    return "/".join(part for part in (f"{head}_distribution", tail, key) if part)


def write_evaluation_events(run: Path, per_mode: Mapping[str, Mapping[str, torch.Tensor]], keys: Sequence[str],
                            folder: str = "evaluation") -> Path:
    """Replace the run folder's event file ``*.<folder>`` (so the HParams row gets its metrics) with ``per_mode``
    (RTA mode -> metrics [episodes]) as ``<folder>/rta_<rta>/...`` series; returns its path."""
    suffix = f".{folder}"
    for old in run.glob(f"events.out.tfevents.*{suffix}"):
        old.unlink()
    writer = SummaryWriter(log_dir=str(run), filename_suffix=suffix)
    for rta, metrics in per_mode.items():
        write_episode_series(writer, f"{folder}/rta_{rta}", metrics, keys)
    writer.add_custom_scalars(dashboard_layout())  # also for runs trained before train wrote it
    writer.close()
    return max(run.glob(f"events.out.tfevents.*{suffix}"), key=lambda path: path.stat().st_mtime)
