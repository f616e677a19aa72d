"""Env-steps/s of the batched InspectionEnv against a plain per-env numpy loop of the same physics.

    python benchmarks/env_throughput.py [--steps 50] [--threads 2] [--device cpu|cuda]

For each batch size B and observation variant it times ``env.step_and_maybe_reset`` with random
thrust (partial resets included), and, in the same process, a per-env numpy loop doing the same work
(ZOH step, visibility and lighting of the 99 points, and for obs="all" a Lloyd k-means over the
eligible points). It prints env-steps/s and the ratio. Targets (2 cores): >= 2e5 env-steps/s at
B = 4096 with obs none, >= 5e4 with obs all. With ``--device cuda`` the batched env runs on the GPU (float64
physics there too) and the numpy loop on the CPU, as before: the ratio is then the GPU's gain over a per-env loop.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from inspection import chief, dynamics
from inspection.env import InspectionEnv
from inspection.results import synchronize
from inspection.trainer import resolve_device


def batched_rate(B: int, obs: str, steps: int, warmup: int = 5, device: torch.device | str = "cpu") -> float:
    env = InspectionEnv(batch_size=[B], obs=obs, seed=0, device=device)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    actions = [(torch.rand(B, 3, generator=gen) * 0.2 - 0.1).to(device) for _ in range(steps + warmup)]
    for i in range(warmup):
        td["action"] = actions[i]
        _, td = env.step_and_maybe_reset(td)
    synchronize()
    start = time.perf_counter()
    for i in range(steps):
        td["action"] = actions[i + warmup]
        _, td = env.step_and_maybe_reset(td)
    synchronize()
    return B * steps / (time.perf_counter() - start)


def numpy_loop_rate(B: int, obs: str, steps: int) -> float:
    """The same physics, one env at a time, in numpy: the baseline a per-env simulator gets."""
    Phi, Gamma = (m.numpy() for m in dynamics.zoh_matrices(10.0))
    points = chief.inspection_points().numpy()
    normals = points / 10.0
    eps = 1e-5
    threshold = -math.sqrt(2 * 10 * eps + eps**2) / (10 + eps)
    rng = np.random.default_rng(0)
    states = [np.r_[rng.uniform(-80, 80, 3), rng.uniform(-0.1, 0.1, 3)] for _ in range(B)]
    inspected = [np.zeros(99, bool) for _ in range(B)]
    centers = [None] * B
    theta = [0.0] * B
    start = time.perf_counter()
    for _ in range(steps):
        for b in range(B):
            u = np.clip(rng.uniform(-0.1, 0.1, 3), -1, 1)
            states[b] = Phi @ states[b] + Gamma @ u
            theta[b] += dynamics.MEAN_MOTION * 10.0
            p = states[b][:3]
            sun = np.array([math.cos(theta[b]), -math.sin(theta[b]), 0.0])
            lit = normals @ sun >= threshold
            inspected[b] |= (normals @ p >= 10.0) & lit
            if obs == "all":
                eligible = points[~inspected[b] & lit]
                if len(eligible):
                    k = math.ceil(len(eligible) / 10)
                    c = eligible[:: max(1, len(eligible) // k)][:k] if centers[b] is None or len(centers[b]) != k else centers[b]
                    for _ in range(50):
                        assign = ((eligible[:, None] - c[None]) ** 2).sum(-1).argmin(1)
                        new = np.array([eligible[assign == j].mean(0) if (assign == j).any() else c[j] for j in range(k)])
                        if np.allclose(new, c):
                            break
                        c = new
                    centers[b] = c
                    nearest = c[np.linalg.norm(c - p, axis=1).argmin()]
                    _ = nearest / max(np.linalg.norm(nearest), 1e-12)
    return B * steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50, help="timed steps per batch size")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--warmup", type=int, default=5,
                        help="steps before timing: 5 times the start of the episodes, where the sensor's eligible sets "
                             "change most (its cache helps least); a few hundred times the middle of them")
    parser.add_argument("--device", default="cpu", help="where the batched env runs: cpu | cuda | cuda:N | auto")
    args = parser.parse_args()
    try:
        device = resolve_device(args.device)
    except ValueError as error:
        parser.error(str(error))
    torch.set_num_threads(args.threads)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"torch {torch.__version__}, batched env on {device} ({name}), {args.threads} threads, {args.steps} steps per "
          f"measurement after {args.warmup}")
    print(f"{'obs':>4} {'B':>6} {'batched env-steps/s':>20} {'numpy loop':>12} {'ratio':>8}")
    for obs in ("none", "all"):
        baseline = numpy_loop_rate(64, obs, 20)
        for B in args.batch_sizes:
            rate = batched_rate(B, obs, args.steps if B > 1 else 4 * args.steps, args.warmup, device)
            print(f"{obs:>4} {B:>6} {rate:>20.3g} {baseline:>12.3g} {rate / baseline:>8.1f}x")


if __name__ == "__main__":
    main()
