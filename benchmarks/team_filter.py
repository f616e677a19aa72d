"""Filtered deputy-states per second of the team filter (``TeamRTA``, docs/teams.md), both modes, as ratios to the
single filter (``InspectionRTA`` on the same N M deputy states, no pair rows) run in the same process.

    python benchmarks/team_filter.py [--teams 1024] [--sizes 2 3 5] [--repeats 3] [--threads 1] [--small]
                                     [--out results/team_filter.json]

Two mixes per team size M. ``crowded`` (the module's ``team_states`` defaults): N teams of M deputies within
~14 sqrt(M/2) m of a point 200 m from the chief, drifting toward their centroid at up to 0.8 m/s, each commanded
toward the centroid (plus noise): the pair rows bind for many teams, many teams are infeasible (the fallbacks
run). ``loose``: the same within ~30 sqrt(M/2) m closing at up to 0.2 m/s, every pair >= 20 m apart (redrawn): rows
bind, no team is infeasible. A
rate is deputy-states per second, the minimum process time over ``--repeats`` rounds (after one warm-up call), each
round timing the single filter and both modes in turn.
The ratios are rate / rate of the single filter on the same states; the absolute rates are for reference only
(the machine may be shared). ``--small``: 32 teams, one repeat, written nowhere unless ``--out`` is given (a
check that the script runs).
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from inspection.results import write_results
from inspection.rta import InspectionRTA, TeamRTA
from inspection.rta.team import MAX_DEPUTIES, MODES

F64 = torch.float64


def team_states(n: int, M: int, seed: int = 0, spread: float | None = None, closing: float = 0.8):
    """states [n, M, 6] and u_des [n, M, 3] of the module doc (``spread`` m, default 14 sqrt(M/2); ``closing`` m/s)."""
    g = torch.Generator().manual_seed(seed)
    spread = 14.0 * math.sqrt(M / 2) if spread is None else spread
    c = torch.randn(n, 1, 3, dtype=F64, generator=g)
    c = 200.0 * c / c.norm(dim=-1, keepdim=True)
    offset = torch.randn(n, M, 3, dtype=F64, generator=g)
    offset = offset - offset.mean(1, keepdim=True)
    offset = spread * offset / offset.norm(dim=-1, keepdim=True).clamp_min(1e-9) * (0.6 + 0.4 * torch.rand(n, M, 1, dtype=F64, generator=g))
    inward = -offset / offset.norm(dim=-1, keepdim=True)
    v = closing * torch.rand(n, M, 1, dtype=F64, generator=g) * inward + 0.05 * torch.randn(n, M, 3, dtype=F64, generator=g)
    u = inward + 0.5 * torch.randn(n, M, 3, dtype=F64, generator=g)
    return torch.cat([c + offset, v], -1), u


MIXES = {"crowded": {}, "loose": {"spread": 30.0, "closing": 0.2, "min_gap": 20.0}}  # loose: 30 sqrt(M/2) m


def mix_states(mix: str, n: int, M: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """n teams of ``MIXES[mix]`` (module doc): the loose mix keeps the draws whose deputies are ``min_gap`` m apart."""
    options = dict(MIXES[mix])
    min_gap = options.pop("min_gap", 0.0)
    if "spread" in options:
        options["spread"] *= math.sqrt(M / 2)
    states, u_des = team_states(4 * n if min_gap else n, M, seed, **options)
    if not min_gap:
        return states, u_des
    p = states[..., :3]
    gap = (p[:, :, None] - p[:, None]).norm(dim=-1).masked_fill(torch.eye(M, dtype=torch.bool), math.inf)
    keep = (gap.flatten(1).amin(-1) >= min_gap).nonzero()[:, 0]
    if keep.numel() < n:
        raise ValueError(f"the {mix} mix kept {keep.numel()} of {4 * n} drawn teams of {M}, fewer than {n}")
    return states[keep[:n]], u_des[keep[:n]]


def best_process_times(fns, repeats: int) -> list[float]:
    """The minimum process time of each ``fn()`` over ``repeats`` rounds, s, after one warm-up call each. A round calls
    every fn once, in turn, so each is timed in the same stretches of the machine's load (CPU time of this process:
    less disturbed than wall time by other processes on a shared machine)."""
    for fn in fns:
        fn()
    best = [math.inf] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            start = time.process_time()
            fn()
            best[i] = min(best[i], time.process_time() - start)
    return best


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--teams", type=int, default=1024, help="N, teams per call (default 1024)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2, 3, 5], help="team sizes M (default 2 3 5)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--small", action="store_true", help="32 teams, 1 repeat, no results file unless --out")
    parser.add_argument("--out", default=None, help="the results file (JSON; default results/team_filter.json)")
    args = parser.parse_args(argv)
    if args.small:
        args.teams, args.repeats = 32, 1
    if args.teams < 1 or args.repeats < 1:
        parser.error(f"--teams and --repeats must be positive, got {args.teams}, {args.repeats}")
    if not all(1 <= M <= MAX_DEPUTIES for M in args.sizes):
        parser.error(f"--sizes must be team sizes from 1 to {MAX_DEPUTIES}, got {args.sizes}")
    out = args.out if args.out is not None or args.small else "results/team_filter.json"
    torch.set_num_threads(args.threads)
    single = InspectionRTA()
    filters = {mode: TeamRTA(mode) for mode in MODES}
    rows = []
    print(f"N = {args.teams} teams, {args.threads} thread(s); rate = deputy-states/s, ratio = rate / single filter's")
    for mix in MIXES:
        for M in args.sizes:
            states, u_des = mix_states(mix, args.teams, M)
            flat_s, flat_u = states.reshape(-1, 6), u_des.reshape(-1, 3)
            count = args.teams * M
            times = best_process_times([lambda: single(flat_s, flat_u)]
                                       + [lambda rta=rta: rta(states, u_des) for rta in filters.values()], args.repeats)
            base = count / times[0]
            row = {"mix": mix, "M": M, "single_rate": base}
            line = f"{mix:>7} M={M}: single {base:10.3g}/s"
            for (mode, rta), seconds in zip(filters.items(), times[1:]):
                rate = count / seconds
                result = rta(states, u_des)
                row[mode] = {"rate": rate, "ratio": rate / base, "infeasible_teams": int(result["infeasible"].sum()),
                             "intervened": float(result["intervened"].float().mean())}
                line += (f" | {mode} {rate:10.3g}/s = {rate / base:6.3f} x single"
                         f" ({row[mode]['infeasible_teams']} infeasible teams, {row[mode]['intervened']:.0%} intervened)")
            print(line, flush=True)
            rows.append(row)
    if out is not None:
        path = write_results(out, {"what": __doc__.split("\n")[0], "teams": args.teams, "threads": args.threads,
                                   "repeats": args.repeats, "mixes": MIXES, "rows": rows})
        print(f"wrote {path}")
    return rows


if __name__ == "__main__":
    main()
