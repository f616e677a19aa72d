"""Where training's time goes, as ratios measured in one process (issue 21's baseline).

    python benchmarks/train_throughput.py [--envs 64] [--minibatch 2048] [--repeats 5] [--threads 1] [--device cpu]
        [--out results/train_throughput.json]

1. **The update:** one PPO minibatch step of ``inspection.ppo.ppo_update`` (its plain-tensor ``ppo_loss``: the
   clipped surrogate, the RLlib KL penalty and value clip; backward, gradient clipping, Adam) against a plain-tensor step of the same two 2×256
   tanh networks on the same minibatch (diagonal Gaussian log-prob, clipped ratio, clipped value loss, analytic
   KL, backward, Adam), written here without torchrl. Ratio = ours / plain (1.0: no overhead).
2. **Collection:** ``inspection.collect.rollouts`` with the policy in the loop, as ``inspection.train`` runs it (and,
   for reference, torchrl's ``Collector``, which it replaced), against the env alone stepping the same number of
   env steps with the actions the policy took, from the same start (so with the same resets), at the same B and
   obs. Ratio = collection env-steps/s / env-only env-steps/s, against two baselines: the bare ``InspectionEnv``
   (``ratio``) and the composed env that training steps, the bare env inside its ``TransformedEnv`` (InitTracker
   and the float32 door, ``inspection.factory``; ``ratio_composed_env``): the first counts the policy, the loop and
   the transforms as collection's cost, the second the policy and the loop only.
3. **Populations:** ``train.population`` (inspection.population) against separate runs on this machine's 2 cores,
   through the real entry point (``python -m inspection.train +obs=all ppo=fast``, ``--population-steps`` steps per
   run or member, no final evaluation), each configuration timed once: 10 separate runs two at a time (one pair
   measured: a pair of one-thread jobs, as the README's sweeps run them), against two populations of K = 5 at a
   time (one thread each, as ``inspection.reproduce`` runs the obs none and all populations side by side) and one
   population of K = 10 on two threads. Rate = run steps per second of wall time (process start included) and of
   training (the ``done:`` line); ratio = population / separate.
The fast preset's settings (obs all, 64 envs, minibatch 2048). Each timing in 1 is the minimum over ``--repeats``.
In 2 each loop runs interleaved with the two baselines step by step (before each policy call the bare and the
composed env replay the previous action, timed apart), and the times are summed over ``--repeats`` batches of
one long collection (as training collects) after a warm-up batch: on a
shared host the speed swings by 2x within minutes, and separate timings of a loop and its baseline, even the
minimum of several, measured the swing more than the loop.
``--device cuda`` runs all three on the GPU (the population row's jobs with ``device=cuda``); every line printed
and the file name the device.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import torch
from tensordict.nn import TensorDictModuleBase
from torch.distributions import Normal
from torchrl.collectors import Collector

from inspection.collect import rollouts
from inspection.factory import Composition
from inspection.networks import policy_network, stochastic_actor, value_network, value_operator
from inspection.results import best_time, synchronize, write_results
from inspection.ppo import make_learner, ppo_update
from inspection.trainer import resolve_device

PPO = SimpleNamespace(epochs=1, value_clip=10.0, value_clip_style="rllib", critic_coeff=1.0, max_grad_norm=0.5,
                      clip_epsilon=0.3, kl_coeff=0.2, lr=2e-4, gamma=0.99, gae_lambda=0.928544, entropy_coeff=0.0,
                      normalize_advantage=True)


def plain_step(actor_net, value_net, optimizer, batch: dict, kl_coeff: float) -> None:
    """The same minibatch step in plain tensors: what the update's arithmetic costs without a framework."""
    out = actor_net(batch["observation"])
    loc, scale = out[:, :3], out[:, 3:].exp()
    dist = Normal(loc, scale, validate_args=False)  # as ppo_loss: no argument checks, the same arithmetic
    log_prob = dist.log_prob(batch["action"]).sum(-1)
    advantage = batch["advantage"]
    advantage = (advantage - advantage.mean()) / advantage.std().clamp_min(1e-6)
    ratio = (log_prob - batch["log_prob"]).exp()
    objective = -torch.minimum(ratio * advantage, ratio.clamp(1 - PPO.clip_epsilon, 1 + PPO.clip_epsilon) * advantage)
    value = value_net(batch["observation"]).squeeze(-1)
    critic = ((value - batch["value_target"]) ** 2).clamp(max=PPO.value_clip)
    old = Normal(batch["loc"], batch["scale"], validate_args=False)
    kl = torch.distributions.kl_divergence(old, dist).sum(-1)
    loss = objective.mean() + PPO.critic_coeff * critic.mean() + kl_coeff * kl.mean()
    optimizer.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_([p for g in optimizer.param_groups for p in g["params"]], PPO.max_grad_norm)
    optimizer.step()


class Replay:
    """An env that replays, one step behind, the actions a collection loop takes: timed on its own, it is the
    env-only baseline of that loop interleaved with it step by step, so the two meet the same moment's machine
    (on a shared host the speed swings by 2x within minutes: separate timings of the two are not comparable)."""

    def __init__(self, env):
        self.env, self.seconds, self.td = env, 0.0, None

    def step(self, action: torch.Tensor | None) -> None:
        synchronize()
        start = time.perf_counter()
        if self.td is None:
            self.td = self.env.reset()
        else:
            self.td["action"] = action
            _, self.td = self.env.step_and_maybe_reset(self.td)
        synchronize()
        self.seconds += time.perf_counter() - start


class Interleaved(TensorDictModuleBase):
    """A policy that, before each call, steps the replays with the action of its previous call (the first call
    resets them) and keeps the time that took apart from the loop's. A tensordict module, as the Collector
    wants its policies."""

    def __init__(self, policy, replays: list[Replay], key="action"):
        super().__init__()
        self.policy, self.replays, self.key, self.action = policy, replays, key, None
        self.in_keys = list(getattr(policy, "in_keys", ["observation"]))
        self.out_keys = list(getattr(policy, "out_keys", ["loc", "scale", key, "action_log_prob"]))
        if hasattr(policy, "complete"):  # the per-batch work rollouts asks the policy for (its log-probabilities)
            self.complete = policy.complete

    def catch_up(self) -> None:
        for replay in self.replays:
            replay.step(self.action)

    def forward(self, tensordict):
        self.catch_up()
        out = self.policy(tensordict)
        self.action = out.get(self.key)
        return out

    @property
    def replay_seconds(self) -> float:
        return sum(replay.seconds for replay in self.replays)


def collection_times(actor, sampling, envs: int, frames: int, repeats: int,
                     device: torch.device) -> dict:
    """Each loop's time against the bare and the composed env replaying its actions, interleaved step by step
    (:class:`Replay`), summed over ``repeats`` batches of ``frames`` env steps after a warm-up batch, the loop
    going on across batches as in training: ``rollouts`` with the policy's plain-tensor sampling in the loop
    (``sampling``, as train collects) and torchrl's ``Collector`` with the torchrl ``actor``. The replays start
    from the same env seed as their loop, so they meet the same episode ends and resets: only the loop and the
    policy differ."""
    totals = {}
    for name in ("rollouts", "collector"):
        env = Composition("all").build(envs, device=device, seed=0)
        policy = Interleaved(sampling if name == "rollouts" else actor, [])
        total = frames * (repeats + 1)
        if name == "rollouts":
            batches = rollouts(env, policy, frames, total)
        else:  # its construction calls the policy once on a made-up tensordict: the replays join after it
            collector = Collector(env, policy, frames_per_batch=frames, total_frames=total)
            batches = iter(collector)
            policy.action = None
        bare = Replay(Composition("all").build(envs, device=device, seed=0).base_env)
        composed = Replay(Composition("all").build(envs, device=device, seed=0))
        policy.replays = [bare, composed]
        row = {"loop": 0.0, "bare": 0.0, "composed": 0.0}
        for repeat in range(repeats + 1):
            before = {"replays": policy.replay_seconds, "bare": bare.seconds, "composed": composed.seconds}
            synchronize()
            start = time.perf_counter()
            data = next(batches)
            synchronize()
            wall = time.perf_counter() - start
            if repeat:  # the first is a warm-up
                row["loop"] += wall - (policy.replay_seconds - before["replays"])  # the loop's own time
                row["bare"] += bare.seconds - before["bare"]
                row["composed"] += composed.seconds - before["composed"]
        if name == "collector":
            collector.shutdown()
        policy.catch_up()  # the last action: the replays have now taken every step the loop took
        for replay in (bare, composed):
            if not torch.equal(replay.td["position"], data["next", "position"][:, -1]) and \
                    not data["next", "done"][:, -1].any():
                raise RuntimeError(f"the replay left {name}'s trajectory: the env-only baseline is not the same work")
        totals[name] = row
    return totals


DONE = re.compile(r"done: .*? in ([0-9.]+) s")


def train_process(job: list[str], folder: Path) -> subprocess.Popen:
    """``python -m inspection.train`` with the fast preset and the ``job``'s overrides (obs all unless it gives
    ``+obs=``) into ``folder``, one thread unless told, its output into ``folder/console.log`` (a file, not a
    pipe: a full pipe would stall the job)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    obs = [] if any(o.startswith("+obs=") for o in job) else ["+obs=all"]
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "console.log", "w") as console:  # the child holds its own copy of the descriptor
        return subprocess.Popen([sys.executable, "-m", "inspection.train", "ppo=fast", "train.eval_episodes=0",
                                 "progress=false", f"hydra.run.dir={folder}", *obs, *job], env=env,
                                stdout=console, stderr=subprocess.STDOUT)


def training_seconds(process: subprocess.Popen, folder: Path) -> float:
    """A finished :func:`train_process`'s training seconds (its ``done:`` line); its output when it failed."""
    process.wait()
    output = (folder / "console.log").read_text()
    if process.returncode:
        raise RuntimeError(f"a benchmark job failed:\n{output[-2000:]}")
    return float(DONE.search(output).group(1))


def train_jobs(jobs: list[list[str]], folder: Path) -> tuple[float, list[float]]:
    """Run the ``inspection.train`` jobs (override lists, :func:`train_process`) at once; returns the wall time of
    them all and each one's training seconds."""
    tick = time.perf_counter()
    processes = [train_process(job, folder / str(i)) for i, job in enumerate(jobs)]
    for process in processes:
        process.wait()
    wall = time.perf_counter() - tick
    return wall, [training_seconds(process, folder / str(i)) for i, process in enumerate(processes)]


def calibration_s(steps: int) -> float:
    """Wall seconds of a **calibration**: two one-thread fast-preset jobs of ``steps`` each at once, the unit in
    which measurements taken on different days (the machine's speed drifts) are compared."""
    with tempfile.TemporaryDirectory() as tmp:
        wall, _ = train_jobs([[f"train.total_steps={steps}", f"seed={seed}"] for seed in (0, 1)], Path(tmp))
    return round(wall, 1)


def population_rates(steps: int, device: torch.device) -> dict:
    """Run steps per second of 10 runs as separate jobs two at a time, as two K = 5 populations at a time and as
    one K = 10 population on two threads (see the module docstring), on ``device``."""
    budget = [f"train.total_steps={steps}", f"device={device}"]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        pair_wall, pair_train = train_jobs([[*budget, "seed=0"], [*budget, "seed=1"]], folder / "separate")
        halves_wall, halves_train = train_jobs([[*budget, "seed=0", "train.population=5"],
                                                [*budget, "seed=5", "train.population=5"]], folder / "halves")
        one_wall, one_train = train_jobs([[*budget, "train.population=10", "num_threads=2"]], folder / "one")
    separate = {"wall": 2 * steps / pair_wall, "train": 2 * steps / max(pair_train)}
    rows = {"separate_two_at_a_time": {k: round(v) for k, v in separate.items()}}
    for name, wall, train in (("two_populations_of_5", halves_wall, max(halves_train)),
                              ("one_population_of_10_two_threads", one_wall, max(one_train))):
        rate = {"wall": 10 * steps / wall, "train": 10 * steps / train}
        rows[name] = {**{k: round(v) for k, v in rate.items()},
                      **{f"ratio_{k}": round(rate[k] / separate[k], 3) for k in rate}}
    return {"steps_per_run": steps, "steps_per_s": rows}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--minibatch", type=int, default=2048)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--population-steps", type=int, default=65536,
                        help="steps per run or member of the population row (0: skip it)")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N | auto")
    parser.add_argument("--out", default="results/train_throughput.json")
    args = parser.parse_args(argv)
    if min(args.envs, args.minibatch, args.repeats, args.threads) < 1 or args.minibatch % args.envs:
        parser.error(f"need positive --envs, --minibatch, --repeats, --threads and minibatch a multiple of envs, got "
                     f"{args.envs}, {args.minibatch}, {args.repeats}, {args.threads}")
    try:
        device = resolve_device(args.device)
    except ValueError as error:
        parser.error(str(error))
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as inspection.train does
    torch.manual_seed(0)
    PPO.minibatch_size = args.minibatch
    env = Composition("all").build(args.envs, device=device, seed=0)
    actor_net, value_net = policy_network("all", init_log_std=-2.3).to(device), value_network("all").to(device)
    actor, critic = stochastic_actor(actor_net, env.action_spec), value_operator(value_net)
    learner = make_learner(env, actor_net, value_net, actor, critic, PPO)
    optimizer = learner.optimizer
    # one batch from the real collector, with GAE, as train builds it
    frames = args.minibatch
    collector = Collector(env, actor, frames_per_batch=frames, total_frames=-1)
    iterator = iter(collector)
    next(iterator)
    lean = rollouts(env, learner.sampling, frames, 10**12)
    data = next(lean)
    with torch.no_grad():
        learner.gae(data)
    flat = data.reshape(-1)

    ours = best_time(lambda: ppo_update(flat, learner, PPO), args.repeats)
    batch = {"observation": flat["observation"], "action": flat["action"], "log_prob": flat["action_log_prob"],
             "advantage": flat["advantage"].squeeze(-1), "value_target": flat["value_target"].squeeze(-1),
             "loc": flat["loc"], "scale": flat["scale"]}
    plain = best_time(lambda: plain_step(actor_net, value_net, optimizer, batch, PPO.kl_coeff), args.repeats)

    times = collection_times(actor, learner.sampling, args.envs, frames, args.repeats, device)
    collector.shutdown()
    steps = frames * args.repeats
    lean, theirs = times["rollouts"], times["collector"]
    rows = {
        "update": {"ours_ms": round(1e3 * ours, 2), "plain_ms": round(1e3 * plain, 2), "ratio": round(ours / plain, 3)},
        "collection": {"rollouts_steps_per_s": round(steps / lean["loop"]),
                       "env_only_steps_per_s": round(steps / lean["bare"]),
                       "ratio": round(lean["bare"] / lean["loop"], 3),
                       "composed_env_steps_per_s": round(steps / lean["composed"]),
                       "ratio_composed_env": round(lean["composed"] / lean["loop"], 3),
                       "torchrl_collector_steps_per_s": round(steps / theirs["loop"]),
                       "torchrl_collector_env_only_steps_per_s": round(steps / theirs["bare"]),
                       "torchrl_collector_ratio": round(theirs["bare"] / theirs["loop"], 3),
                       "torchrl_collector_ratio_composed_env": round(theirs["composed"] / theirs["loop"], 3),
                       "steps": steps, "measured": "each loop interleaved step by step with the env replaying its "
                                                   "actions; sums over the repeats"},
    }
    if args.population_steps:
        rows["population"] = population_rates(args.population_steps, device)
    print(f"on {device}" + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else "")
          + f", {args.threads} thread(s)")
    print(f"update: ppo_update {1e3 * ours:.1f} ms, plain step {1e3 * plain:.1f} ms per minibatch of {args.minibatch}: "
          f"{ours / plain:.2f}x the plain step")
    row = rows["collection"]
    print(f"collection: rollouts {row['rollouts_steps_per_s']} env-steps/s, the env alone {row['env_only_steps_per_s']}"
          f" (interleaved): {row['ratio']:.2f} of the env-only rate (B = {args.envs}, obs all, the policy in the "
          f"loop), {row['ratio_composed_env']:.2f} of the composed env's; torchrl's Collector: "
          f"{row['torchrl_collector_ratio']:.2f} and {row['torchrl_collector_ratio_composed_env']:.2f}")
    if args.population_steps:
        for name, row in rows["population"]["steps_per_s"].items():
            ratio = f" ({row['ratio_wall']:.2f}x wall, {row['ratio_train']:.2f}x training)" if "ratio_wall" in row else ""
            print(f"population: {name}: {row['wall']} run steps/s of wall time, {row['train']} of training{ratio}")
    path = write_results(args.out, {"what": __doc__.split("\n")[0], "device": str(device), "envs": args.envs,
                                    "minibatch": args.minibatch,
                                    "threads": args.threads, "repeats": args.repeats, "rows": rows})
    print(f"wrote {path}")
    return rows


if __name__ == "__main__":
    main()
