"""The 6-DOF filter's rows (inspection/rta/attitude.py) against finite differences along the flow of SPEC §11's
equations, written here in numpy, and the body-thrust rows against scipy's rotation of the thrust."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from inspection import dynamics
from inspection.rta import attitude as rows
from inspection.rta.cbf import constraint_rows

N = 0.001027  # rad/s
J = 0.0573  # kg m^2
TAU_MAX = 0.001  # N m
EPS = 1e-3  # s: the central difference's step along the flow (truncation ~ (EPS |ω|)² / 6)
PARAMS = rows.AttitudeParams()


def _product(p, q):
    """Hamilton product, scalar last, numpy [B, 4]."""
    pv, pw, qv, qw = p[:, :3], p[:, 3:], q[:, :3], q[:, 3:]
    return np.concatenate([pw * qv + qw * pv + np.cross(pv, qv), pw * qw - (pv * qv).sum(1, keepdims=True)], 1)


def _flow(q, rate, torque):
    """(q', ω', θ'): SPEC §11's q' = 1/2 q (x) (ω − Rᵀ(q) [0, 0, n]), ω' = τ / J, and §2's θ' = n."""
    relative = rate - Rotation.from_quat(q).inv().apply([0.0, 0.0, N])
    q_dot = 0.5 * _product(q, np.concatenate([relative, np.zeros((len(q), 1))], 1))
    return q_dot, torque / J, np.full((len(q), 1), N)


def _h0(q, sun_angle, keep_out=PARAMS.keep_out):
    """cos(keep_out) − cos(angle between the boresight and the Sun), from scipy's rotation."""
    axis = Rotation.from_quat(q).apply([1.0, 0.0, 0.0])
    sun = np.concatenate([np.cos(sun_angle), -np.sin(sun_angle), np.zeros_like(sun_angle)], 1)
    return math.cos(keep_out) - (axis * sun).sum(1)


def _case(seed, B=256, rate_scale=0.03):
    rng = np.random.default_rng(seed)
    q = Rotation.random(B, random_state=rng).as_quat()
    return (q, rng.uniform(-rate_scale, rate_scale, (B, 3)), rng.uniform(0, 2 * math.pi, (B, 1)),
            rng.uniform(-TAU_MAX, TAU_MAX, (B, 3)))


def _along(function, q, rate, sun_angle, torque):
    """d/dt of function(q, rate, sun_angle) along the flow, by a central difference."""
    q_dot, rate_dot, sun_dot = _flow(q, rate, torque)
    ahead = function(q + EPS * q_dot, rate + EPS * rate_dot, sun_angle + EPS * sun_dot)
    behind = function(q - EPS * q_dot, rate - EPS * rate_dot, sun_angle - EPS * sun_dot)
    return (ahead - behind) / (2 * EPS)


T = torch.tensor


def test_rate_rows_against_finite_differences():
    q, rate, sun_angle, torque = _case(0, rate_scale=0.05)
    G, b, h, gradient = rows.rate_rows(T(rate))
    assert np.allclose(h.numpy(), math.radians(2) ** 2 - rate**2, rtol=0, atol=1e-18)
    for axis in range(3):  # the gradient, one coordinate at a time
        step = np.zeros(3)
        step[axis] = 1e-6
        fd = (rows.rate_rows(T(rate + step))[2] - rows.rate_rows(T(rate - step))[2]).numpy() / 2e-6
        assert np.abs(gradient.numpy()[:, :, axis] - fd).max() < 1e-9
    h_dot = _along(lambda q_, r, s: math.radians(2) ** 2 - r**2, q, rate, sun_angle, torque)
    slack = (b - (G @ T(torque)[:, :, None])[..., 0]).numpy()  # b − G τ must be ḣ + α(h)
    assert np.abs(slack - (h_dot + 0.5 * h.numpy())).max() < 1e-15


def test_sun_barrier_and_its_derivatives_along_the_flow():
    q, rate, sun_angle, torque = _case(1)
    G, b, h1, h0, h0_dot = rows.sun_keep_out(T(q), T(rate), T(sun_angle))
    assert np.abs(h0.numpy() - _h0(q, sun_angle)).max() < 1e-15
    fd = _along(lambda q_, r, s: _h0(q_, s), q, rate, sun_angle, torque)
    scale = np.abs(fd).max()
    assert np.abs(h0_dot.numpy() - fd).max() < 1e-8 * scale, np.abs(h0_dot.numpy() - fd).max()
    k1, k2 = PARAMS.sun_gains
    assert np.abs(h1[:, 0].numpy() - (fd + k1 * _h0(q, sun_angle))).max() < 1e-8 * scale

    def h1_of(q_, r, s):
        return rows.sun_keep_out(T(q_), T(r), T(s))[2][:, 0].numpy()

    h1_dot = _along(h1_of, q, rate, sun_angle, torque)
    slack = (b - (G @ T(torque)[:, :, None])[..., 0])[:, 0].numpy()  # b − G τ must be ḣ1 + k2 h1
    assert np.abs(slack - (h1_dot + k2 * h1[:, 0].numpy())).max() < 1e-8 * np.abs(h1_dot).max()


def test_the_sun_row_names_the_torque_that_turns_the_camera_away():
    """Pointing at the Sun h0 < 0; off by more than the keep-out angle h0 > 0; the row's G is the torque direction
    that turns the boresight toward the Sun (G τ > 0 brings h0 down)."""
    sun_angle = np.array([[0.3]])
    sun = np.array([math.cos(0.3), -math.sin(0.3), 0.0])
    at_sun = Rotation.align_vectors([sun], [[1.0, 0.0, 0.0]])[0].as_quat()[None]
    h0 = rows.sun_keep_out(T(at_sun), torch.zeros(1, 3, dtype=torch.float64), T(sun_angle))[3]
    assert h0.item() == pytest.approx(math.cos(math.radians(30)) - 1, abs=1e-12)
    away = Rotation.align_vectors([-sun], [[1.0, 0.0, 0.0]])[0].as_quat()[None]
    assert rows.sun_keep_out(T(away), torch.zeros(1, 3, dtype=torch.float64), T(sun_angle))[3].item() > 1.8


def test_torque_rows_stack_the_rate_and_sun_rows():
    q, rate, sun_angle, _ = _case(2, B=16)
    G, b, h = rows.torque_rows(T(q), T(rate), T(sun_angle))
    assert G.shape == (16, 4, 3) and b.shape == (16, 4) and h.shape == (16, 4)
    assert torch.equal(G[:, :3], rows.rate_rows(T(rate))[0])
    assert torch.equal(h[:, 3], rows.sun_keep_out(T(q), T(rate), T(sun_angle))[2][:, 0])


def test_body_thrust_rows_are_the_hill_rows_through_the_attitude():
    rng = np.random.default_rng(3)
    B = 512
    turn = Rotation.random(B, random_state=rng)
    state = np.concatenate([rng.normal(size=(B, 3)) * 100, rng.normal(size=(B, 3)) * 0.3], 1)
    thrust = rng.uniform(-1, 1, (B, 3))
    A, Bm = dynamics.cw_matrices()
    G_body, b_body, h_body = rows.thrust_rows(T(state), T(turn.as_quat()), A, Bm)
    G_hill, b_hill, h_hill = constraint_rows(T(state), A, Bm)
    body = (G_body @ T(thrust)[:, :, None])[..., 0]
    hill = (G_hill @ T(turn.apply(thrust))[:, :, None])[..., 0]  # the same thrust, turned into Hill by scipy
    assert (body - hill).abs().max() < 1e-12 * max(1.0, hill.abs().max().item())
    assert torch.equal(b_body, b_hill) and torch.equal(h_body, h_hill)


@pytest.mark.parametrize("bad", [dict(rate_max=0.0), dict(keep_out=math.pi), dict(sun_gains=(0.1, -1.0)),
                                 dict(inertia=-1.0)])
def test_bad_parameters_are_refused(bad):
    with pytest.raises(ValueError, match="attitude rows need"):
        rows.AttitudeParams(**bad)
