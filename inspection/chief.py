"""The chief: its 99 inspection points, the visibility and lighting tests, the k-means sensor.

Pure, batched tensor functions (docs/chief.md); positions in Hill's frame, m, chief at the origin.
"""

from __future__ import annotations

import functools
import math

import torch

CHIEF_RADIUS = 10.0  # r, m: the sphere the points lie on
NUM_POINTS = 99
LIGHT_EPSILON = 1e-5  # m: the reference lifts a point this far along its normal before its Sun ray test
MAX_KMEANS_ITERATIONS = 50
MAX_CLUSTERS = math.ceil(NUM_POINTS / 10)  # k = ceil(N_pts / 10) is at most 10


@functools.cache
def _points_cached() -> torch.Tensor:
    # Deserno's equal-area construction asked for 100 points (it returns 99).
    area = 4.0 * math.pi / 100
    d = math.sqrt(area)
    rings = round(math.pi / d)
    d_theta = math.pi / rings
    d_phi = area / d_theta
    points = []
    for m in range(rings):
        theta = math.pi * (m + 0.5) / rings
        count = round(2.0 * math.pi * math.sin(theta) / d_phi)
        for k in range(count):
            phi = 2.0 * math.pi * k / count
            points.append([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)])
    return CHIEF_RADIUS * torch.tensor(points, dtype=torch.float64)


def inspection_points(device: torch.device | str | None = None) -> torch.Tensor:
    """[99, 3] float64 m, ring by ring from +z down, azimuth ascending (docs/chief.md#the-99-inspection-points)."""
    return _points_cached().to(device=device)


def sun_vector(sun_angle: torch.Tensor) -> torch.Tensor:
    """ŝ [..., 3] (docs/dynamics.md#the-sun) for ``sun_angle`` [..., 1] rad."""
    return torch.cat([torch.cos(sun_angle), -torch.sin(sun_angle), torch.zeros_like(sun_angle)], dim=-1)


def visible(position: torch.Tensor, points: torch.Tensor, radius: float = CHIEF_RADIUS) -> torch.Tensor:
    """n̂·c ≥ r (docs/chief.md#visibility): position [..., 3] m, points [P, 3] m → [..., P] bool."""
    return position @ (points / radius).T >= radius


def lit(sun_angle: torch.Tensor, points: torch.Tensor, radius: float = CHIEF_RADIUS) -> torch.Tensor:
    """The lit points (docs/chief.md#lighting): sun_angle [..., 1] rad, points [P, 3] m → [..., P] bool."""
    eps = LIGHT_EPSILON
    threshold = -math.sqrt(2.0 * radius * eps + eps * eps) / (radius + eps)
    return sun_vector(sun_angle) @ (points / radius).T >= threshold


def inspectable(position: torch.Tensor, sun_angle: torch.Tensor, points: torch.Tensor, illumination: bool = True,
                radius: float = CHIEF_RADIUS) -> torch.Tensor:
    """Visible (and lit): ``position`` [..., 3] m, ``sun_angle`` [..., 1] rad → [..., P] bool."""
    seen = visible(position, points, radius)
    return seen & lit(sun_angle, points, radius) if illumination else seen


def point_weights(priority: torch.Tensor, points: torch.Tensor, half_weighted: bool = False) -> torch.Tensor:
    """Weights [..., P] summing to 1 for unit ``priority`` [..., 3], ``points`` [P, 3] m (docs/tasks.md)."""
    cosine = (priority @ (points / points.norm(dim=-1, keepdim=True)).T).clamp(-1.0, 1.0)
    weight = 1.0 - torch.arccos(cosine) / math.pi
    if half_weighted:
        weight = torch.where(cosine < 0, torch.zeros_like(weight), weight)
    return weight / weight.sum(-1, keepdim=True)


def _spread_seeds(eligible: torch.Tensor, slots: int) -> torch.Tensor:
    """The seeds: indices [B, slots] of eligible points at evenly spaced ranks (rank 0 past k)."""
    count = eligible.sum(-1, keepdim=True)  # [B, 1]
    k = torch.div(count + 9, 10, rounding_mode="floor").clamp_min(1)
    j = torch.arange(slots, device=eligible.device)
    rank = torch.where(j < k, torch.div(j * count, k, rounding_mode="floor"), torch.zeros_like(j))
    running = eligible.long().cumsum(-1)  # [B, P]
    return torch.searchsorted(running, rank + 1).clamp_max(eligible.shape[-1] - 1)


def kmeans(points: torch.Tensor, eligible: torch.Tensor, centers: torch.Tensor, fresh: torch.Tensor,
           settled: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched Lloyd k-means (docs/chief.md#the-cluster-sensor-ups): points [P, 3] m, eligible [B, P], warm-start
    ``centers`` [B, K, 3], ``fresh`` [B] (seed anew), ``settled`` [B] (kept as is) -> (centers [B, K, 3] m,
    active [B, K], settled [B]); nothing eligible: zeros."""
    slots = centers.shape[1]
    count = eligible.sum(-1, keepdim=True)
    k = torch.div(count + 9, 10, rounding_mode="floor")  # [B, 1]; 0 when nothing is eligible
    active = torch.arange(slots, device=points.device) < k  # [B, K]
    skip = (count.squeeze(-1) == 0) if settled is None else (settled & ~fresh) | (count.squeeze(-1) == 0)
    todo = (~skip).nonzero().squeeze(-1)
    out_settled = skip.clone()
    previous = centers
    centers = torch.where(active.unsqueeze(-1), centers, torch.zeros_like(centers))
    if todo.numel() == 0:
        return centers, active, out_settled

    c_all, el, act = previous[todo], eligible[todo], active[todo]
    previous_k = (c_all.abs().sum(-1) > 0).sum(-1, keepdim=True)
    previous_k = torch.where(fresh[todo].unsqueeze(-1), torch.zeros_like(previous_k), previous_k)
    seeds = points[_spread_seeds(el, slots)]  # [b, K, 3]
    reseed = (torch.arange(slots, device=points.device) >= previous_k) & act
    c = torch.where(reseed.unsqueeze(-1), seeds, c_all)
    c = torch.where(act.unsqueeze(-1), c, torch.zeros_like(c))
    centers = centers.index_put((todo,), c)

    # ‖p − c‖² = r² − 2 p·c + ‖c‖² with every ‖p‖ = r: the constant drops out of the argmin.
    w = el.to(points.dtype)  # [b, P]
    wp = w.unsqueeze(-1) * points  # [b, P, 3]
    for _ in range(MAX_KMEANS_ITERATIONS):
        norm = torch.where(act, (c * c).sum(-1), math.inf)
        new = (norm.unsqueeze(-2) - 2.0 * points @ c.transpose(-1, -2)).argmin(-1)  # [b, P]
        size = torch.zeros_like(norm).scatter_add_(1, new, w)  # [b, K]
        total = torch.zeros_like(c).scatter_add_(1, new.unsqueeze(-1).expand(-1, -1, 3), wp)
        moved = torch.where((size > 0).unsqueeze(-1), total / size.clamp_min(1.0).unsqueeze(-1), c)
        step = (moved - c).abs().flatten(1).amax(-1)
        c = moved
        go_on = step > 1e-12
        if not bool(go_on.all()):
            stop = ~go_on
            centers = centers.index_put((todo[stop],), c[stop])
            out_settled = out_settled.index_put((todo[stop],), step[stop] == 0)
            todo, c, w, wp, act = todo[go_on], c[go_on], w[go_on], wp[go_on], act[go_on]
            if todo.numel() == 0:
                break
    else:
        centers = centers.index_put((todo,), c)
    return centers, active, out_settled


def nearest_cluster_direction(position: torch.Tensor, centers: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """Unit vector [B, 3] toward the ``active`` [B, K] centre [B, K, 3] m nearest ``position`` [B, 3] m; 0 if none."""
    distance = (centers - position.unsqueeze(-2)).norm(dim=-1).masked_fill(~active, math.inf)
    best = distance.argmin(-1)
    center = centers[torch.arange(centers.shape[0], device=centers.device), best]
    direction = center / center.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(active.any(-1, keepdim=True), direction, torch.zeros_like(direction))
