"""A 6-DOF run's policy flown with rta=on: the limits at every step of full-length episodes.

    python benchmarks/sixdof_rta_episodes.py --run outputs/... [--episodes 100] [--max-steps 1223]

The run's stored composition with the filter on (SafetyFilter's 6-DOF mode: every 0.5 s sub-step of the env's
hold filtered), ``episodes`` deterministic episodes at once. At each step's state (the env's, every 10 s), counted
over the running episodes: a body rate above 2°/s, the boresight within 30° of the Sun, the deputy within 10 m of the
chief or beyond 1000 m, a speed over 1 m/s on an axis or over ν0 + ν1‖p‖ (``rollout``'s limit); with the worst margins, the share of steps the filter
intervened at, its infeasible steps, and the episodes' n_p, W, ΔV.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch
from torchrl.envs.utils import step_mdp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inspection import attitude  # noqa: E402
from inspection.checkpoint import load_policy  # noqa: E402
from inspection.chief import sun_vector  # noqa: E402
from inspection.results import write_results  # noqa: E402
from inspection.rollout import NU0, NU1  # noqa: E402

F64 = torch.float64
RTA_ON = {"_target_": "inspection.rta.transform.SafetyFilter", "enabled": True}


def fly(run: str, episodes: int, max_steps: int, seed: int) -> dict:
    policy = load_policy(run)
    composition = policy.composition
    if composition.env.get("task") != "sixdof":
        raise SystemExit(f"--run must be a sixdof run, got task {composition.env.get('task')!r}")
    rta = composition.transforms.get("rta") if composition.enabled("rta") else RTA_ON
    env = composition.replace(env={"max_steps": max_steps}, rta=rta).build(episodes, seed=seed)
    td = env.reset()
    running = torch.ones(episodes, dtype=torch.bool)
    worst = {"rate_over_limit_deg_s": -math.inf, "sun_angle_minus_cone_deg": math.inf,
             "chief_distance_minus_10m": math.inf, "speed_under_1m_s": math.inf, "keep_in_margin_m": math.inf,
             "speed_distance_margin_m_s": math.inf}
    counts = {"rate": 0, "sun_cone": 0, "chief": 0, "keep_in": 0, "axis_speed": 0, "speed_distance": 0}
    steps = intervened = infeasible = 0
    for _ in range(max_steps):
        td["action"] = policy(td["observation"])
        td = env.step(td)
        nxt = td["next"]
        live = running
        rate = nxt["angular_velocity"].abs().amax(-1) - attitude.RATE_MAX
        cosine = (attitude.boresight(nxt["quaternion"]) * sun_vector(nxt["sun_angle"])).sum(-1).clamp(-1, 1)
        cone = torch.arccos(cosine) - math.radians(30.0)
        distance = nxt["position"].norm(dim=-1)
        speed = 1.0 - nxt["velocity"].abs().amax(-1)
        below = NU0 + NU1 * distance - nxt["velocity"].norm(dim=-1)
        for name, value, bad in (("rate", rate, rate > 1e-12), ("sun_cone", cone, cone < 0),
                                 ("chief", distance - 10.0, distance < 10.0), ("keep_in", 1000.0 - distance,
                                                                                distance > 1000.0),
                                 ("axis_speed", speed, speed < -1e-9), ("speed_distance", below, below < 0)):
            counts[name] += int((bad & live).sum())
        worst["rate_over_limit_deg_s"] = max(worst["rate_over_limit_deg_s"], math.degrees(float(rate[live].max())))
        worst["sun_angle_minus_cone_deg"] = min(worst["sun_angle_minus_cone_deg"], math.degrees(float(cone[live].min())))
        worst["chief_distance_minus_10m"] = min(worst["chief_distance_minus_10m"], float(distance[live].min()) - 10.0)
        worst["keep_in_margin_m"] = min(worst["keep_in_margin_m"], 1000.0 - float(distance[live].max()))
        worst["speed_under_1m_s"] = min(worst["speed_under_1m_s"], float(speed[live].min()))
        worst["speed_distance_margin_m_s"] = min(worst["speed_distance_margin_m_s"], float(below[live].min()))
        steps += int(live.sum())
        intervened += int((nxt["rta_intervened"][:, 0] & live).sum())
        infeasible += int((nxt["rta_infeasible"][:, 0] & live).sum())
        running = running & ~nxt["done"][:, 0]
        if int(nxt["step_count"][0, 0]) % 100 == 0:  # a long run speaks
            print(f"step {int(nxt['step_count'][0, 0])}: {steps} deputy-steps, violations {counts}, {worst}", flush=True)
        if not running.any():
            break
        td = step_mdp(td)
    end = td["next"]
    return {"episodes": episodes, "max_steps": max_steps, "deputy_steps": steps, "violations": counts, **worst,
            "intervention_rate": intervened / steps, "infeasible_steps": infeasible,
            "num_inspected": float(end["num_inspected"].double().mean()),
            "inspected_weight": float(end["inspected_weight"].mean()),
            "delta_v_m_s": float(end["episode_delta_v"].mean()),
            "crashes": int(end["crash"].sum()), "out_of_bounds": int(end["out_of_bounds"].sum())}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, help="a sixdof run folder (inspection.train env=sixdof)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--max-steps", type=int, default=1223)
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--out", default="results/sixdof_rta_episodes.json", help="the results file (JSON)")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.max_steps < 1:
        parser.error(f"need --episodes >= 1 and --max-steps >= 1, got {args.episodes}, {args.max_steps}")
    torch.set_num_threads(1)
    started = time.perf_counter()
    with torch.no_grad():
        row = fly(args.run, args.episodes, args.max_steps, args.seed)
    print(row, f"({time.perf_counter() - started:.0f} s)", flush=True)
    result = {"what": f"a sixdof run's policy ({args.run}) with rta=on (0.5 s sub-steps), {args.episodes} episodes "
                      f"of up to {args.max_steps} steps: limit violations at the env's states, worst margins",
              "results": [row]}
    write_results(args.out, result)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
