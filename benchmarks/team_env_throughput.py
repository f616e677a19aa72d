"""Deputy-steps/s of the team env against the single env, as ratios measured in one process.

    python benchmarks/team_env_throughput.py [--deputies 4096] [--steps 50] [--threads 1] [--out results/team_env_throughput.json]

For each team size M and observation variant, ``InspectionEnv(num_deputies=M)`` with B = deputies / M teams and
``InspectionEnv`` with B = deputies envs step the same number of deputies (random thrust, auto resets), and the
ratio is team deputy-steps/s over single env-steps/s. A team costs more than M single deputies in the sharing
(the teammate blocks of the observation, the pair distances, the union of what the deputies see) and less in
the k-means, which runs once per team.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from inspection.env import GROUP, InspectionEnv
from inspection.results import write_results


def rate(env, deputies: int, steps: int, team: bool, warmup: int = 5) -> float:
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    shape = (*env.batch_size, env.num_deputies, 3) if team else (*env.batch_size, 3)
    key = (GROUP, "action") if team else "action"
    actions = [torch.rand(shape, generator=gen) * 0.2 - 0.1 for _ in range(steps + warmup)]
    for i in range(warmup):
        td[key] = actions[i]
        _, td = env.step_and_maybe_reset(td)
    start = time.perf_counter()
    for i in range(steps):
        td[key] = actions[warmup + i]
        _, td = env.step_and_maybe_reset(td)
    return deputies * steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--deputies", type=int, default=4096, help="deputies stepped per call (B x M)")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats; the medians are compared")
    parser.add_argument("--sizes", default="1,2,3,5", help="team sizes M, comma separated")
    parser.add_argument("--out", default="results/team_env_throughput.json")
    args = parser.parse_args(argv)
    sizes = [int(m) for m in args.sizes.split(",")]
    if args.deputies < 1 or args.steps < 1 or not all(1 <= m <= 8 for m in sizes):
        parser.error(f"need --deputies >= 1, --steps >= 1 and sizes in 1..8, got {args.deputies}, {args.steps}, {sizes}")
    torch.set_num_threads(args.threads)
    rows = []
    for obs in ("none", "all"):
        single_env = InspectionEnv(batch_size=[args.deputies], obs=obs, seed=0)
        for M in sizes:
            B = max(1, args.deputies // M)
            team_env = InspectionEnv(batch_size=[B], num_deputies=M, obs=obs, seed=0)
            # interleaved, the median of each: a noisy machine slows both alike, and the ratio holds
            singles, teams = [], []
            for _ in range(args.repeats):
                singles.append(rate(single_env, args.deputies, args.steps, False))
                teams.append(rate(team_env, B * M, args.steps, True))
            single, team = statistics.median(singles), statistics.median(teams)
            rows.append({"obs": obs, "M": M, "teams": B, "team_deputy_steps_per_s": round(team),
                         "single_env_steps_per_s": round(single), "ratio": round(team / single, 3)})
            print(f"obs={obs:4} M={M}: team {team:10.0f} deputy-steps/s ({B} teams), single {single:10.0f} "
                  f"env-steps/s: ratio {team / single:.2f}", flush=True)
    path = write_results(args.out, {"what": __doc__.split("\n")[0], "threads": args.threads, "steps": args.steps,
                                    "repeats": args.repeats, "rows": rows})
    print(f"wrote {path}")
    return {"rows": rows}


if __name__ == "__main__":
    main()
