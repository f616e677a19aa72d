"""The NNC (docs/training.md): actor and critic networks, the training env, checkpoints and a deterministic policy.

- :func:`policy_network` / :func:`value_network`: 2×256 tanh MLPs with RLlib's initialization.
- :func:`stochastic_actor`: the training policy, a torchrl ``ProbabilisticActor`` over a diagonal Gaussian
  whose log-std is a network output (RLlib's ``DiagGaussian``, ``free_log_std=False``). Samples are not
  squashed: the env clips them to [-1, 1] N, as RLlib's action clipping does, and the log-probabilities
  PPO needs are those of the unclipped samples.
- :func:`make_env`: a policy's env from its training settings (rta, lab noise), assembled by
  :func:`inspection.factory.make_env`; the policy sees a float32 ``observation`` [B, 6 | 11].
- :func:`save_checkpoint` (atomic) / :func:`load_checkpoint` (``weights_only=True``).
- :func:`load_policy`: a trained run (or checkpoint file) as a :class:`DeterministicPolicy`, the mean action.
- :func:`run_episodes` / :func:`evaluate`: deterministic episodes, their docs/observations_and_reward.md and safety metrics, recorded.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import TensorSpec
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from inspection import factory
from inspection.env import OBS_VARIANTS, SUN_ANGLE_OBS, _check_choice, observation_size
from inspection.transforms import observation_scale

HIDDEN = (256, 256)
ACTION_SIZE = 3
CHECKPOINT_FORMAT = "inspection-ppo"
CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "last.pt"


# ------------------------------------------------------------------ networks
def _normc_(linear: nn.Linear, std: float) -> nn.Linear:
    """RLlib's ``normc_initializer``: each output unit's weight row has norm ``std``; zero bias."""
    with torch.no_grad():
        linear.weight.normal_(0.0, 1.0)
        linear.weight.mul_(std / linear.weight.pow(2).sum(dim=1, keepdim=True).sqrt())
        linear.bias.zero_()
    return linear


def mlp(in_features: int, out_features: int, hidden: tuple[int, ...] = HIDDEN, output_std: float = 0.01) -> nn.Sequential:
    """``Linear Tanh Linear Tanh Linear``: hidden layers normc(1.0), output layer normc(``output_std``)."""
    layers, width = [], in_features
    for size in hidden:
        layers += [_normc_(nn.Linear(width, size), 1.0), nn.Tanh()]
        width = size
    layers.append(_normc_(nn.Linear(width, out_features), output_std))
    return nn.Sequential(*layers)


def policy_network(obs: str, hidden: tuple[int, ...] = HIDDEN, init_log_std: float = 0.0) -> nn.Sequential:
    """observation [..., 6 | 11] -> [..., 6]: the mean of the 3 thrusts, then their log-std.

    ``init_log_std`` is the initial bias of the log-std outputs (RLlib: 0, a std of 1 N at the start).
    """
    network = mlp(observation_size(obs), 2 * ACTION_SIZE, hidden)
    with torch.no_grad():
        network[-1].bias[ACTION_SIZE:] = init_log_std
    return network


def value_network(obs: str, hidden: tuple[int, ...] = HIDDEN) -> nn.Sequential:
    """observation [..., 6 | 11] -> state value [..., 1] (a separate network, RLlib ``vf_share_layers=False``)."""
    return mlp(observation_size(obs), 1, hidden)


def stochastic_actor(network: nn.Module, action_spec: TensorSpec | None = None) -> ProbabilisticActor:
    """The training policy: writes ``loc``, ``scale`` = exp(log-std), ``action`` and ``action_log_prob``."""
    module = TensorDictModule(
        nn.Sequential(network, NormalParamExtractor(scale_mapping="exp")),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=IndependentNormal,
        distribution_kwargs={"tanh_loc": False},
        return_log_prob=True,
    )


def value_operator(network: nn.Module) -> ValueOperator:
    """The critic: ``observation`` -> ``state_value``."""
    return ValueOperator(network, in_keys=["observation"])


class DeterministicPolicy(nn.Module):
    """The deterministic NNC: normalized float32 observation [..., 6 | 11] -> mean thrust [..., 3] N.

    The mean is clipped to [-1, 1] N like every action the env applies (``clip=False`` returns it raw).
    Attributes: ``obs`` ("none" | "all"), ``sun_angle_obs``, ``observation_size``, ``env_kwargs`` (the
    ``InspectionEnv`` keywords it was trained with, for :func:`make_env`), ``rta`` (the training filter's
    options, ``None`` when off), ``config`` (the run's resolved config, a plain dict) and ``metadata``
    (the checkpoint's step count, iteration, path, ...).
    """

    def __init__(self, network: nn.Module, obs: str, sun_angle_obs: str = "wrapped", clip: bool = True,
                 env_kwargs: Mapping | None = None, rta: Mapping | None = None, config: Mapping | None = None,
                 metadata: Mapping | None = None, lab_noise: Mapping | None = None):
        super().__init__()
        _check_choice("obs", obs, OBS_VARIANTS)
        _check_choice("sun_angle_obs", sun_angle_obs, SUN_ANGLE_OBS)
        self.network = network
        self.obs, self.sun_angle_obs, self.clip = obs, sun_angle_obs, clip
        self.observation_size = observation_size(obs)
        self.env_kwargs = dict(env_kwargs or {})
        self.rta = dict(rta) if rta else None
        self.lab_noise = dict(lab_noise) if lab_noise is not None else None
        self.config = dict(config or {})
        self.metadata = dict(metadata or {})

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.observation_size:
            raise ValueError(
                f"this policy was trained with obs={self.obs!r} ({self.observation_size} inputs), "
                f"got an observation of shape {list(observation.shape)}"
            )
        mean = self.network(observation.to(torch.float32))[..., :ACTION_SIZE]
        return mean.clamp(-1.0, 1.0) if self.clip else mean

    def as_module(self) -> TensorDictModule:
        """The policy as a tensordict module: ``observation`` -> ``action``, for env rollouts."""
        return TensorDictModule(self, in_keys=["observation"], out_keys=["action"])

    def make_env(self, num_envs: int = 1, *, rta: bool | Mapping | None = None, device=None, seed: int | None = None,
                 lab_noise: bool | Mapping | None = None, **env_overrides) -> TransformedEnv:
        """An env this policy can drive: its training env kwargs (``env_overrides`` win) and obs variant.

        ``rta`` and ``lab_noise``: ``None`` keeps the training setting, ``False`` turns it off, ``True`` or
        options on.
        """
        rta = self.rta if rta is None else rta
        lab_noise = self.lab_noise if lab_noise is None else lab_noise
        return make_env(self.obs, num_envs, env={**self.env_kwargs, **env_overrides}, rta=rta,
                        sun_angle_obs=self.sun_angle_obs, device=device, seed=seed, lab_noise=lab_noise)


# ----------------------------------------------------------------------- env
SAFETY_FILTER_TARGET = "inspection.rta.transform.SafetyFilter"
LAB_NOISE_TARGET = "inspection.lab.noise.LabNoise"


def rta_options(rta: bool | Mapping | None) -> dict | None:
    """The SafetyFilter keywords of an rta setting (``None`` when off): a bool or an ``rta`` config group."""
    if rta is None or rta is False:
        return None
    if rta is True:
        return {}
    options = {k: v for k, v in dict(rta).items() if k != "_target_"}
    if not options.pop("enabled", True):
        return None
    return options


def lab_noise_options(lab_noise: bool | Mapping | None) -> dict | None:
    """The ``LabNoise`` keywords of a lab_noise setting (``None`` when off): a bool or the config group."""
    if lab_noise is None or lab_noise is False:
        return None
    if lab_noise is True:
        return {}
    options = {k: v for k, v in dict(lab_noise).items() if k != "_target_"}
    return options if options.pop("enabled", True) else None


def make_env(obs: str = "all", num_envs: int = 1, *, env: Mapping | None = None, rta: bool | Mapping | None = None,
             sun_angle_obs: str = "wrapped", device=None, seed: int | None = None,
             lab_noise: bool | Mapping | None = None) -> TransformedEnv:
    """``InspectionEnv(batch_size=[num_envs], obs, **env)`` with the transforms the policy needs.

    Args:
        obs: "none" | "all".
        env: ``InspectionEnv`` keywords (reward, illumination, crash_radius, max_distance, max_steps, dt).
        rta: ``None``/``False`` (off), ``True`` (the filter's defaults) or the rta config group
            (``enabled`` plus ``SafetyFilter`` keywords). The filter acts on the action the base env
            receives; the rollout keeps the policy's own action (the right one for PPO log-probs).
        lab_noise: ``None``/``False`` (off), ``True`` or the lab_noise config group (``LabNoise`` keywords):
            the policy and the filter see the state the lab's closed loop would measure. With it on, a
            filter left at the default ``position``/``velocity`` keys reads ``measured_position`` /
            ``measured_velocity`` instead, as the lab's RTA does.
    """
    transforms = []
    noise = lab_noise_options(lab_noise)
    if noise is not None:
        transforms.append({"_target_": LAB_NOISE_TARGET, **noise})
    options = rta_options(rta)
    if options is not None:
        if noise is not None:
            for name in ("position", "velocity"):
                if options.get(f"{name}_key", name) == name:
                    options[f"{name}_key"] = f"measured_{name}"
        transforms.append({"_target_": SAFETY_FILTER_TARGET, **options})
    return factory.make_env(obs, num_envs, env=env, transforms=transforms, sun_angle_obs=sun_angle_obs,
                            device=device, seed=seed)


# --------------------------------------------------------------- evaluation
@torch.no_grad()
def run_episodes(policy: nn.Module, env: TransformedEnv, record: int = 0) -> tuple[dict[str, torch.Tensor], list[dict]]:
    """One deterministic episode in each of the env's B sub-envs; record the first ``record`` of them.

    Returns per-episode metrics, each [B]: ``num_inspected``, ``delta_v`` (m/s), ``success``, ``reward``
    (0.1·n_p − 0.1·ΔV), ``return`` (the env's own reward sum), ``length`` (steps), ``crash``,
    ``out_of_bounds``, ``min_distance`` (m), ``max_speed`` (m/s), ``rta_intervention_rate`` and
    ``rta_infeasible`` (zero without a safety filter), each a float64 tensor; and the recorded episodes
    as numpy arrays (time, position, velocity, thrust, num_inspected, delta_v, inspected at the end).
    """
    td = env.reset()
    B = td.batch_size[0]
    base = env.base_env
    finished = torch.zeros(B, dtype=torch.bool)
    final = {}
    min_distance = td["position"].norm(dim=-1)
    max_speed = td["velocity"].norm(dim=-1)
    interventions = torch.zeros(B, dtype=torch.float64)
    infeasible = torch.zeros(B, dtype=torch.float64)
    record = min(record, B)
    trace = {k: [] for k in ("position", "velocity", "thrust", "num_inspected", "delta_v")}
    trace["position"].append(td["position"][:record].clone())
    trace["velocity"].append(td["velocity"][:record].clone())
    trace["num_inspected"].append(td["num_inspected"][:record, 0].clone())
    for _ in range(base.max_steps):
        td["action"] = policy(td["observation"])
        td = env.step(td)
        nxt = td["next"]
        alive = ~finished
        if "action_applied" in nxt.keys():  # the safety filter's output
            applied = nxt["action_applied"]
        else:
            applied = td["action"].to(torch.float64).clamp(-1.0, 1.0)
        if "rta_intervened" in nxt.keys():
            interventions += (nxt["rta_intervened"].reshape(B) & alive).double()
            infeasible += (nxt["rta_infeasible"].reshape(B) & alive).double()
        min_distance = torch.where(alive, torch.minimum(min_distance, nxt["position"].norm(dim=-1)), min_distance)
        max_speed = torch.where(alive, torch.maximum(max_speed, nxt["velocity"].norm(dim=-1)), max_speed)
        if record:
            trace["position"].append(nxt["position"][:record].clone())
            trace["velocity"].append(nxt["velocity"][:record].clone())
            trace["thrust"].append(applied[:record].to(torch.float64).clone())
            trace["num_inspected"].append(nxt["num_inspected"][:record, 0].clone())
            trace["delta_v"].append(nxt["delta_v"][:record, 0].clone())
        done = nxt["done"].reshape(B) & alive
        for key in ("num_inspected", "episode_delta_v", "episode_reward", "success", "crash", "out_of_bounds", "step_count"):
            value = nxt[key].reshape(B).to(torch.float64)
            final[key] = torch.where(done, value, final.get(key, torch.zeros_like(value)))
        if record:
            final.setdefault("inspected", nxt["inspected"][:record].clone())
            keep = done[:record].unsqueeze(-1) | ~finished[:record].unsqueeze(-1)
            final["inspected"] = torch.where(keep, nxt["inspected"][:record], final["inspected"])
        finished |= done
        if finished.all():
            break
        td = step_mdp(td)
    length = final["step_count"]
    metrics = {
        "num_inspected": final["num_inspected"],
        "delta_v": final["episode_delta_v"],
        "success": final["success"],
        "reward": 0.1 * final["num_inspected"] - 0.1 * final["episode_delta_v"],
        "return": final["episode_reward"],
        "length": length,
        "crash": final["crash"],
        "out_of_bounds": final["out_of_bounds"],
        "min_distance": min_distance,
        "max_speed": max_speed,
        "rta_intervention_rate": interventions / length.clamp_min(1.0),
        "rta_infeasible": infeasible,
    }
    episodes = []
    stacked = {k: torch.stack(v).numpy() for k, v in trace.items()} if record else {}
    for i in range(record):
        steps = int(length[i])
        episodes.append({
            "time": np.arange(steps + 1) * base.dt,
            "position": stacked["position"][: steps + 1, i],
            "velocity": stacked["velocity"][: steps + 1, i],
            "num_inspected": stacked["num_inspected"][: steps + 1, i],
            # thrust [T - 1, 3] and delta_v [T - 1]: step t's, held from time t·dt to (t + 1)·dt.
            "thrust": stacked["thrust"][:steps, i],
            "delta_v": stacked["delta_v"][:steps, i],
            "inspected": final["inspected"][i].numpy(),
        })
    return metrics, episodes


def evaluate(policy: nn.Module, env: TransformedEnv) -> dict[str, torch.Tensor]:
    """The per-episode metrics of :func:`run_episodes`, nothing recorded."""
    return run_episodes(policy, env)[0]


def summarize(metrics: Mapping[str, torch.Tensor]) -> dict[str, float]:
    """Mean (and ``<name>_std``) of each per-episode metric of :func:`evaluate`."""
    out = {}
    for key, value in metrics.items():
        out[key] = value.double().mean().item()
        out[f"{key}_std"] = value.double().std(correction=0).item() if value.numel() > 1 else 0.0
    return out


# ---------------------------------------------------------------- checkpoints
def save_checkpoint(path: str | Path, checkpoint: Mapping) -> Path:
    """Write ``checkpoint`` to ``path`` atomically: a temporary file beside it, then ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(temporary, "wb") as file:
            torch.save(dict(checkpoint), file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()
    return path


def checkpoint_path(path_or_run_dir: str | Path) -> Path:
    """The checkpoint file of a run folder (``<run>/checkpoints/last.pt``), a checkpoints folder or a file."""
    path = Path(path_or_run_dir)
    if path.is_file():
        return path
    for candidate in (path / "checkpoints" / CHECKPOINT_NAME, path / CHECKPOINT_NAME):
        if candidate.is_file():
            return candidate
    if not path.exists():
        raise FileNotFoundError(f"no such run folder or checkpoint: {str(path)!r}")
    raise FileNotFoundError(
        f"no checkpoint in {str(path)!r}: looked for checkpoints/{CHECKPOINT_NAME} and {CHECKPOINT_NAME} "
        "(a run writes its first one after train.checkpoint_every iterations)"
    )


REQUIRED_KEYS = ("format", "version", "obs", "sun_angle_obs", "hidden", "state_dict", "value", "config")


def _load_failure(error: Exception) -> str:
    """What torch.load said, less its advice to load untrusted files with weights_only=False."""
    text = str(error)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    lines = [line.strip() for line in text.splitlines() if line.strip() and "weights_only" not in line]
    return f"{type(error).__name__}: {lines[0]}" if lines else type(error).__name__


def load_checkpoint(path_or_run_dir: str | Path, map_location="cpu") -> dict:
    """Read a training checkpoint with ``torch.load(weights_only=True)``; clear errors when it is not one."""
    path = checkpoint_path(path_or_run_dir)
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:
        # torch's own message advises weights_only=False, which would run whatever code the file holds
        raise ValueError(f"{str(path)!r} is not a readable checkpoint: corrupt, truncated or not written by "
                         f"inspection.train ({_load_failure(error)})") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{str(path)!r} is not an {CHECKPOINT_FORMAT} checkpoint written by inspection.train")
    missing = [key for key in REQUIRED_KEYS if key not in checkpoint]
    if missing:
        raise ValueError(f"{str(path)!r}: checkpoint lacks {missing}")
    if checkpoint["version"] > CHECKPOINT_VERSION:
        raise ValueError(f"{str(path)!r}: checkpoint version {checkpoint['version']} is newer than this code's "
                         f"{CHECKPOINT_VERSION}")
    checkpoint["path"] = str(path)
    return checkpoint


def load_policy(path_or_run_dir: str | Path, obs: str | None = None, *, clip: bool = True,
                map_location="cpu") -> DeterministicPolicy:
    """The trained NNC of a run folder (or checkpoint file) as a :class:`DeterministicPolicy` in eval mode.

    ``obs`` (if given) must be the checkpoint's observation variant. Raises ``FileNotFoundError`` when there
    is no checkpoint and ``ValueError`` when it is corrupt, not ours, or for the wrong variant.
    """
    checkpoint = load_checkpoint(path_or_run_dir, map_location)
    variant = checkpoint["obs"]
    if obs is not None:
        _check_choice("obs", obs, OBS_VARIANTS)
        if obs != variant:
            raise ValueError(f"{checkpoint['path']!r} is an NNC for obs={variant!r}, asked for obs={obs!r}")
    expected = observation_scale(variant, checkpoint["sun_angle_obs"])
    if "observation_scale" in checkpoint and not torch.allclose(checkpoint["observation_scale"].double(), expected):
        raise ValueError(f"{checkpoint['path']!r} was trained with an observation normalization this code does not "
                         "produce; retrain or fix inspection.transforms")
    network = policy_network(variant, tuple(checkpoint["hidden"])).requires_grad_(False)
    try:
        network.load_state_dict(checkpoint["state_dict"])
    except RuntimeError as error:
        raise ValueError(f"{checkpoint['path']!r}: the policy weights do not fit the network: {error}") from error
    metadata = {key: checkpoint.get(key) for key in ("path", "collected_steps", "iteration", "finished", "choices")}
    return DeterministicPolicy(
        network.eval(), variant, checkpoint["sun_angle_obs"], clip=clip, env_kwargs=checkpoint.get("env_kwargs"),
        rta=checkpoint.get("rta"), config=checkpoint["config"], metadata=metadata,
        lab_noise=checkpoint.get("lab_noise"),
    ).eval()


