"""The cost of float32 denormals in a PPO-sized backward pass, and what ``torch.set_flush_denormal`` saves.

    python benchmarks/train_denormals.py [--repeats 30]

Late in a long paper-preset run saturated tanh units leave gradients below 1e-38 (denormals), and the
backward pass of the 2x256 actor and critic went from 13 to 148 ms per call (cProfile, 14 resumed
iterations; the same losses bit for bit with the flush on). ``inspection.train`` flushes them. This
script builds the same shapes (1500 samples, 2x256 tanh MLP), scales a backward pass into the denormal
range, and times it with the flush off and on in the same process; it prints the ratio (target: >= 3x).
"""

from __future__ import annotations

import argparse
import time

import torch

from inspection.networks import policy_network


def backward_ms(flush: bool, repeats: int) -> float:
    torch.set_flush_denormal(flush)
    torch.manual_seed(0)
    net = policy_network("none")
    x = torch.randn(1500, 6)
    times = []
    for _ in range(repeats):
        net.zero_grad()
        out = net(x)
        # a loss whose gradients land in the denormal range (below 1.2e-38), as saturated units' do
        loss = (out * 1e-39).sum()
        start = time.perf_counter()
        loss.backward()
        times.append(time.perf_counter() - start)
    times.sort()
    return 1e3 * times[len(times) // 2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if not torch.set_flush_denormal(True):
        print("this CPU cannot flush denormals (no SSE3): nothing to measure")
        return
    slow, fast = backward_ms(False, args.repeats), backward_ms(True, args.repeats)
    print(f"backward of a 2x256 MLP on 1500 samples, denormal gradients: {slow:.1f} ms unflushed, "
          f"{fast:.1f} ms flushed: {slow / fast:.1f}x (target >= 3x)")


if __name__ == "__main__":
    main()
