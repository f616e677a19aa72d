"""Six degrees of freedom: quaternions, the rigid-body hold step, the body-thrust translation and the camera.

Pure, batched, float64 tensor functions (docs/dynamics.md#six-degrees-of-freedom). q ``[..., 4]`` = (x, y, z, w),
R(q): body to Hill; ω ``[..., 3]`` rad/s in body axes. A state is ``[..., 13]`` = (position m, velocity m/s in
Hill's frame; q; ω), an action ``[..., 6]`` = (thrust N, torque N·m) in body axes.
"""

from __future__ import annotations

import math

import torch

from inspection import chief, dynamics

INERTIA = 0.0573  # J, kg·m², the same about every body axis (docs/dynamics.md#six-degrees-of-freedom)
TORQUE_MAX = 0.001  # N·m, per body axis
RATE_MAX = math.radians(2.0)  # rad/s per body axis: the rate limit (a safety constraint, never a clamp)
FIELD_OF_VIEW = math.radians(60.0)  # rad, full cone angle of the camera
# The longest sub-step of the rotation, s (16 per 10 s hold; its error: docs/dynamics.md).
MAX_SUBSTEP = 0.625


def multiply(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """The Hamilton product p ⊗ q, [..., 4] (scalar last) from p, q [..., 4]."""
    pv, pw, qv, qw = p[..., :3], p[..., 3:], q[..., :3], q[..., 3:]
    vector = pw * qv + qw * pv + torch.linalg.cross(pv, qv, dim=-1)
    return torch.cat([vector, pw * qw - (pv * qv).sum(-1, keepdim=True)], -1)


def conjugate(q: torch.Tensor) -> torch.Tensor:
    """q* [..., 4]: the inverse rotation of a unit q."""
    return torch.cat([-q[..., :3], q[..., 3:]], -1)


def normalize(q: torch.Tensor) -> torch.Tensor:
    """q / ‖q‖ [..., 4], with the sign of q kept."""
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


def rotation_matrix(q: torch.Tensor) -> torch.Tensor:
    """R(q) [..., 3, 3] of a unit q [..., 4], v_hill = R v_body; exactly I at the identity."""
    x, y, z, w = q.unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(row, -1) for row in rows], -2)


def rotate(q: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
    """R(q) v [..., 3]: the body ``vector`` [..., 3] in Hill's frame."""
    return (rotation_matrix(q) @ vector.unsqueeze(-1)).squeeze(-1)


def boresight(q: torch.Tensor) -> torch.Tensor:
    """The camera's axis R(q)·[1, 0, 0] [..., 3] in Hill's frame, for q [..., 4]."""
    return rotation_matrix(q)[..., :, 0]


def _exp(half_angle: torch.Tensor) -> torch.Tensor:
    """exp of the pure quaternion ``half_angle`` [..., 3] rad: [sin|v| v/|v|, cos|v|], unit at v = 0."""
    angle = torch.linalg.vector_norm(half_angle, dim=-1, keepdim=True)
    return torch.cat([torch.sinc(angle / math.pi) * half_angle, torch.cos(angle)], -1)


def _bracket(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The commutator x ⊗ y − y ⊗ x of pure quaternions x, y [..., 3]: 2 x × y."""
    return 2.0 * torch.linalg.cross(x, y, dim=-1)


def action_box(size: int, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> torch.Tensor:
    """The env's action box [size]: ±U_MAX N of thrust, then (an attitude's) ±TORQUE_MAX N·m of torque."""
    return torch.tensor([dynamics.U_MAX] * 3 + [TORQUE_MAX] * 3, dtype=dtype, device=device)[:size]


def hill_turn(dt: float, mean_motion: float = dynamics.MEAN_MOTION, dtype: torch.dtype = torch.float64,
              device: torch.device | str | None = None) -> torch.Tensor:
    """[4]: the turn of an inertially fixed body seen from Hill's frame over ``dt`` s, −n·dt about Hill's z."""
    half = 0.5 * mean_motion * dt
    return torch.tensor([0.0, 0.0, -math.sin(half), math.cos(half)], dtype=dtype, device=device)


def rotation_step(q: torch.Tensor, rate: torch.Tensor, torque: torch.Tensor, dt: float,
                  inertia: float = INERTIA, mean_motion: float = dynamics.MEAN_MOTION,
                  substeps: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(q, ω) after ``dt`` s of ``torque`` [..., 3] N·m, used unclipped, from q [..., 4] and ω [..., 3] rad/s.

    ω(t) = ω + τ t / J exactly; q(dt) = hill_turn(dt) ⊗ q ⊗ b(dt) with ḃ = ½ b ⊗ ω(t), b(0) = 1, b by
    ``substeps`` (default ⌈dt / MAX_SUBSTEP⌉) sixth-order Magnus steps, exact for a constant ω; q renormalised.
    """
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if substeps is None:
        substeps = max(1, math.ceil(dt / MAX_SUBSTEP - 1e-9))
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    acceleration = torque / inertia
    h = dt / substeps
    # p = q* obeys p' = A(t) p with A = -ω/2 (as pure quaternions, [x, y] = 2 x × y); the Magnus series of a
    # linear A(t) = a + b (t - t_mid) to sixth order: α1 = h a, α2 = h² b (Blanes, Casas & Ros 2000). Every
    # sub-step's exponential at once, then their ordered product by pairs (log2(substeps) products).
    middle = (torch.arange(substeps, dtype=rate.dtype, device=rate.device) + 0.5) * h  # [S] s
    alpha_1 = -0.5 * h * (rate.unsqueeze(-2) + acceleration.unsqueeze(-2) * middle[:, None])  # [..., S, 3]
    alpha_2 = (-0.5 * h * h * acceleration).unsqueeze(-2)
    c12 = _bracket(alpha_1, alpha_2)
    omega = alpha_1 - c12 / 12.0 - _bracket(alpha_2, c12) / 240.0 + _bracket(alpha_1, _bracket(alpha_1, c12)) / 720.0
    turns = _exp(-omega)  # q = p*: exp(Ω) p becomes q ⊗ exp(−Ω), sub-step after sub-step to the right
    while turns.shape[-2] > 1:
        if turns.shape[-2] % 2:
            turns = torch.cat([turns, _exp(torch.zeros_like(omega[..., :1, :]))], -2)
        turns = multiply(turns[..., 0::2, :], turns[..., 1::2, :])
    q = multiply(q, turns[..., 0, :])
    q = multiply(hill_turn(dt, mean_motion, q.dtype, q.device).expand(q.shape), q)
    return normalize(q), rate + acceleration * dt


def step(state: torch.Tensor, action: torch.Tensor, dt: float, mean_motion: float = dynamics.MEAN_MOTION,
         mass: float = dynamics.MASS, inertia: float = INERTIA) -> torch.Tensor:
    """The state [..., 13] after ``dt`` s of the held ``action`` [..., 6]: refused if not finite (a ``ValueError``
    naming the rows that hold NaN or inf), clipped to the boxes; the translation ``dynamics.step`` of R(q) thrust (bit
    for bit at q = 1), the rotation ``rotation_step``.
    """
    if not torch.isfinite(action).all():
        bad = (~torch.isfinite(action)).reshape(-1, action.shape[-1]).any(-1).nonzero().squeeze(-1)[:5].tolist()
        raise ValueError(f"action must be finite; rows {bad} hold NaN or inf, the state was not advanced")
    thrust = dynamics.clip_thrust(action[..., :3].to(state.dtype))
    torque = action[..., 3:].to(state.dtype).clamp(-TORQUE_MAX, TORQUE_MAX)
    q, rate = state[..., 6:10], state[..., 10:]
    lead = state.shape[:-1]
    # contiguous as the translational env's: a strided matmul rounds differently, and the two must agree bit for bit
    translation = dynamics.step(state[..., :6].reshape(-1, 6).contiguous(), rotate(q, thrust).reshape(-1, 3), dt,
                                mean_motion, mass).reshape(*lead, 6)
    q, rate = rotation_step(q, rate, torque, dt, inertia, mean_motion)
    return torch.cat([translation, q, rate], -1)


def in_view(position: torch.Tensor, q: torch.Tensor, points: torch.Tensor,
            field_of_view: float = FIELD_OF_VIEW) -> torch.Tensor:
    """[..., P] bool: angle(boresight, point − deputy) ≤ ``field_of_view``/2; position [..., 3] m, q [..., 4],
    points [P, 3] m."""
    axis = boresight(q)  # [..., 3]
    offset = points - position.unsqueeze(-2)  # [..., P, 3]
    along = (offset * axis.unsqueeze(-2)).sum(-1)
    return along >= math.cos(0.5 * field_of_view) * torch.linalg.vector_norm(offset, dim=-1)


def random_quaternion(shape: tuple[int, ...], generator: torch.Generator | None = None,
                      dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> torch.Tensor:
    """Unit quaternions [*shape, 4] uniform on SO(3) (a normalised Gaussian 4-vector), w ≥ 0."""
    q = normalize(torch.randn(*shape, 4, generator=generator, dtype=dtype, device=device))
    return torch.where(q[..., 3:] < 0, -q, q)


def inspectable(position: torch.Tensor, q: torch.Tensor, sun_angle: torch.Tensor, points: torch.Tensor,
                illumination: bool = True, field_of_view: float = FIELD_OF_VIEW) -> torch.Tensor:
    """[..., P] bool: ``in_view`` and ``chief.inspectable``; position [..., 3] m, q [..., 4], sun_angle [..., 1]
    rad, points [P, 3] m."""
    return in_view(position, q, points, field_of_view) & chief.inspectable(position, sun_angle, points, illumination)
