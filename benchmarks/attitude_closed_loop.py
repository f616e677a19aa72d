"""SixDofRTA closed loop: adversarial torques and thrusts, the filter at a sub-step rate and at the agent's 10 s.

Each episode starts as SPEC §10/§11 (r ~ U[50, 100] m, |v| ~ U[0, 0.3] m/s, q uniform, ω ~ U[−0.01, 0.01] rad/s,
sun angle uniform; resampled until every row's barrier is positive). The agent re-chooses every 10 s: full thrust
toward the chief, and half the episodes full torque about a fixed random axis, half full torque turning the boresight
toward the Sun. The filter holds its action for ``filter_dt`` s; the flight (the project's own integrator,
``attitude.step``) samples every ``SAMPLE_DT`` s, with the body thrust turned by q at each sample, so the samples see
inside a long hold. Reported per filter_dt: the largest rate over the limit, the least angle from the boresight to the
Sun minus the keep-out, and the translational margins (distance to the 10 m sphere, speed under 1 m/s per axis).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inspection import attitude, dynamics  # noqa: E402
from inspection.chief import sun_vector  # noqa: E402
from inspection.rta.attitude import sun_keep_out  # noqa: E402
from inspection.rta.cbf import barrier_values  # noqa: E402
from inspection.rta.attitude import SUN_MARGIN  # noqa: E402
from inspection.rta.hold import FILTER_DT  # noqa: E402
from inspection.rta.sixdof import SixDofRTA  # noqa: E402
from inspection.results import write_results  # noqa: E402

F64 = torch.float64
AGENT_DT = 10.0  # s
SAMPLE_DT = 0.1  # s: the flight's step and the samples' spacing (a divisor of every filter_dt flown)


def starts(n: int, rta: SixDofRTA, generator: torch.Generator):
    """(state [n, 13], sun_angle [n, 1]) drawn as the module doc says, every barrier of the filter positive."""
    state = torch.empty(n, 13, dtype=F64)
    sun_angle = torch.empty(n, 1, dtype=F64)
    todo = torch.ones(n, dtype=torch.bool)
    while todo.any():
        k = int(todo.sum())
        direction = torch.nn.functional.normalize(torch.randn(k, 3, dtype=F64, generator=generator), dim=-1)
        position = direction * (50 + 50 * torch.rand(k, 1, dtype=F64, generator=generator))
        velocity = torch.nn.functional.normalize(torch.randn(k, 3, dtype=F64, generator=generator), dim=-1)
        velocity = velocity * 0.3 * torch.rand(k, 1, dtype=F64, generator=generator)
        q = attitude.random_quaternion((k,), generator)
        rate = 0.02 * torch.rand(k, 3, dtype=F64, generator=generator) - 0.01
        state[todo] = torch.cat([position, velocity, q, rate], -1)
        sun_angle[todo] = 2 * math.pi * torch.rand(k, 1, dtype=F64, generator=generator)
        h = rta(state, torch.zeros(n, 6, dtype=F64), sun_angle)["h"]
        _, _, _, h0, _ = sun_keep_out(state[:, 6:10], state[:, 10:], sun_angle, rta.row_params)
        todo = (h < 0).any(-1) | (h0 < 0)
    return state, sun_angle


def adversary(state: torch.Tensor, sun_angle: torch.Tensor, axis: torch.Tensor, to_sun: torch.Tensor) -> torch.Tensor:
    """[n, 6]: 1e3 × (thrust toward the chief in body axes; torque about ``axis`` [n, 3], or where ``to_sun`` [n]
    about e1 × (the Sun in body axes), which turns the boresight toward the Sun)."""
    R = attitude.rotation_matrix(state[:, 6:10])
    toward = -torch.nn.functional.normalize(state[:, :3], dim=-1)
    thrust = (R.transpose(-1, -2) @ toward.unsqueeze(-1)).squeeze(-1)
    sun = (R.transpose(-1, -2) @ sun_vector(sun_angle).unsqueeze(-1)).squeeze(-1)
    e1 = torch.zeros_like(sun)
    e1[:, 0] = 1.0
    turn = torch.nn.functional.normalize(torch.linalg.cross(e1, sun, dim=-1), dim=-1)
    return 1e3 * torch.cat([thrust, torch.where(to_sun[:, None], turn, axis)], -1)


def simulate(episodes: int, duration: float, filter_dt: float, seed: int = 0, rta: SixDofRTA | None = None) -> dict:
    """Fly ``episodes`` episodes of ``duration`` s with the filter every ``filter_dt`` s: the worst margins."""
    rta = rta if rta is not None else SixDofRTA()
    g = torch.Generator().manual_seed(seed)
    state, sun_angle = starts(episodes, rta, g)
    axis = torch.nn.functional.normalize(torch.randn(episodes, 3, dtype=F64, generator=g), dim=-1)
    to_sun = torch.arange(episodes) % 2 == 1
    per_filter = round(filter_dt / SAMPLE_DT)
    per_agent = round(AGENT_DT / filter_dt)
    keep_out = rta.params.keep_out
    worst = {"rate_over_limit_deg_s": -math.inf, "sun_angle_minus_cone_deg": math.inf,
             "chief_distance_minus_10m": math.inf, "speed_under_1m_s": math.inf}
    counts = {"intervened_steps": 0, "infeasible_steps": 0, "samples": 0}
    for _ in range(round(duration / AGENT_DT)):
        desired = adversary(state, sun_angle, axis, to_sun)
        for _ in range(per_agent):
            out = rta(state, desired, sun_angle)
            counts["intervened_steps"] += int(out["intervened"].sum())
            counts["infeasible_steps"] += int(out["infeasible"].sum())
            for _ in range(per_filter):
                state = attitude.step(state, out["action"], SAMPLE_DT)
                sun_angle = sun_angle + dynamics.MEAN_MOTION * SAMPLE_DT
                cosine = (attitude.boresight(state[:, 6:10]) * sun_vector(sun_angle)).sum(-1).clamp(-1, 1)
                worst["rate_over_limit_deg_s"] = max(worst["rate_over_limit_deg_s"], math.degrees(
                    float(state[:, 10:].abs().amax() - attitude.RATE_MAX)))
                worst["sun_angle_minus_cone_deg"] = min(worst["sun_angle_minus_cone_deg"],
                                                        math.degrees(float(torch.arccos(cosine).min()) - keep_out))
                worst["chief_distance_minus_10m"] = min(worst["chief_distance_minus_10m"],
                                                        float(state[:, :3].norm(dim=-1).min()) - 10.0)
                worst["speed_under_1m_s"] = min(worst["speed_under_1m_s"], 1.0 - float(state[:, 3:6].abs().amax()))
                counts["samples"] += episodes
    h = barrier_values(state[:, :6])
    return {"filter_dt": filter_dt, **worst, **counts, "final_min_translational_h": float(h.min())}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=200, help="episodes per filter_dt (default 200)")
    parser.add_argument("--duration", type=float, default=2000.0, help="episode length in s (default 2000)")
    parser.add_argument("--filter-dt", type=float, nargs="+", default=[FILTER_DT, AGENT_DT],
                        help=f"filter periods in s, each a multiple of {SAMPLE_DT} s dividing {AGENT_DT} s "
                             f"(default {FILTER_DT} {AGENT_DT})")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/attitude_closed_loop.json", help="the results file (JSON)")
    args = parser.parse_args(argv)
    if args.episodes < 1 or not args.duration >= AGENT_DT:
        parser.error(f"need --episodes >= 1 and --duration >= {AGENT_DT}, got {args.episodes}, {args.duration}")
    for dt in args.filter_dt:
        if not (dt > 0 and abs(dt / SAMPLE_DT - round(dt / SAMPLE_DT)) < 1e-9
                and abs(AGENT_DT / dt - round(AGENT_DT / dt)) < 1e-9):
            parser.error(f"--filter-dt must be multiples of {SAMPLE_DT} s that divide {AGENT_DT} s, got {dt}")
    torch.set_num_threads(1)
    rows = []
    for dt in args.filter_dt:
        for margin in (SUN_MARGIN, 0.0):  # with the robust margin on the cone, and without (the hold's own leak)
            started = time.perf_counter()
            rows.append({"sun_margin_deg": math.degrees(margin),
                         **simulate(args.episodes, args.duration, dt, args.seed, SixDofRTA(sun_margin=margin))})
            print(rows[-1], f"({time.perf_counter() - started:.0f} s)", flush=True)
    result = {
        "what": f"SixDofRTA closed loop: full thrust toward the chief, full torque about a random axis or toward the "
                f"Sun, {args.episodes} episodes of {args.duration:g} s per filter_dt {args.filter_dt} s (agent step "
                f"{AGENT_DT:g} s), sampled every {SAMPLE_DT} s, the cone's robust margin on and off; worst margins (positive is safe, rate: negative)",
        "results": rows,
    }
    write_results(args.out, result)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
