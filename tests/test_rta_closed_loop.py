"""Closed-loop safety of the RTA filter with exact ZOH propagation (``inspection.dynamics.step``).

Controllers: the LQR of experiment 2, max thrust toward the chief, uniform random thrust; start states from
docs/observations_and_reward.md (sampled here independently of the env). Safe means no sample with |p| < 10 m or |v_i| > 1 m/s
beyond 1e-6. The full check (1000 episodes of 2000 s each at dt = 0.2 s) is marked slow; the default suite
runs a short version. At dt = 10 s the continuous-time filter leaks; ``discrete_dt`` closes it.
"""

from __future__ import annotations

import math
import time

import pytest
import torch

from inspection.controllers import lqr_control, random_control, toward_chief_control
from inspection.dynamics import step
from inspection.rta import InspectionRTA, barrier_values

pytestmark = pytest.mark.integration  # closed loops of hundreds of filtered steps (README: test tiers)

F64 = torch.float64
BIAS = torch.tensor([0.0, -1e-3, -1e-3, -1e-3, -1e-3, -1e-3], dtype=F64)
TOL = 1e-6


def start_states(n: int, seed: int) -> torch.Tensor:
    """docs/observations_and_reward.md: r ~ U[50, 100] m, speed ~ U[0, 0.3] m/s, directions uniform in azimuth and elevation angle;
    states with a negative CBF (with bias) are redrawn."""
    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, dtype=F64, generator=g)  # noqa: E731

    def direction(m):
        az, el = 2 * math.pi * rand(m), math.pi * (rand(m) - 0.5)
        return torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], -1)

    out = torch.empty(0, 6, dtype=F64)
    while out.shape[0] < n:
        m = 2 * n
        s = torch.cat([(50 + 50 * rand(m))[:, None] * direction(m), (0.3 * rand(m))[:, None] * direction(m)], -1)
        out = torch.cat([out, s[((barrier_values(s) + BIAS) >= 0).all(-1)]])
    return out[:n]


CONTROLLERS = {
    "lqr": lambda s, g: lqr_control(s),
    "toward_chief": lambda s, g: toward_chief_control(s),
    "random": lambda s, g: random_control(s, generator=g),
}
# -m p/|p|: a command toward the chief of any magnitude (a policy's raw output is unbounded)
HUGE = (1.0, 1e3, 1e6, 1e9, 1e12)
for _m in HUGE:
    CONTROLLERS[f"toward_chief_{_m:g}"] = lambda s, g, m=_m: -m * s[:, :3] / s[:, :3].norm(dim=-1, keepdim=True)


def run(controller: str, episodes: int, duration: float, dt: float, rta: InspectionRTA | None, seed: int = 0):
    """Simulate; returns dict with the number of violating samples and episodes, min distance, max speed."""
    g = torch.Generator().manual_seed(seed + 1)
    s = start_states(episodes, seed)
    ctrl = CONTROLLERS[controller]
    bad_samples = 0
    bad_episode = torch.zeros(episodes, dtype=torch.bool)
    d_min = torch.full((episodes,), float("inf"), dtype=F64)
    v_max = torch.zeros(episodes, dtype=F64)
    infeasible = 0
    for _ in range(round(duration / dt)):
        u = ctrl(s, g)
        if rta is None:
            u = u.clamp(-1, 1)
        else:
            out = rta(s, u)
            u = out["action"]
            infeasible += int(out["infeasible"].sum())
        s = step(s, u, dt)
        d = s[:, :3].norm(dim=-1)
        v = s[:, 3:].abs().amax(-1)
        bad = (d < 10 - TOL) | (v > 1 + TOL)
        bad_samples += int(bad.sum())
        bad_episode |= bad
        d_min = torch.minimum(d_min, d)
        v_max = torch.maximum(v_max, v)
    return {
        "violating_samples": bad_samples,
        "violating_episodes": int(bad_episode.sum()),
        "min_distance": d_min.min().item(),
        "max_axis_speed": v_max.max().item(),
        "infeasible": infeasible,
    }


@pytest.mark.parametrize("controller", list(CONTROLLERS))
def test_safe_at_lab_period_short(controller):
    """64 episodes of 300 s at dt = 0.2 s: no violation."""
    torch.set_num_threads(1)
    res = run(controller, episodes=64, duration=300.0, dt=0.2, rta=InspectionRTA())
    assert res["violating_samples"] == 0, res


def test_unfiltered_controllers_do_collide():
    """The check above means something: without RTA the LQR and the toward-chief controller crash."""
    for controller in ("lqr", "toward_chief"):
        res = run(controller, episodes=16, duration=600.0, dt=1.0, rta=None)
        assert res["min_distance"] < 10, (controller, res)


@pytest.mark.parametrize("controller", ["lqr", "toward_chief"])
def test_discrete_rows_close_the_leak_at_dt10(controller):
    """At the training step (dt = 10 s): the continuous-time filter leaks, the discrete option does not."""
    torch.set_num_threads(1)
    leak = run(controller, episodes=32, duration=2000.0, dt=10.0, rta=InspectionRTA())
    fixed = run(controller, episodes=32, duration=2000.0, dt=10.0, rta=InspectionRTA(discrete_dt=10.0))
    assert fixed["violating_samples"] == 0, fixed
    assert leak["violating_samples"] > fixed["violating_samples"], leak


@pytest.mark.slow
@pytest.mark.parametrize("controller", list(CONTROLLERS))
def test_safe_at_lab_period_full(controller):
    """The issue's check: 1000 episodes of 2000 s each at dt = 0.2 s (10^4 filtered steps of 1000 states)."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    res = run(controller, episodes=1000, duration=2000.0, dt=0.2, rta=InspectionRTA())
    print(f"{controller}: {res}, {time.perf_counter() - t0:.0f} s")
    assert res["violating_samples"] == 0, res


@pytest.mark.slow
@pytest.mark.parametrize("controller", list(CONTROLLERS))
def test_leak_at_dt10_full(controller):
    """1000 episodes of 2000 s at dt = 10 s, continuous-time rows vs discrete rows."""
    torch.set_num_threads(1)
    leak = run(controller, episodes=1000, duration=2000.0, dt=10.0, rta=InspectionRTA())
    fixed = run(controller, episodes=1000, duration=2000.0, dt=10.0, rta=InspectionRTA(discrete_dt=10.0))
    print(f"{controller}: continuous {leak}; discrete {fixed}")
    assert fixed["violating_samples"] == 0, fixed
    assert fixed["violating_samples"] <= leak["violating_samples"]


@pytest.mark.parametrize("magnitude", [1e6, 1e12])
def test_huge_commands_toward_the_chief_short(magnitude):
    """-m p/|p| with m up to 1e12 at dt = 0.2 s, 32 episodes of 300 s: no sample inside 10 m (they used to
    crash all 32 deputies at m = 1e10)."""
    torch.set_num_threads(1)
    res = run(f"toward_chief_{magnitude:g}", episodes=32, duration=300.0, dt=0.2, rta=InspectionRTA())
    assert res["violating_samples"] == 0 and res["min_distance"] >= 10.0, res
    # the check means something: unfiltered, these runs crash
    crash = run(f"toward_chief_{magnitude:g}", episodes=32, duration=300.0, dt=0.2, rta=None)
    assert crash["min_distance"] < 10.0, crash


def env_min_distance(magnitude: float, envs: int, steps: int, rta: bool = True) -> tuple[float, int]:
    """-m p/|p| through the env at dt = 0.2 s, rta on (SafetyFilter) or off: (min |p| over all steps, crashes)."""
    from inspection.factory import make_env

    spec = {"_target_": "inspection.rta.transform.SafetyFilter", "enabled": rta}
    env = make_env("none", envs, env={"dt": 0.2, "max_steps": steps}, transforms=[spec], seed=0)

    def policy(td):
        p = td["position"]
        td["action"] = (-magnitude * p / p.norm(dim=-1, keepdim=True)).to(torch.float32)
        return td

    with torch.no_grad():
        out = env.rollout(steps, policy, break_when_any_done=False)
    distance = out["next", "position"].norm(dim=-1)
    return distance.min().item(), int(out["next", "crash"].sum())


def test_huge_commands_through_the_env_short():
    """The same through the SafetyFilter transform in the env (rta=on), 16 envs x 300 s at m = 1e12."""
    torch.set_num_threads(1)
    d_min, crashes = env_min_distance(1e12, envs=16, steps=1500)
    assert crashes == 0 and d_min >= 10.0, (d_min, crashes)
    assert env_min_distance(1e12, envs=16, steps=500, rta=False)[1] > 0  # unfiltered, they crash


@pytest.mark.slow
@pytest.mark.parametrize("magnitude", HUGE)
def test_huge_commands_toward_the_chief_full(magnitude):
    """The issue's check: 200 episodes of 2000 s at dt = 0.2 s for each magnitude."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    res = run(f"toward_chief_{magnitude:g}", episodes=200, duration=2000.0, dt=0.2, rta=InspectionRTA())
    print(f"m={magnitude:g}: {res}, {time.perf_counter() - t0:.0f} s")
    assert res["violating_samples"] == 0 and res["min_distance"] >= 10.0, res


@pytest.mark.slow
def test_huge_commands_through_the_env_full():
    """200 deputies x 2000 s (10^4 steps) through the env with rta=on at m = 1e12."""
    torch.set_num_threads(1)
    d_min, crashes = env_min_distance(1e12, envs=200, steps=10_000)
    print(f"env, m=1e12: min distance {d_min:.6f} m, crashes {crashes}")
    assert crashes == 0 and d_min >= 10.0, (d_min, crashes)


@pytest.mark.slow
def test_a_seventh_constraint_is_honoured_in_closed_loop():
    """A plane keep-out (y >= -45 m) added as one entry of the filter's constraint set: a controller pushing
    along -y at full thrust never crosses it (dt = 0.2 s, 64 episodes of 300 s), while the paper's six alone
    let it through, and the six still hold."""
    from inspection.rta.cbf import PlaneKeepOut

    torch.set_num_threads(1)
    plane = PlaneKeepOut(name="plane_y", alpha_linear=0.01, alpha_cubic=0.001, weight=100.0,
                         normal=(0.0, 1.0, 0.0), offset=-45.0)
    s0 = start_states(400, seed=21)
    s0 = s0[(plane.value_and_gradient(s0)[0] + plane.bias >= 0)][:64]
    push = torch.tensor([0.0, -1.0, 0.0], dtype=F64).expand(64, 3)

    def fly(rta):
        s, y_min, d_min = s0.clone(), math.inf, math.inf
        for _ in range(1500):
            s = step(s, rta(s, push)["action"], 0.2)
            y_min, d_min = min(y_min, s[:, 1].min().item()), min(d_min, s[:, :3].norm(dim=-1).min().item())
        return y_min, d_min

    with_plane = InspectionRTA(extra_constraints=(plane,))
    assert with_plane.cbf_names[-1] == "plane_y" and with_plane(s0, push)["h"].shape == (64, 7)
    y_min, d_min = fly(with_plane)
    assert y_min >= -45.0 and d_min >= 10.0, (y_min, d_min)
    assert fly(InspectionRTA())[0] < -45.0  # the check means something: without the plane they cross it
