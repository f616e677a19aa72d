"""The 6-DOF task's env and filter against the translational task's, per deputy-state, in one process.

    python benchmarks/sixdof_throughput.py [--batch 4096] [--steps 20] [--repeats 5] [--out results/sixdof_throughput.json]

Rows (issue 34's goals in brackets):
- ``env``: ``InspectionEnv(task="sixdof")`` deputy-steps/s (``step_and_maybe_reset``, random thrust and torque, the
  camera's sensing and the k-means of obs all) against ``InspectionEnv()`` with obs all (random thrust) [>= 0.25];
- ``env_filtered``: the same two envs with ``rta=on`` (the 6-DOF filter at its 0.5 s sub-steps: 20 filter calls per
  step, against the translational filter's one);
- ``filter``: ``SixDofRTA`` states/s (thrust and torque QPs) against ``InspectionRTA`` on the same translational states
  and thrusts, at the env's starts with commands uniform in the boxes [>= 0.3].
Each row alternates the two sides ``--repeats`` times and keeps each side's fastest.
"""

from __future__ import annotations

import argparse
import time

import torch

from inspection.attitude import TORQUE_MAX
from inspection.factory import make_env
from inspection.results import best_time, write_results
from inspection.rta.filter import InspectionRTA
from inspection.rta.sixdof import SixDofRTA

FILTER = {"_target_": "inspection.rta.transform.SafetyFilter", "enabled": True}


def env_rate(task: str, batch: int, steps: int, filtered: bool) -> float:
    """Deputy-steps/s of ``steps`` steps of ``task``'s env at ``batch`` (obs all), after 2 warm-up steps."""
    env = make_env("sixdof_all" if task == "sixdof" else "all", batch, env={"task": task},
                   transforms=[FILTER] if filtered else [], seed=0)
    size = 6 if task == "sixdof" else 3
    box = torch.tensor([1.0] * 3 + [TORQUE_MAX] * 3)[:size]
    gen = torch.Generator().manual_seed(0)
    actions = [((2 * torch.rand(batch, size, generator=gen) - 1) * 0.1 * box) for _ in range(steps + 2)]
    td = env.reset()
    for i in range(2):
        td["action"] = actions[i]
        _, td = env.step_and_maybe_reset(td)
    start = time.perf_counter()
    for i in range(steps):
        td["action"] = actions[i + 2]
        _, td = env.step_and_maybe_reset(td)
    return batch * steps / (time.perf_counter() - start)


def filter_rates(batch: int, repeats: int) -> tuple[float, float]:
    """(SixDofRTA, InspectionRTA) states/s at the 6-DOF env's starts, commands uniform in the boxes."""
    env = make_env("sixdof_all", batch, env={"task": "sixdof"}, seed=1)
    td = env.reset()
    state = torch.cat([td[k].to(torch.float64) for k in ("position", "velocity", "quaternion", "angular_velocity")], -1)
    gen = torch.Generator().manual_seed(1)
    box = torch.tensor([1.0] * 3 + [TORQUE_MAX] * 3, dtype=torch.float64)
    action = (2 * torch.rand(batch, 6, generator=gen, dtype=torch.float64) - 1) * box
    sun = td["sun_angle"].to(torch.float64)
    sixdof, translational = SixDofRTA(), InspectionRTA()
    times = {"sixdof": [], "translational": []}
    for _ in range(repeats):
        times["sixdof"].append(best_time(lambda: sixdof(state, action, sun), 1))
        times["translational"].append(best_time(lambda: translational(state[:, :6], action[:, :3]), 1))
    return batch / min(times["sixdof"]), batch / min(times["translational"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=20, help="timed env steps per repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=None, help="write the rows as JSON here (a quiet machine only)")
    args = parser.parse_args()
    for name in ("batch", "steps", "repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    rows = {}
    for row, filtered in (("env", False), ("env_filtered", True)):
        steps = args.steps if not filtered else max(1, args.steps // 10)
        rates = {"sixdof": [], "translational": []}
        for _ in range(args.repeats):
            rates["sixdof"].append(env_rate("sixdof", args.batch, steps, filtered))
            rates["translational"].append(env_rate("inspection", args.batch, steps, filtered))
        best = {k: max(v) for k, v in rates.items()}
        rows[row] = {"sixdof_per_s": best["sixdof"], "translational_per_s": best["translational"],
                     "ratio": best["sixdof"] / best["translational"]}
        print(f"{row:>13}: 6-DOF {best['sixdof']:.3g} deputy-steps/s, translational {best['translational']:.3g}: "
              f"ratio {rows[row]['ratio']:.3f}", flush=True)
    sixdof, translational = filter_rates(args.batch, args.repeats)
    rows["filter"] = {"sixdof_per_s": sixdof, "translational_per_s": translational, "ratio": sixdof / translational}
    print(f"{'filter':>13}: 6-DOF {sixdof:.3g} states/s, translational {translational:.3g}: ratio "
          f"{sixdof / translational:.3f}")
    if args.out:
        path = write_results(args.out, {"what": __doc__.splitlines()[0], "batch": args.batch, "steps": args.steps,
                                        "repeats": args.repeats, "threads": torch.get_num_threads(), "rows": rows})
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
