"""The filter's robust margin: the worst-case state of an estimate under a bounded error.

Zero margins return the state bit for bit (docs/filter.md, "Robust margin")."""

from __future__ import annotations

import torch

ROBUST_SIGMAS = 3.0  # the margin's default width where it reads an estimate's sigma, in multiples of it
_INSIDE = 1e-3  # m: where the margin swallows the whole distance, p' stays this far out along p_hat


def worst_case_state(state: torch.Tensor, position_margin: torch.Tensor | float,
                     velocity_margin: torch.Tensor | float = 0.0) -> torch.Tensor:
    """The worst-case state [N, 6] of estimates ``state`` [N, 6] (m, m/s) under margins ≥ 0 (m, m/s;
    floats, [N] or [N, 1])."""
    position_margin = torch.as_tensor(position_margin, dtype=state.dtype, device=state.device).reshape(-1, 1)
    velocity_margin = torch.as_tensor(velocity_margin, dtype=state.dtype, device=state.device).reshape(-1, 1)
    if bool((position_margin < 0).any()) or bool((velocity_margin < 0).any()) \
            or not bool(torch.isfinite(position_margin).all() and torch.isfinite(velocity_margin).all()):
        raise ValueError("robust margins must be finite and >= 0, got position "
                         f"{position_margin.flatten()[:4].tolist()}, velocity {velocity_margin.flatten()[:4].tolist()}")
    p, v = state[:, :3], state[:, 3:]
    d = torch.linalg.vector_norm(p, dim=-1, keepdim=True)
    direction = p / d.clamp_min(1e-12)
    shifted = (d - position_margin).clamp_min(_INSIDE)
    # where a margin is zero its part of the state passes bit for bit (direction * d is not p to the last bit)
    p_worst = torch.where(position_margin == 0, p, direction * shifted)
    v_worst = torch.where(velocity_margin == 0, v, v - velocity_margin * direction)
    return torch.cat([p_worst, v_worst], -1)


def checked_options(position_margin, velocity_margin, std_key, sigmas) -> tuple[tuple[float, float], str | None, float]:
    """The transform's robust options, checked: ``((δ_p, δ_v), std_key, sigmas)``."""
    for name, value in (("robust_position_margin", position_margin), ("robust_velocity_margin", velocity_margin),
                        ("robust_sigmas", sigmas)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0 <= value < float("inf")):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    if std_key is not None and not isinstance(std_key, (str, tuple)):
        raise ValueError(f"robust_std_key must be a tensordict key (str) or None, got {std_key!r}")
    return (float(position_margin), float(velocity_margin)), std_key, float(sigmas)


def margins(shape: torch.Size, fixed: tuple[float, float], std: torch.Tensor | None, sigmas: float,
            device=None) -> torch.Tensor:
    """The margins [*shape, 2] (m, m/s): ``fixed`` plus ``sigmas`` times the 1σ ``std`` [*shape, 2] if given."""
    out = torch.tensor(fixed, dtype=torch.float64, device=device).expand(*shape, 2)
    return out if std is None else out + sigmas * std.to(torch.float64).reshape(*shape, 2)
