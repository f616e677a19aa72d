"""Controllers that are not learned, batched: state [N, 6] (m, m/s, float64) -> thrust [N, 3] N in the box.

The LQR of experiment 2 (docs/lab.md#the-six-experiments-table-4), toward-chief and random thrust for tests."""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from inspection.dynamics import U_MAX, cw_matrices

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


def lqr_gain() -> torch.Tensor:
    """K [3, 6] (N per m, N per m/s) of u = -K x for the CW dynamics and weights diag(LQR_Q), diag(LQR_R): a copy
    of the gain solved once, so a caller that writes to it changes no controller."""
    return _lqr_gain().clone()


@functools.cache
def _lqr_gain() -> torch.Tensor:
    A, B = cw_matrices()
    Q = torch.diag(torch.tensor(LQR_Q, dtype=torch.float64))
    R = torch.diag(torch.tensor(LQR_R, dtype=torch.float64))
    X = solve_care(A, B, Q, R)
    return torch.linalg.solve(R, B.T @ X)


def lqr_control(state: torch.Tensor) -> torch.Tensor:
    """u = clip(-K x) [N, 3] N for state [N, 6], K = ``lqr_gain()``."""
    return (-(state @ _lqr_gain().to(state).T)).clamp(-U_MAX, U_MAX)


def toward_chief_control(state: torch.Tensor) -> torch.Tensor:
    """-U_MAX p / max_i |p_i| [N, 3] N: the largest thrust in the box toward the chief (0 at p = 0)."""
    p = state[..., :3]
    scale = p.abs().amax(-1, keepdim=True)
    return torch.where(scale > 0, -U_MAX * p / scale.clamp_min(1e-300), torch.zeros_like(p))


def random_control(state: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Uniform thrust [N, 3] N in the box, of the state's batch shape and dtype."""
    u = torch.rand(state.shape[:-1] + (3,), dtype=state.dtype, device=state.device, generator=generator)
    return U_MAX * (2.0 * u - 1.0)


class ControllerPolicy(TensorDictModuleBase):
    """A ``controller`` as a torchrl policy: ``action`` [*B, 3] float32 = controller(cat(position, velocity))."""

    def __init__(self, controller=lqr_control):
        super().__init__()
        self.controller = controller
        self.in_keys = ["position", "velocity"]
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        p, v = (tensordict.get(k).to(torch.float64) for k in self.in_keys)
        state = torch.cat([p, v], -1)
        u = self.controller(state.reshape(-1, 6)).reshape(*state.shape[:-1], 3)
        tensordict.set(self.out_keys[0], u.to(torch.float32))
        return tensordict


LQRPolicy = ControllerPolicy  # its default controller is lqr_control (LQR_Q, LQR_R)
