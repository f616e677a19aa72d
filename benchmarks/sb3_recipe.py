"""Stable-Baselines3's PPO on the gymnasium adapter (obs="all"): a recipe that learns to inspect on 2 CPU cores.

    python benchmarks/sb3_recipe.py [--steps 100000] [--seed 0] [--out results/sb3_recipe.json]

Two settings decide it. SB3's PPO starts with an action std of 1 N: every step then costs about 1.7 m/s
of ΔV, and the agent learns within a few updates to end the episode by flying out of bounds
(docs/training.md, conf/ppo/fast.yaml); the recipe starts at 0.1 N (``log_std_init=-2.3``). And with the
paper's reward even 0.1 N of noise makes leaving pay once the first ~60 points are seen (in a first
try, 1.3e5 steps of it: training episodes of about 100 steps ending out of bounds, 60-63 points); the
recipe trains on the act3 reward instead (docs/observations_and_reward.md: +1 on success, -1 on a crash,
a ΔV penalty that starts 100× smaller and grows once episodes inspect 90 % of the points), as the
reference trains, and evaluates in the paper's env. The rest is the project's fast preset where SB3 has
the same knob: the paper's networks (2 × 256 tanh, separate policy and value), γ, GAE λ, clip and
gradient-norm clipping; batches are smaller (8 envs × 256 steps) so that a budget that fits a 2-core
machine still makes tens of updates.

The script trains on ``make_vec_env`` (one process, ``torch.set_num_threads(1)``), then runs 20
deterministic episodes of the trained policy and, for comparison, of the same policy before training and
of uniform random thrust, from the same 20 seeded starts in the paper's env, and writes the numbers (over
the episodes, of :func:`inspection.rollout.episode_metrics`, read from ``info["episode_metrics"]``) with
the git commit, date, machine and command line to ``--out``. docs/gymnasium.md shows the recipe.
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

import inspection  # noqa: F401  (registers the env)
from inspection.results import write_results

ENV_ID = "inspection/Inspection-v0"
# render_mode=None: make_vec_env would pass "rgb_array", which the env refuses (it draws nothing).
# Training on the act3 reward, evaluation in the paper's env (module docstring).
EVAL_ENV_KWARGS = {"obs": "all", "render_mode": None}
ENV_KWARGS = {**EVAL_ENV_KWARGS, "reward": "act3"}
N_ENVS = 8
PPO_KWARGS = {
    "n_steps": 256,              # per env: batches of 8 × 256 = 2048 steps
    "batch_size": 512,           # 4 minibatches
    "n_epochs": 10,
    "learning_rate": 3e-4,
    "gamma": 0.99,
    "gae_lambda": 0.928544,
    "clip_range": 0.3,
    "ent_coef": 0.0,
    "max_grad_norm": 0.5,
}
POLICY_KWARGS = {
    "log_std_init": -2.3,        # std 0.1 N at the start (SB3's default 0.0 is 1 N)
    "net_arch": {"pi": [256, 256], "vf": [256, 256]},
    "activation_fn": torch.nn.Tanh,
}
# episode metrics read at the end of each training episode (SB3's Monitor copies them into ep_info_buffer)
MONITOR_KEYWORDS = ("num_inspected", "is_success")
EVAL_EPISODES = 20
EVAL_SEED = 10_000  # the evaluation starts: reset(seed=EVAL_SEED + i), apart from the training seeds


def make_model(seed: int, n_envs: int = N_ENVS, **overrides) -> PPO:
    """SB3's PPO with the recipe on ``n_envs`` copies of the env; ``overrides`` replace entries of ``PPO_KWARGS``."""
    env = make_vec_env(ENV_ID, n_envs=n_envs, seed=seed, env_kwargs=ENV_KWARGS,
                       monitor_kwargs={"info_keywords": MONITOR_KEYWORDS})
    return PPO("MlpPolicy", env, seed=seed, policy_kwargs=POLICY_KWARGS, device="cpu", verbose=0,
               **{**PPO_KWARGS, **overrides})


def evaluate(act, episodes: int = EVAL_EPISODES) -> dict:
    """``episodes`` episodes of ``act(observation [11] float32) -> thrust [3] N`` from the seeded evaluation starts:
    per-episode ``info["episode_metrics"]`` (num_inspected, delta_v m/s, success, reward, crash, out_of_bounds,
    length steps), their means and standard deviations."""
    env = gymnasium.make(ENV_ID, **EVAL_ENV_KWARGS)
    per_episode = []
    for i in range(episodes):
        observation, _ = env.reset(seed=EVAL_SEED + i)
        done = False
        while not done:
            observation, _, terminated, truncated, info = env.step(act(observation))
            done = terminated or truncated
        per_episode.append(info["episode_metrics"])
    keys = ("num_inspected", "delta_v", "success", "reward", "crash", "out_of_bounds", "length")
    values = {k: np.array([m[k] for m in per_episode]) for k in keys}
    return {"mean": {k: float(v.mean()) for k, v in values.items()},
            "std": {k: float(v.std()) for k, v in values.items()},
            "episodes": {k: v.tolist() for k, v in values.items()}}


class Progress(BaseCallback):
    """One log line per ``every`` env steps (a long job must speak without a terminal) and the training curve:
    [env steps, mean num_inspected, success rate, mean length] of the last 100 training episodes."""

    def __init__(self, every: int):
        super().__init__()
        self.every, self.next, self.curve, self.start = every, every, [], time.perf_counter()

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        if self.num_timesteps < self.next or not self.model.ep_info_buffer:
            return
        self.next += self.every
        buffer = self.model.ep_info_buffer
        row = [self.num_timesteps, float(np.mean([e["num_inspected"] for e in buffer])),
               float(np.mean([e["is_success"] for e in buffer])), float(np.mean([e["l"] for e in buffer]))]
        self.curve.append(row)
        print(f"{row[0]:>8} steps  {time.perf_counter() - self.start:6.0f} s  num_inspected {row[1]:5.1f}  "
              f"success {row[2]:.2f}  length {row[3]:6.1f}", flush=True)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=100_000, help="env steps of training (default 100000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the networks, the training starts and the noise")
    parser.add_argument("--out", default="results/sb3_recipe.json", help="the results file (JSON)")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps must be a positive integer, got {args.steps}")
    torch.set_num_threads(1)
    started = time.perf_counter()

    model = make_model(args.seed)
    untrained = evaluate(lambda o: model.predict(o, deterministic=True)[0])
    rng = np.random.default_rng(args.seed)
    random = evaluate(lambda o: rng.uniform(-1.0, 1.0, 3).astype(np.float32))
    print(f"before training: num_inspected {untrained['mean']['num_inspected']:.1f}, "
          f"random thrust: {random['mean']['num_inspected']:.1f}", flush=True)

    progress = Progress(every=max(args.steps // 20, 1))
    train_start = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=progress)
    train_seconds = time.perf_counter() - train_start
    trained = evaluate(lambda o: model.predict(o, deterministic=True)[0])
    print(f"after {model.num_timesteps} steps ({train_seconds:.0f} s): num_inspected {trained['mean']['num_inspected']:.1f}, "
          f"success {trained['mean']['success']:.2f}", flush=True)

    result = {
        "what": "Stable-Baselines3 PPO on gymnasium.make('inspection/Inspection-v0', obs='all'): "
                f"{EVAL_EPISODES} deterministic episodes from seeded starts (reset(seed={EVAL_SEED} + i)) after training, "
                "before training (the same initialization), and of uniform random thrust",
        "stable_baselines3": __import__("stable_baselines3").__version__,
        "recipe": {"env_id": ENV_ID, "env_kwargs": ENV_KWARGS, "n_envs": N_ENVS, "ppo": PPO_KWARGS,
                   "policy_kwargs": {**POLICY_KWARGS, "activation_fn": POLICY_KWARGS["activation_fn"].__name__},
                   "seed": args.seed},
        "env_steps": int(model.num_timesteps),
        "train_seconds": round(train_seconds, 1),
        "total_seconds": round(time.perf_counter() - started, 1),
        "trained": trained,
        "untrained": untrained,
        "random_thrust": random,
        "training_curve": {"columns": ["env_steps", "num_inspected", "success", "length"], "rows": progress.curve},
    }
    write_results(args.out, result)
    print(f"wrote {args.out} ({result['total_seconds']:.0f} s in all)")
    return result


if __name__ == "__main__":
    main()
