"""Closed-loop safety of the team filter (``TeamRTA``, docs/teams.md) against an adversarial controller.

    python benchmarks/team_filter_closed_loop.py [--episodes 200] [--duration 2000] [--teams 2 3 4 5]
                                                 [--dt 0.2 1] [--push both|teammate] [--discrete] [--samples 10]
                                                 [--estimate-error M M_PER_S [--robust]]
                                                 [--small] [--out results/team_filter_closed_loop.json]

Each deputy is pushed toward its nearest teammate and toward the chief, u_i = -m (p_i - p_j)/|p_i - p_j| -
m p_i/|p_i| (j the nearest teammate; ``--push teammate`` drops the chief's term), for m in {1, 1e3, 1e12} N
(the filter clips to the box first), at each
control period ``--dt`` with exact zero-order-hold propagation (``inspection.dynamics.step``), in ``--samples``
equal parts of the hold (the same held thrust), so that the minima see the path between control instants. Starts: positions 50-100 m
from the chief in uniform directions, teams redrawn until every pair is >= 20 m apart, speeds U[0, 0.3] m/s,
every barrier (the six with their bias, the pair barriers) >= 0 at the start. The episodes are split evenly
between the three magnitudes. For every M and both modes the script prints and writes the minima over all
samples of the pair distances and of the distances to the chief, how far those fall inside the 10 m spheres
(the leaks), and the count of infeasible team-steps, per M and dt, with the commit, date, machine and command
(``--out``). ``--small``: 6 teams of 20 s, written nowhere unless ``--out`` is given (a check that it runs). With ``--estimate-error`` the filter reads a lying
estimate (``lying_estimate``: every deputy looks farther from its nearest teammate and from the chief, and
moving away, by the given position and velocity error); ``--robust`` gives the filter margins of that size
(``TeamRTA``'s robust margin, docs/teams.md); the minima stay the true states'.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from inspection.dynamics import step
from inspection.rta import barrier_values
from inspection.rta.cbf import COLLISION_RADIUS
from inspection.rta.team import MAX_DEPUTIES, MODES, TeamRTA, pair_barrier
from inspection.results import write_results

F64 = torch.float64
MAGNITUDES = (1.0, 1e3, 1e12)
BIAS = torch.tensor([0.0, -1e-3, -1e-3, -1e-3, -1e-3, -1e-3], dtype=F64)


def start_states(teams: int, num_deputies: int, seed: int = 0) -> torch.Tensor:
    """[teams, M, 6]: the starts of the module doc."""
    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, dtype=F64, generator=g)  # noqa: E731

    def direction(*shape):
        d = torch.randn(*shape, 3, dtype=F64, generator=g)
        return d / d.norm(dim=-1, keepdim=True)

    out = torch.empty(0, num_deputies, 6, dtype=F64)
    while out.shape[0] < teams:
        m = 4 * teams
        p = (50 + 50 * rand(m, num_deputies, 1)) * direction(m, num_deputies)
        v = 0.3 * rand(m, num_deputies, 1) * direction(m, num_deputies)
        s = torch.cat([p, v], -1)
        gap = (p[:, :, None] - p[:, None]).norm(dim=-1).masked_fill(torch.eye(num_deputies, dtype=torch.bool), math.inf)
        ok = (gap >= 20).flatten(1).all(-1)
        ok &= ((barrier_values(s.reshape(-1, 6)) + BIAS) >= 0).all(-1).reshape(m, num_deputies).all(-1)
        ok &= (pair_barrier(s)[0] >= 0).flatten(1).all(-1)
        out = torch.cat([out, s[ok]])
    return out[:teams]


def adversary(states: torch.Tensor, magnitude: torch.Tensor, chief: bool = True) -> torch.Tensor:
    """u_des [N, M, 3]: -m (p_i - p_j)/|p_i - p_j| toward the nearest teammate j, and (``chief``) -m p_i/|p_i|
    toward the chief."""
    p = states[..., :3]
    M = p.shape[1]
    rel = p[:, :, None] - p[:, None]  # [N, M, M, 3]: p_i - p_j
    gap = rel.norm(dim=-1).masked_fill(torch.eye(M, dtype=torch.bool), math.inf)
    push = -p / p.norm(dim=-1, keepdim=True) if chief else torch.zeros_like(p)
    if M > 1:
        nearest = gap.argmin(-1)  # [N, M]
        r = torch.gather(rel, 2, nearest[..., None, None].expand(-1, -1, 1, 3))[:, :, 0]
        push = push - r / r.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return magnitude[:, None, None] * push


def lying_estimate(states: torch.Tensor, error: tuple[float, float]) -> torch.Tensor:
    """The estimate [N, M, 6] a filter reads when each deputy's position is off by ``error[0]`` m and its velocity
    by ``error[1]`` m/s, both along the unit vector away from its nearest teammate and from the chief (their
    normalized sum): the team looks farther apart and farther out, and moving apart, than it is."""
    p = states[..., :3]
    away = -adversary(states, torch.ones(states.shape[0], dtype=F64))  # away from the chief + from the teammate
    away = away / away.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.cat([p + error[0] * away, states[..., 3:] + error[1] * away], -1)


def simulate(num_deputies: int, mode: str, teams: int, steps: int, dt: float = 0.2, seed: int = 0,
             rta: TeamRTA | None = None, discrete: bool = False, error: tuple[float, float] | None = None,
             robust: bool = False, chief: bool = True, samples: int = 1) -> dict:
    """Fly ``teams`` teams for ``steps`` steps (magnitudes split evenly) with the filter in ``mode`` (None: none);
    returns the minima of the pair and chief distances over all samples and the infeasible team-steps.
    ``discrete``: the filter's discrete-time rows over one hold of dt (``TeamRTA(discrete_dt=dt)``).
    ``error``: the filter reads ``lying_estimate(states, error)`` instead of the states; ``robust``: with margins
    equal to that error (the robust margin, ``TeamRTA(..., margins)``); ``chief``: the adversary also pushes toward
    the chief. The minima are the true states', at ``samples`` equal parts of each hold."""
    states = start_states(teams, num_deputies, seed)
    magnitude = torch.tensor(MAGNITUDES, dtype=F64).repeat(math.ceil(teams / len(MAGNITUDES)))[:teams]
    filt = None if mode == "none" else (rta or TeamRTA(mode, discrete_dt=dt if discrete else None))
    pair_min = chief_min = math.inf
    infeasible = 0
    eye = torch.eye(num_deputies, dtype=torch.bool)
    for _ in range(steps):
        u = adversary(states, magnitude, chief)
        if filt is None:
            u = u.clamp(-1.0, 1.0)
        else:
            read = states if error is None else lying_estimate(states, error)
            margins = torch.tensor(error, dtype=F64).expand(*states.shape[:2], 2) if robust else None
            out = filt(read, u, margins)
            u = out["action"]
            infeasible += int(out["infeasible"].sum())
        for _ in range(samples):  # the held thrust over equal parts of the hold: the path between control instants
            states = step(states, u, dt / samples)
            p = states[..., :3]
            chief_min = min(chief_min, p.norm(dim=-1).min().item())
            if num_deputies > 1:
                pair_min = min(pair_min, (p[:, :, None] - p[:, None]).norm(dim=-1).masked_fill(eye, math.inf).min().item())
    return {"min_pair_distance": pair_min, "min_chief_distance": chief_min, "infeasible_team_steps": infeasible}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=200, help="teams per M and mode (default 200)")
    parser.add_argument("--duration", type=float, default=2000.0, help="episode length in s (default 2000)")
    parser.add_argument("--dt", type=float, nargs="+", default=[0.2, 1.0], help="control periods in s (default 0.2 1)")
    parser.add_argument("--teams", type=int, nargs="+", default=[2, 3, 4, 5], help="team sizes M (default 2 3 4 5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--push", choices=["both", "teammate"], default="both",
                        help="the adversary pushes toward the nearest teammate and the chief (both, default) or "
                             "toward the teammate only")
    parser.add_argument("--discrete", action="store_true",
                        help="the filter's discrete-time rows over one hold of --dt (for the 10 s training step)")
    parser.add_argument("--estimate-error", type=float, nargs=2, default=None, metavar=("M", "M_PER_S"),
                        help="the filter reads a lying estimate, each deputy off by this much in position and "
                             "velocity, away from its nearest teammate and the chief (lying_estimate)")
    parser.add_argument("--robust", action="store_true",
                        help="with --estimate-error: the filter's robust margins equal to that error")
    parser.add_argument("--samples", type=int, default=10, help="samples of the true state per hold (default 10)")
    parser.add_argument("--small", action="store_true", help="6 teams of 20 s, no results file unless --out")
    parser.add_argument("--out", default=None, help="the results file (JSON; default results/team_filter_closed_loop.json)")
    args = parser.parse_args(argv)
    if args.small:
        args.episodes, args.duration = 6, 20.0
    out = args.out if args.out is not None or args.small else "results/team_filter_closed_loop.json"
    if args.episodes < 1 or not args.duration > 0 or not all(dt > 0 for dt in args.dt) or args.samples < 1:
        parser.error(f"need --episodes >= 1, --duration > 0, every --dt > 0 and --samples >= 1, got {args.episodes}, "
                     f"{args.duration}, {args.dt}, {args.samples}")
    if not all(1 <= M <= MAX_DEPUTIES for M in args.teams):
        parser.error(f"--teams must be team sizes from 1 to {MAX_DEPUTIES}, got {args.teams}")
    error = None if args.estimate_error is None else tuple(args.estimate_error)
    if error is not None and not all(math.isfinite(e) and e >= 0 for e in error):
        parser.error(f"--estimate-error takes two finite numbers >= 0 (m, m/s), got {args.estimate_error}")
    if args.robust and error is None:
        parser.error("--robust sets the margins to the estimate's error: give --estimate-error M M_PER_S")
    torch.set_num_threads(1)
    rows = []
    for dt in args.dt:
        steps = max(1, round(args.duration / dt))
        for M in args.teams:
            for mode in MODES:
                started = time.perf_counter()
                res = simulate(M, mode, args.episodes, steps, dt, args.seed, discrete=args.discrete, error=error,
                               robust=args.robust, chief=args.push == "both", samples=args.samples)
                leaks = {"pair_leak": max(0.0, COLLISION_RADIUS - res["min_pair_distance"]),
                         "chief_leak": max(0.0, COLLISION_RADIUS - res["min_chief_distance"])}
                res = {"M": M, "dt": dt, "mode": mode, **res, **leaks, "seconds": round(time.perf_counter() - started, 1)}
                rows.append(res)
                print(f"dt={dt:g} s M={M} {mode:>13}: min pair distance {res['min_pair_distance']:.6f} m (leak "
                      f"{res['pair_leak']:.2e} m), min chief distance {res['min_chief_distance']:.6f} m (leak "
                      f"{res['chief_leak']:.2e} m), infeasible team-steps {res['infeasible_team_steps']} "
                      f"({res['seconds']:.0f} s)", flush=True)
    result = {
        "what": "TeamRTA closed loop: each deputy pushed toward its nearest teammate"
                + (" and the chief" if args.push == "both" else " only") + " with magnitude "
                f"{list(MAGNITUDES)} N (split over the teams), dt = {args.dt} s, {args.episodes} teams of "
                f"{args.duration:g} s per M and mode, "
                + ("discrete-time rows over one hold" if args.discrete else "continuous-time rows")
                + ("" if error is None else f"; the filter reads an estimate off by {error[0]} m and {error[1]} m/s "
                   "(lying_estimate)" + (", with robust margins of that size" if args.robust else ", no margin"))
                + f"; minima over all samples (true states, {args.samples} per hold), leaks into the 10 m spheres",
        "results": rows,
    }
    if out is not None:
        write_results(out, result)
        print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
