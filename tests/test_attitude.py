"""The 6-DOF parts (inspection/attitude.py) against independent computations: scipy's rotations, scipy's ODE solver
on SPEC §11's equations as written, the translational env, and a camera check written here in plain numpy."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation
from tensordict import TensorDict

from inspection import attitude, dynamics
from inspection.chief import inspection_points
from inspection.env import InspectionEnv

F64 = torch.float64
N = 0.001027  # rad/s, typed in from SPEC §1
J = (0.0573, 0.0573, 0.0573)  # kg m^2, SPEC §11 (the solver below keeps the gyroscopic term)
TAU_MAX = 0.001  # N m
IDENTITY = [0.0, 0.0, 0.0, 1.0]


def quaternion_error(a, b):
    """max |a - b| over components, up to the sign of a quaternion (q and -q are one rotation)."""
    return min(np.abs(a - b).max(), np.abs(a + b).max())


def test_quaternion_algebra_matches_scipy():
    rng = np.random.default_rng(0)
    p, q = Rotation.random(200, random_state=rng), Rotation.random(200, random_state=rng)
    tp, tq = torch.tensor(p.as_quat()), torch.tensor(q.as_quat())  # scipy's order is scalar last too
    assert np.abs(attitude.rotation_matrix(tq).numpy() - q.as_matrix()).max() < 1e-15
    product = attitude.multiply(tp, tq).numpy()
    assert max(quaternion_error(a, b) for a, b in zip(product, (p * q).as_quat())) < 1e-15
    assert max(quaternion_error(a, b) for a, b in zip(attitude.conjugate(tq).numpy(), q.inv().as_quat())) < 1e-15
    v = rng.normal(size=(200, 3))
    assert np.abs(attitude.rotate(tq, torch.tensor(v)).numpy() - q.apply(v)).max() < 1e-13
    assert np.abs(attitude.boresight(tq).numpy() - q.apply([1.0, 0.0, 0.0])).max() < 1e-15
    assert torch.equal(attitude.rotation_matrix(torch.tensor(IDENTITY, dtype=F64)), torch.eye(3, dtype=F64))
    scaled = attitude.normalize(3.0 * tq)
    assert (torch.linalg.vector_norm(scaled, dim=-1) - 1).abs().max() < 1e-15


def _rigid_body(t, y, torque):
    """SPEC §11 as written: J w' = -w x (J w) + tau; q' = 1/2 q (x) (w - R(q)^T [0, 0, n]), scalar last."""
    x, y_, z, s, w0, w1, w2 = y
    # R(q)^T [0, 0, n] is n times the third row of R(q)
    r0, r1, r2 = 2 * (x * z - y_ * s), 2 * (y_ * z + x * s), 1 - 2 * (x * x + y_ * y_)
    a, b, c = w0 - N * r0, w1 - N * r1, w2 - N * r2
    j0, j1, j2 = J
    gyro = (w1 * j2 * w2 - w2 * j1 * w1, w2 * j0 * w0 - w0 * j2 * w2, w0 * j1 * w1 - w1 * j0 * w0)  # w x (J w)
    return [0.5 * (s * a + y_ * c - z * b), 0.5 * (s * b + z * a - x * c), 0.5 * (s * c + x * b - y_ * a),
            -0.5 * (x * a + y_ * b + z * c), (torque[0] - gyro[0]) / j0, (torque[1] - gyro[1]) / j1,
            (torque[2] - gyro[2]) / j2]


def _episode(rng, steps, torque_max, turn_back):
    """A start, random piecewise-constant torques of one 10 s hold each (an axis spinning faster than ``turn_back``
    gets a torque against its rate) and scipy's states after every hold."""
    y = np.concatenate([Rotation.random(random_state=rng).as_quat(), rng.uniform(-0.01, 0.01, 3)])
    start, torques, states = y.copy(), [], []
    for _ in range(steps):
        torque = rng.uniform(-torque_max, torque_max, 3)
        torque = np.where((np.abs(y[4:]) > turn_back) & (y[4:] * torque > 0), -torque, torque)
        y = solve_ivp(_rigid_body, (0.0, 10.0), y, args=(tuple(torque),), method="DOP853", rtol=1e-12, atol=1e-15).y[:, -1]
        torques.append(torque)
        states.append(y)
    return start, np.array(torques), np.array(states)


def _ours(start, torques):
    q, rate = torch.tensor(start[None, :4]), torch.tensor(start[None, 4:])
    out = []
    for torque in torques:
        q, rate = attitude.rotation_step(q, rate, torch.tensor(torque[None]), 10.0)
        out.append(torch.cat([q, rate], -1)[0])
    return torch.stack(out).numpy()


@pytest.mark.parametrize("steps, torque_max, turn_back, q_bound", [
    (1223, 2e-4, 0.0175, 2e-11),  # rates within 0.05 rad/s: about the rate limit, as the filter keeps them
    (300, TAU_MAX, 0.02, 2e-8),  # the full torque box: rates to about 0.2 rad/s, six times the limit
])
def test_rotation_matches_solve_ivp_over_an_episode(steps, torque_max, turn_back, q_bound):
    start, torques, reference = _episode(np.random.default_rng(steps), steps, torque_max, turn_back)
    ours = _ours(start, torques)
    q_error = max(quaternion_error(a, b) for a, b in zip(ours[:, :4], reference[:, :4]))
    rate_error = np.abs(ours[:, 4:] - reference[:, 4:]).max()
    peak = np.abs(reference[:, 4:]).max()
    message = f"{steps} holds, peak rate {peak:.3f} rad/s: quaternion error {q_error:.2e}, rate error {rate_error:.2e}"
    assert q_error < q_bound and rate_error < 1e-13, message
    norm = np.abs(np.linalg.norm(ours[:, :4], axis=1) - 1).max()
    assert norm < 1e-15, f"|q| - 1 reached {norm:.1e}"


def test_the_norm_is_kept_over_many_holds_of_fast_spin():
    q = torch.tensor([[0.5, 0.5, 0.5, 0.5]] * 64, dtype=F64)
    rate = torch.linspace(-2.0, 2.0, 64 * 3, dtype=F64).reshape(64, 3)
    torque = torch.full((64, 3), TAU_MAX, dtype=F64)
    for _ in range(200):
        q, rate = attitude.rotation_step(q, rate, torque, 10.0)
    assert (torch.linalg.vector_norm(q, dim=-1) - 1).abs().max() <= 2.3e-16


def test_an_inertially_still_body_turns_at_minus_n_about_hill_z():
    """ω = 0 relative to inertial space: seen from Hill's frame (turning at +n about z) the body turns at -n about
    z, so q after t is [0, 0, -sin(n t / 2), cos(n t / 2)] from the identity (SPEC §11's kinematics)."""
    q, rate, zero = torch.tensor([IDENTITY], dtype=F64), torch.zeros(1, 3, dtype=F64), torch.zeros(1, 3, dtype=F64)
    for k in range(1, 1224):
        q, rate = attitude.rotation_step(q, rate, zero, 10.0, substeps=1)  # exact at ω = 0 whatever the count
        if k in (1, 100, 1223):
            t = 10.0 * k
            expected = np.array([0.0, 0.0, -math.sin(N * t / 2), math.cos(N * t / 2)])
            assert np.abs(q[0].numpy() - expected).max() < 1e-13, k
    assert torch.equal(rate, zero)


def _state(position, velocity, q, rate):
    return torch.cat([torch.as_tensor(v, dtype=F64) for v in (position, velocity, q, rate)], -1)


def test_translation_is_the_cw_step_bit_for_bit_from_the_identity():
    """At q = identity the body thrust is the Hill thrust: one step equals dynamics.step exactly, clipping
    included; with zero thrust, any attitude moves the deputy exactly as dynamics.step does."""
    g = torch.Generator().manual_seed(0)
    B = 256
    cw = torch.randn(B, 6, generator=g, dtype=F64) * torch.tensor([60.0] * 3 + [0.2] * 3, dtype=F64)
    thrust = 3 * torch.rand(B, 3, generator=g, dtype=F64) - 1.5  # a third of it past the box
    action = torch.cat([thrust, torch.zeros(B, 3, dtype=F64)], -1)
    state = _state(cw[:, :3], cw[:, 3:], torch.tensor([IDENTITY] * B), torch.zeros(B, 3))
    after = attitude.step(state, action, 10.0)
    assert torch.equal(after[:, :6], dynamics.step(cw, thrust.clamp(-1, 1), 10.0))
    turned = state.clone()
    turned[:, 6:10] = attitude.random_quaternion((B,), g)
    coast = torch.cat([torch.zeros(B, 3, dtype=F64), torch.rand(B, 3, generator=g, dtype=F64) * 2e-3 - 1e-3], -1)
    assert torch.equal(attitude.step(turned, coast, 10.0)[:, :6], dynamics.step(cw, torch.zeros(B, 3, dtype=F64), 10.0))


def test_the_body_thrust_is_turned_into_hill_by_the_attitude_at_the_sample():
    rng = np.random.default_rng(5)
    B = 128
    turn = Rotation.random(B, random_state=rng)
    cw = np.concatenate([rng.normal(size=(B, 3)) * 60, rng.normal(size=(B, 3)) * 0.2], -1)
    thrust, torque = rng.uniform(-1, 1, (B, 3)), rng.uniform(-TAU_MAX, TAU_MAX, (B, 3))
    state = _state(cw[:, :3], cw[:, 3:], turn.as_quat(), rng.normal(size=(B, 3)) * 0.03)
    after = attitude.step(state, torch.tensor(np.concatenate([thrust, torque], -1)), 10.0)
    hill = torch.tensor(turn.apply(thrust))  # scipy's R(q) v, with q before the step
    assert (after[:, :6] - dynamics.step(torch.tensor(cw), hill, 10.0)).abs().max() < 1e-12


def test_translation_with_the_attitude_held_at_identity_is_the_env_bit_for_bit():
    """SPEC §11's body frame drifts at -n about Hill's z when ω = 0 (the test above), so 'q held at identity' is a
    deputy whose attitude is reset to the identity before each step: its path is the translational env's."""
    B, steps = 16, 60
    g = torch.Generator().manual_seed(1)
    env = InspectionEnv(batch_size=[B], obs="none", seed=0)
    position = torch.tensor([[60.0, 10.0, -20.0]] * B, dtype=F64) + torch.randn(B, 3, generator=g, dtype=F64)
    velocity = 0.05 * torch.randn(B, 3, generator=g, dtype=F64)
    td = env.reset(TensorDict({"position": position, "velocity": velocity,
                               "sun_angle": torch.zeros(B, 1, dtype=F64)}, batch_size=[B]))
    state = _state(position, velocity, torch.tensor([IDENTITY] * B), torch.zeros(B, 3))
    for _ in range(steps):
        thrust = 0.02 * torch.randn(B, 3, generator=g, dtype=F64)
        td["action"] = thrust
        td = env.step(td)["next"]
        state[:, 6:10] = torch.tensor(IDENTITY, dtype=F64)
        state = attitude.step(state, torch.cat([thrust, torch.zeros(B, 3, dtype=F64)], -1), 10.0)
        assert torch.equal(state[:, :3], td["position"]) and torch.equal(state[:, 3:6], td["velocity"])


@pytest.mark.parametrize("huge", [1e300, -1e300, 1e30])
def test_huge_commands_are_clipped_to_the_boxes(huge):
    g = torch.Generator().manual_seed(2)
    state = _state(torch.randn(32, 3, generator=g) * 50, torch.randn(32, 3, generator=g) * 0.1,
                   attitude.random_quaternion((32,), g), torch.randn(32, 3, generator=g) * 0.01)
    signs = torch.randint(0, 2, (32, 6), generator=g).to(F64) * 2 - 1
    boxed = signs * torch.tensor([1.0] * 3 + [TAU_MAX] * 3, dtype=F64) * math.copysign(1, huge)
    out = attitude.step(state, signs * huge, 10.0)
    assert torch.isfinite(out).all() and torch.equal(out, attitude.step(state, boxed, 10.0))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_a_non_finite_command_is_refused_naming_its_row(bad):
    state = _state(torch.full((4, 3), 60.0), torch.zeros(4, 3), torch.tensor([IDENTITY] * 4), torch.zeros(4, 3))
    action = torch.zeros(4, 6, dtype=F64)
    action[2, 4] = bad  # a torque, refused as the env refuses a thrust
    with pytest.raises(ValueError, match=r"action must be finite; rows \[2\] hold NaN or inf"):
        attitude.step(state, action, 10.0)


def _camera_by_hand(position, q, sun_angle, points, radius=10.0, eps=1e-5):
    """In view, visible and lit, from geometry: the angle by atan2, the line of sight leaving the sphere at the
    point, the Sun ray from the lifted point missing the sphere (a ray-sphere intersection)."""
    axis = Rotation.from_quat(q).apply([1.0, 0.0, 0.0])  # [B, 3]
    sight = points[None] - position[:, None]  # [B, P, 3]
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(sight, axis[:, None]), axis=-1),
                                  (sight * axis[:, None]).sum(-1)))
    # the ray p + s (c - p), s > 0, enters the sphere unless it starts outward: (c - p) . p >= 0
    visible = ((position[:, None] - points[None]) * points[None]).sum(-1) >= 0
    sun = np.stack([np.cos(sun_angle), -np.sin(sun_angle), np.zeros_like(sun_angle)], -1)  # [B, 3]
    origin = points * (1 + eps / radius)  # [P, 3]
    along = (origin[None] * sun[:, None]).sum(-1)  # o . s
    discriminant = along**2 - ((origin**2).sum(-1) - radius**2)[None]
    hits = (discriminant >= 0) & (-along + np.sqrt(np.maximum(discriminant, 0)) > 0)
    return angle, visible, ~hits


def test_the_camera_against_geometry():
    rng = np.random.default_rng(3)
    B = 2000
    q = Rotation.random(B, random_state=rng).as_quat()
    axis = Rotation.from_quat(q).apply([1.0, 0.0, 0.0])
    # deputies 15..120 m out, the chief near the boresight for most of them (some off by up to 60 degrees)
    distance = rng.uniform(15.0, 120.0, B)[:, None]
    position = -distance * axis + rng.normal(size=(B, 3)) * distance * 0.4
    sun_angle = rng.uniform(0, 2 * math.pi, B)
    points = inspection_points().numpy()
    angle, visible, lit = _camera_by_hand(position, q, sun_angle, points)
    assert np.abs(angle - 30.0).min() > 1e-9  # no case rests on the rounding at the boundary
    ours = attitude.inspectable(torch.tensor(position), torch.tensor(q), torch.tensor(sun_angle)[:, None],
                                torch.tensor(points)).numpy()
    expected = (angle <= 30.0) & visible & lit
    assert 0.05 < expected.mean() < 0.5 and expected.any(1).mean() > 0.3
    assert np.array_equal(ours, expected), f"{(ours != expected).sum()} of {ours.size} differ"
    view = attitude.in_view(torch.tensor(position), torch.tensor(q), torch.tensor(points)).numpy()
    assert np.array_equal(view, angle <= 30.0)
    dark = attitude.inspectable(torch.tensor(position), torch.tensor(q), torch.tensor(sun_angle)[:, None],
                                torch.tensor(points), illumination=False).numpy()
    assert np.array_equal(dark, (angle <= 30.0) & visible)


def test_the_field_of_view_edge():
    """A point 29.9 degrees off the boresight is in view, one at 30.1 is not (boresight +x at the identity)."""
    points = torch.tensor([[math.cos(math.radians(a)), math.sin(math.radians(a)), 0.0] for a in (29.9, 30.1)],
                          dtype=F64) * 50.0
    view = attitude.in_view(torch.zeros(1, 3, dtype=F64), torch.tensor([IDENTITY], dtype=F64), points)
    assert view.tolist() == [[True, False]]


def test_random_quaternions_are_uniform():
    q = attitude.random_quaternion((20000,), torch.Generator().manual_seed(4))
    axis = attitude.boresight(q)
    assert (torch.linalg.vector_norm(q, dim=-1) - 1).abs().max() < 1e-15
    # a uniform rotation sends +x uniformly over the sphere: each coordinate mean 0, second moment 1/3
    assert axis.mean(0).abs().max() < 0.02 and ((axis**2).mean(0) - 1 / 3).abs().max() < 0.01
