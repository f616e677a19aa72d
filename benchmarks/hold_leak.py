"""What one deputy's filter leaks at the agent's 10 s step, filtered once a step, by discrete-time rows, or inside the
hold (docs/filter.md, "Filtering inside the hold").

    python benchmarks/hold_leak.py [--episodes 200] [--steps 100] [--out results/hold_leak.json]

Adversaries held for each 10 s step: the LQR of experiment 2, thrust toward the chief (1 N and 1e6 N), away from it
(toward the 1000 m bound), along the velocity, uniform random, random corners of the box. Starts from the paper env's
reset. Per adversary and filter: the step-end states breaking a limit of ``rollout.constraint_violated`` (‖p‖ < 10 m,
‖p‖ > 1000 m, ‖v‖ > ν0 + ν1‖p‖, |v_i| > 1 m/s), the worst excess of each, and the infeasible filter calls.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inspection import dynamics  # noqa: E402
from inspection.controllers import lqr_control, random_control, toward_chief_control  # noqa: E402
from inspection.factory import make_env  # noqa: E402
from inspection.results import write_results  # noqa: E402
from inspection.rollout import COLLISION_RADIUS, MAX_DISTANCE, NU0, NU1, V_MAX  # noqa: E402
from inspection.rta import InspectionRTA  # noqa: E402
from inspection.rta.hold import FILTER_DT, filtered_hold, hold_params  # noqa: E402

F64 = torch.float64
unit = torch.nn.functional.normalize
ADVERSARIES = {
    "lqr": lambda s, g: lqr_control(s),
    "toward_chief": lambda s, g: toward_chief_control(s),
    "toward_chief_1e6": lambda s, g: -1e6 * unit(s[:, :3], dim=-1),
    "away": lambda s, g: unit(s[:, :3], dim=-1),
    "along_velocity": lambda s, g: unit(s[:, 3:], dim=-1),
    "random": lambda s, g: random_control(s, generator=g),
    "corners": lambda s, g: torch.sign(torch.randn(s.shape[0], 3, dtype=F64, generator=g)),
}
LIMITS = ("chief_collision", "keep_in", "speed_distance", "axis_speed")


def excess(s: torch.Tensor) -> torch.Tensor:
    """[N, 4]: by how much each limit is broken (m, m, m/s, m/s; ≤ 0 where it holds)."""
    d, v = s[:, :3].norm(dim=-1), s[:, 3:]
    return torch.stack([COLLISION_RADIUS - d, d - MAX_DISTANCE, v.norm(dim=-1) - NU0 - NU1 * d,
                        v.abs().amax(-1) - V_MAX], -1)


def fly(adversary: str, filtering: str, start: torch.Tensor, steps: int, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    rta = {"once_a_step": InspectionRTA(), "discrete_dt_10": InspectionRTA(discrete_dt=10.0),
           "hold_0.5s": InspectionRTA(hold_params(FILTER_DT))}[filtering]
    s, bad, worst, infeasible = start.clone(), 0, torch.full((4,), -torch.inf, dtype=F64), 0
    for _ in range(steps):
        u_des = ADVERSARIES[adversary](s, g)
        if filtering == "hold_0.5s":
            hold = filtered_hold(rta, s, u_des, None, 10.0, FILTER_DT)
            s, flags = hold["state"], hold["infeasible"]
        else:
            out = rta(s, u_des)
            s, flags = dynamics.step(s, out["action"], 10.0), out["infeasible"]
        e = excess(s)
        bad, worst, infeasible = bad + int((e > 0).any(-1).sum()), torch.maximum(worst, e.amax(0)), infeasible + int(flags.sum())
    return {"violating_states": bad, "worst_excess": dict(zip(LIMITS, worst.tolist())), "infeasible_calls": infeasible}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=100, help="10 s steps per episode")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/hold_leak.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    td = make_env("none", args.episodes, seed=args.seed).reset()
    start = torch.cat([td["position"], td["velocity"]], -1).to(F64)
    table, t0 = {}, time.perf_counter()
    for adversary in ADVERSARIES:
        for filtering in ("once_a_step", "discrete_dt_10", "hold_0.5s"):
            row = fly(adversary, filtering, start, args.steps, args.seed + 1)
            table.setdefault(adversary, {})[filtering] = row
            print(f"{adversary:17s} {filtering:15s} {row['violating_states']:6d} violating of "
                  f"{args.episodes * args.steps}; worst " + ", ".join(f"{k} {v:.3g}" for k, v in row["worst_excess"].items())
                  + f"; infeasible {row['infeasible_calls']}  ({time.perf_counter() - t0:.0f} s)", flush=True)
    path = write_results(args.out, {"command": "python benchmarks/hold_leak.py " + " ".join(sys.argv[1:]),
                                    "episodes": args.episodes, "steps": args.steps, "step_s": 10.0,
                                    "filter_dt_s": FILTER_DT, "limits": list(LIMITS), "table": table})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
