"""Controllers that are not learned, batched: state [N, 6] (m, m/s, float64) -> thrust [N, 3] N in the box.

The LQR of experiment 2 (docs/lab.md#the-six-experiments-table-4), toward-chief and random thrust for tests."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from inspection.dynamics import MASS, MEAN_MOTION, U_MAX, cw_matrices

LQR_Q = (1.0, 1.0, 1.0, 100.0, 100.0, 100.0)
LQR_R = (1000.0, 1000.0, 1000.0)


def solve_care(A: torch.Tensor, B: torch.Tensor, Q: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Stabilizing X [n, n] of A^T X + X A - X B R^-1 B^T X + Q = 0 (float64); ValueError where the Hamiltonian
    has eigenvalues on the imaginary axis."""
    n = A.shape[0]
    S = B @ torch.linalg.solve(R, B.T)
    H = torch.cat([torch.cat([A, -S], 1), torch.cat([-Q, -A.T], 1)], 0)
    evals, evecs = torch.linalg.eig(H)
    if (evals.real.abs() < 1e-12).any():
        raise ValueError(f"Hamiltonian has eigenvalues on the imaginary axis: {evals[evals.real.abs() < 1e-12]}")
    stable = evecs[:, evals.real < 0]
    if stable.shape[1] != n:
        raise ValueError(f"expected {n} stable eigenvalues, got {stable.shape[1]}")
    X = torch.linalg.solve(stable[:n].T, stable[n:].T).T  # V2 V1^-1
    X = X.real
    return 0.5 * (X + X.T)


def lqr_gain(q: tuple[float, ...] = LQR_Q, r: tuple[float, ...] = LQR_R, mean_motion: float = MEAN_MOTION,
             mass: float = MASS) -> torch.Tensor:
    """K [3, 6] (N per m, N per m/s) of u = -K x for the CW dynamics and weights diag(q), diag(r)."""
    if len(q) != 6 or len(r) != 3 or min(q) < 0 or min(r) <= 0:
        raise ValueError(f"q must be 6 weights >= 0 and r 3 weights > 0, got q={q!r}, r={r!r}")
    A, B = cw_matrices(mean_motion, mass)
    Q = torch.diag(torch.tensor(q, dtype=torch.float64))
    R = torch.diag(torch.tensor(r, dtype=torch.float64))
    X = solve_care(A, B, Q, R)
    return torch.linalg.solve(R, B.T @ X)


_DEFAULT_GAIN: torch.Tensor | None = None


def lqr_control(state: torch.Tensor, gain: torch.Tensor | None = None, u_max: float = U_MAX) -> torch.Tensor:
    """u = clip(-K x) [N, 3] N for state [N, 6]; ``gain`` [3, 6], default ``lqr_gain()``."""
    global _DEFAULT_GAIN
    if gain is None:
        if _DEFAULT_GAIN is None:
            _DEFAULT_GAIN = lqr_gain()
        gain = _DEFAULT_GAIN
    return (-(state @ gain.to(state).T)).clamp(-u_max, u_max)


def toward_chief_control(state: torch.Tensor, u_max: float = U_MAX) -> torch.Tensor:
    """-u_max p / max_i |p_i| [N, 3] N: the largest thrust in the box toward the chief (0 at p = 0)."""
    p = state[..., :3]
    scale = p.abs().amax(-1, keepdim=True)
    return torch.where(scale > 0, -u_max * p / scale.clamp_min(1e-300), torch.zeros_like(p))


def random_control(state: torch.Tensor, generator: torch.Generator | None = None, u_max: float = U_MAX) -> torch.Tensor:
    """Uniform thrust [N, 3] N in the box, of the state's batch shape and dtype."""
    u = torch.rand(state.shape[:-1] + (3,), dtype=state.dtype, device=state.device, generator=generator)
    return u_max * (2.0 * u - 1.0)


class ControllerPolicy(TensorDictModuleBase):
    """A ``controller`` as a torchrl policy: ``action_key`` = controller(cat(position, velocity)), ``action_dtype``."""

    def __init__(self, controller=lqr_control, position_key: str = "position", velocity_key: str = "velocity",
                 action_key: str = "action", action_dtype: torch.dtype = torch.float32):
        super().__init__()
        self.controller = controller
        self.in_keys = [position_key, velocity_key]
        self.out_keys = [action_key]
        self.action_dtype = action_dtype

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        p, v = (tensordict.get(k).to(torch.float64) for k in self.in_keys)
        state = torch.cat([p, v], -1)
        u = self.controller(state.reshape(-1, 6)).reshape(*state.shape[:-1], 3)
        tensordict.set(self.out_keys[0], u.to(self.action_dtype))
        return tensordict


class LQRPolicy(ControllerPolicy):
    """``ControllerPolicy`` of :func:`lqr_control` (``LQR_Q``, ``LQR_R``)."""

    def __init__(self, **kwargs):
        super().__init__(controller=lqr_control, **kwargs)
