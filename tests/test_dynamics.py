import math

import pytest
import torch

from inspection import dynamics

N = 0.001027
M = 12.0


def paper_matrices():
    """A and B typed in from the paper, independently of the package."""
    A = torch.tensor(
        [
            [0, 0, 0, 1, 0, 0],
            [0, 0, 0, 0, 1, 0],
            [0, 0, 0, 0, 0, 1],
            [3 * N**2, 0, 0, 0, 2 * N, 0],
            [0, 0, 0, -2 * N, 0, 0],
            [0, 0, -(N**2), 0, 0, 0],
        ],
        dtype=torch.float64,
    )
    B = torch.zeros(6, 3, dtype=torch.float64)
    B[3, 0] = B[4, 1] = B[5, 2] = 1 / M
    return A, B


def cw_free_motion(x0, t):
    """The closed-form CW solution for free motion (Clohessy & Wiltshire 1960)."""
    x, y, z, vx, vy, vz = x0
    s, c = math.sin(N * t), math.cos(N * t)
    return [
        (4 - 3 * c) * x + s / N * vx + 2 / N * (1 - c) * vy,
        6 * (s - N * t) * x + y - 2 / N * (1 - c) * vx + (4 * s - 3 * N * t) / N * vy,
        c * z + s / N * vz,
        3 * N * s * x + c * vx + 2 * s * vy,
        -6 * N * (1 - c) * x - 2 * s * vx + (4 * c - 3) * vy,
        -N * s * z + c * vz,
    ]


def test_matrices_match_the_paper():
    A, B = dynamics.cw_matrices()
    A_ref, B_ref = paper_matrices()
    assert torch.allclose(A, A_ref, rtol=1e-15, atol=0) and torch.equal(B, B_ref)


def test_free_drift_over_one_orbit_closes_the_natural_motion_ellipse():
    # Bounded (closed) relative motion needs vy0 = -2 n x0.
    x0 = torch.tensor([[50.0, 0.0, 20.0, 0.03, -2 * N * 50.0, 0.01]], dtype=torch.float64)
    steps = 700
    state = x0.clone()
    for _ in range(steps):
        state = dynamics.step(state, torch.zeros(1, 3, dtype=torch.float64), dynamics.ORBIT_PERIOD / steps)
    assert (state[0, :3] - x0[0, :3]).abs().max() < 1e-9
    assert (state[0, 3:] - x0[0, 3:]).abs().max() < 1e-12


def test_free_motion_matches_the_closed_form_solution():
    x0 = [30.0, -20.0, 10.0, 0.1, -0.05, 0.02]
    state = torch.tensor([x0], dtype=torch.float64)
    for _ in range(37):
        state = dynamics.step(state, torch.zeros(1, 3, dtype=torch.float64), 10.0)
    expected = torch.tensor(cw_free_motion(x0, 370.0), dtype=torch.float64)
    assert torch.allclose(state[0], expected, atol=1e-9, rtol=0)


def test_constant_thrust_matches_fine_rk4():
    A, B = paper_matrices()
    x = torch.tensor([40.0, 10.0, -30.0, 0.05, -0.1, 0.2], dtype=torch.float64)
    u = torch.tensor([0.7, -1.0, 0.3], dtype=torch.float64)
    f = lambda s: A @ s + B @ u  # noqa: E731
    h, y = 0.01, x.clone()
    for _ in range(1000):  # 10 s
        k1 = f(y)
        k2 = f(y + h / 2 * k1)
        k3 = f(y + h / 2 * k2)
        k4 = f(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    ours = dynamics.step(x[None], u[None], 10.0)[0]
    assert torch.allclose(ours, y, atol=1e-10, rtol=0)


def test_step_is_batched_and_float64():
    states = torch.randn(5, 7, 6, dtype=torch.float64)
    thrust = torch.rand(5, 7, 3, dtype=torch.float64) * 2 - 1
    out = dynamics.step(states, thrust, 10.0)
    assert out.shape == (5, 7, 6) and out.dtype == torch.float64
    single = dynamics.step(states[2, 3][None], thrust[2, 3][None], 10.0)[0]
    assert torch.allclose(out[2, 3], single, atol=1e-13)


def test_delta_v():
    u = torch.tensor([[0.5, -1.0, 0.25]], dtype=torch.float64)
    assert dynamics.delta_v(u, 10.0).item() == pytest.approx((0.5 + 1.0 + 0.25) / 12 * 10, abs=1e-15)


@pytest.mark.parametrize("dt", [0.0, -1.0, float("nan")])
def test_bad_dt(dt):
    with pytest.raises(ValueError, match="dt"):
        dynamics.zoh_matrices(dt)
