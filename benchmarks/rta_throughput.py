"""Filtered controls per second of the RTA filter at N in {1, 64, 1024, 4096}, as ratios to a baseline run in
the same process.

    python benchmarks/rta_throughput.py [--threads 2] [--no-compile] [--no-qpth] [--repeats 7]

Rows:
- ``loop`` (baseline): the exact solver called once per state in a Python loop, the way the reference
  filters (one state at a time).
- ``exact``: ``InspectionRTA()`` batched, eager (the default).
- ``exact+compile``: the enumeration wrapped by ``torch.compile`` (dynamic shapes); compile time excluded.
- ``qpth``: ``InspectionRTA(solver="qpth")`` when qpth is installed; plus its disagreement rate with exact.

Three state distributions: ``start`` (the paper's start states, u_des uniform in the box: most states need
no enumeration, the clip is already optimal), ``boundary`` (states within a few metres of the collision
radius, closing, u_des toward the chief: every state goes through the enumeration) and ``adversarial``
(10-13 m out, closing at up to 0.55 m/s, desired thrusts toward the chief of magnitude 1 to 1e12 N: about a
quarter of the QPs are infeasible and go through the least-violation fallback). Timings are the minimum
over ``--repeats`` runs (the machine is shared). For the adversarial group the rate is also given against
the reference filter (jax + quadprog, one state at a time), measured at 3.1e3 filtered/s on this kind of
machine beside our filter; that number is a constant here, the in-process baseline is ``loop``.

``--million``: N = 10^6 adversarial states in one call: wall time and the growth of the peak resident memory.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from inspection.rta import InspectionRTA

F64 = torch.float64


def states(kind: str, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, dtype=F64, generator=g)  # noqa: E731
    d = torch.randn(n, 3, dtype=F64, generator=g)
    d = d / d.norm(dim=-1, keepdim=True)
    if kind == "start":
        p = d * (50 + 50 * rand(n, 1))
        dv = torch.randn(n, 3, dtype=F64, generator=g)
        v = dv / dv.norm(dim=-1, keepdim=True) * 0.3 * rand(n, 1)
        u = 2 * rand(n, 3) - 1
    elif kind == "boundary":
        p = d * (10.5 + 3 * rand(n, 1))
        v = -d * 0.1 * rand(n, 1) + 0.02 * torch.randn(n, 3, dtype=F64, generator=g)
        u = -d + 0.2 * torch.randn(n, 3, dtype=F64, generator=g)
    elif kind == "adversarial":
        p = d * (10 + 3 * rand(n, 1))
        v = -d * 0.55 * rand(n, 1) + 0.05 * torch.randn(n, 3, dtype=F64, generator=g)
        u = 10 ** (12 * rand(n, 1)) * (-d + 0.3 * torch.randn(n, 3, dtype=F64, generator=g))
    else:
        raise ValueError(f"kind must be one of {list(KINDS)}, got {kind!r}")
    return torch.cat([p, v], -1), u


KINDS = ("start", "boundary", "adversarial")
REFERENCE_RATE = 3.1e3  # filtered/s of the reference filter (jax + quadprog), measured beside ours


def million(repeats: int) -> None:
    """N = 10^6 adversarial states in one call: seconds and peak-memory growth (ru_maxrss, MB)."""
    import resource

    s, u = states("adversarial", 1_000_000, seed=2)
    rta = InspectionRTA()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    best = timeit(lambda: rta(s, u), max(1, repeats // 3))
    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - before
    out = rta(s, u)
    print(
        f"\n[million] N = 10^6 adversarial: {best:.2f} s ({1e6 / best:.0f} filtered/s), peak memory +{grown:.0f} MB, "
        f"{100 * out['infeasible'].float().mean():.1f} % infeasible"
    )


def timeit(fn, repeats: int) -> float:
    fn()
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--no-qpth", action="store_true")
    ap.add_argument("--million", action="store_true", help="also N = 10^6 adversarial states (time, memory)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sizes = (1, 64, 1024, 4096)

    exact = InspectionRTA()
    compiled = None
    if not args.no_compile:
        try:
            compiled = InspectionRTA(compile_solver=True)
            t0 = time.perf_counter()
            for n in sizes:
                compiled(*states("boundary", n))
            print(f"torch.compile warm-up (all sizes): {time.perf_counter() - t0:.1f} s")
        except Exception as err:  # compile needs a working C++ toolchain; report and go on
            print(f"torch.compile unavailable: {type(err).__name__}: {err}")
            compiled = None
    qpth_rta = None
    if not args.no_qpth:
        try:
            import qpth  # noqa: F401

            qpth_rta = InspectionRTA(solver="qpth")
        except ImportError:
            print("qpth not installed: pip install --no-deps qpth==0.0.18 && pip install cvxpy")

    print(f"threads={args.threads}; filtered controls/s (min over {args.repeats} runs)")
    for kind in KINDS:
        print(f"\n[{kind}] {'N':>5} {'loop':>10} {'exact':>10} {'ratio':>7} {'compile':>10} {'ratio':>7} {'qpth':>10} {'ratio':>7}")
        for n in sizes:
            s, u = states(kind, n)
            m = min(n, 64)
            t_loop = timeit(lambda: [exact(s[i : i + 1], u[i : i + 1]) for i in range(m)], max(1, args.repeats // 3))
            loop = m / t_loop
            row = f"[{kind}] {n:>5} {loop:>10.0f}"
            rate = n / timeit(lambda: exact(s, u), args.repeats)
            row += f" {rate:>10.0f} {rate / loop:>7.1f}"
            if compiled is not None:
                rate = n / timeit(lambda: compiled(s, u), args.repeats)
                row += f" {rate:>10.0f} {rate / loop:>7.1f}"
            else:
                row += f" {'-':>10} {'-':>7}"
            if qpth_rta is not None:
                rate = n / timeit(lambda: qpth_rta(s, u), max(1, args.repeats // 2))
                row += f" {rate:>10.0f} {rate / loop:>7.1f}"
            print(row)
        if kind == "adversarial":
            s, u = states(kind, 4096)
            rate = 4096 / timeit(lambda: exact(s, u), args.repeats)
            share = exact(s, u)["infeasible"].float().mean()
            print(f"[{kind}] N = 4096: {rate:.0f} filtered/s = {rate / REFERENCE_RATE:.1f}x the reference filter's "
                  f"{REFERENCE_RATE:.0f}/s; {100 * share:.1f} % infeasible")

    if args.million:
        million(args.repeats)

    if qpth_rta is not None:
        # qpth's failure rate on the same problems: answers off the exact optimum, or flagged infeasible
        for kind in ("start", "boundary"):
            s, u = states(kind, 4096, seed=1)
            a, b = exact(s, u), qpth_rta(s, u)
            both = ~a["infeasible"]
            err = (a["action"] - b["action"]).norm(dim=-1)[both]
            wrong = (err > 1e-4) | b["infeasible"][both]
            print(
                f"qpth vs exact [{kind}], {int(both.sum())} feasible problems: {100 * wrong.float().mean():.2f} % off "
                f"by > 1e-4 or not converged (max error {err.max():.2g})"
            )


if __name__ == "__main__":
    main()
