"""Filtered deputy-states per second of the team filter (``TeamRTA``, docs/teams.md), both modes, as ratios to the
single filter (``InspectionRTA`` on the same N M deputy states, no pair rows) run in the same process.

    python benchmarks/team_filter.py [--teams 4096] [--sizes 2 3 5] [--repeats 5] [--threads 1] [--out results/team_filter.json]

States: N teams of M deputies within ~14 sqrt(M/2) m of a point 200 m from the chief, drifting toward their
centroid at up to 0.8 m/s, each commanded toward the centroid (plus noise): the pair rows bind for many teams,
some teams are infeasible (the fallbacks run). A rate is deputy-states per second, the minimum time over
``--repeats`` calls (after one warm-up call). The printed ratios are rate / rate of the single filter; the
absolute rates are printed beside them for reference only (the machine may be shared).
"""

from __future__ import annotations

import argparse
import math

import torch

from inspection.results import best_time, write_results
from inspection.rta import InspectionRTA, TeamRTA

F64 = torch.float64


def team_states(n: int, M: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """states [n, M, 6] and u_des [n, M, 3] of the module doc."""
    g = torch.Generator().manual_seed(seed)
    spread = 14.0 * math.sqrt(M / 2)
    c = torch.randn(n, 1, 3, dtype=F64, generator=g)
    c = 200.0 * c / c.norm(dim=-1, keepdim=True)
    offset = torch.randn(n, M, 3, dtype=F64, generator=g)
    offset = offset - offset.mean(1, keepdim=True)
    offset = spread * offset / offset.norm(dim=-1, keepdim=True).clamp_min(1e-9) * (0.6 + 0.4 * torch.rand(n, M, 1, dtype=F64, generator=g))
    inward = -offset / offset.norm(dim=-1, keepdim=True)
    v = 0.8 * torch.rand(n, M, 1, dtype=F64, generator=g) * inward + 0.05 * torch.randn(n, M, 3, dtype=F64, generator=g)
    u = inward + 0.5 * torch.randn(n, M, 3, dtype=F64, generator=g)
    return torch.cat([c + offset, v], -1), u


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--teams", type=int, default=4096, help="N, teams per call (default 4096)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2, 3, 5], help="team sizes M (default 2 3 5)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--out", default="results/team_filter.json", help="the results file (JSON)")
    args = parser.parse_args(argv)
    if args.teams < 1 or args.repeats < 1:
        parser.error(f"--teams and --repeats must be positive, got {args.teams}, {args.repeats}")
    torch.set_num_threads(args.threads)
    single = InspectionRTA()
    filters = {mode: TeamRTA(mode) for mode in ("decentralized", "centralized")}
    rows = []
    print(f"N = {args.teams} teams, {args.threads} thread(s); rate = deputy-states/s, ratio = rate / single filter's")
    for M in args.sizes:
        states, u_des = team_states(args.teams, M)
        flat_s, flat_u = states.reshape(-1, 6), u_des.reshape(-1, 3)
        count = args.teams * M
        base = count / best_time(lambda: single(flat_s, flat_u), args.repeats)
        row = {"M": M, "single_rate": base}
        line = f"M={M}: single {base:10.3g}/s"
        for mode, rta in filters.items():
            rate = count / best_time(lambda rta=rta: rta(states, u_des), args.repeats)
            out = rta(states, u_des)
            row[mode] = {"rate": rate, "ratio": rate / base, "infeasible_teams": int(out["infeasible"].sum()),
                         "intervened": float(out["intervened"].float().mean())}
            line += (f" | {mode} {rate:10.3g}/s = {rate / base:6.3f} x single"
                     f" ({row[mode]['infeasible_teams']} infeasible teams, {row[mode]['intervened']:.0%} intervened)")
        print(line, flush=True)
        rows.append(row)
    path = write_results(args.out, {"what": __doc__.split("\n")[0], "teams": args.teams, "threads": args.threads,
                                    "repeats": args.repeats, "rows": rows})
    print(f"wrote {path}")
    return rows


if __name__ == "__main__":
    main()
