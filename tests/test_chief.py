import math

import numpy as np
import pytest
import torch

from inspection import chief

POINTS = chief.inspection_points()
NORMALS = POINTS / 10.0


def test_ring_sizes_and_first_point():
    z = POINTS[:, 2].numpy()
    rings, sizes = [], []
    for value in z:
        if not rings or abs(value - rings[-1]) > 1e-9:
            rings.append(value)
            sizes.append(0)
        sizes[-1] += 1
    assert sizes == [3, 9, 13, 16, 17, 16, 13, 9, 3]
    assert torch.allclose(POINTS[0], torch.tensor([1.736482, 0.0, 9.848078], dtype=torch.float64), atol=1e-6)
    assert POINTS.shape == (99, 3) and POINTS.dtype == torch.float64
    assert torch.allclose(POINTS.norm(dim=-1), torch.full((99,), 10.0, dtype=torch.float64), atol=1e-12)
    # Within a ring the azimuth ascends from 0.
    phi = np.arctan2(POINTS[:3, 1].numpy(), POINTS[:3, 0].numpy()) % (2 * math.pi)
    assert np.allclose(phi, [0, 2 * math.pi / 3, 4 * math.pi / 3])


def test_deputy_on_x_at_50m_sees_exactly_the_points_facing_it():
    seen = chief.visible(torch.tensor([[50.0, 0.0, 0.0]], dtype=torch.float64), POINTS)[0]
    assert torch.equal(seen, NORMALS[:, 0] >= 0.2)
    assert 0 < seen.sum() < 99


def test_visibility_is_the_spherical_horizon_for_random_deputies():
    gen = torch.Generator().manual_seed(0)
    c = torch.randn(500, 3, generator=gen, dtype=torch.float64) * 80
    seen = chief.visible(c, POINTS)
    chat = c / c.norm(dim=-1, keepdim=True)
    expected = (chat @ NORMALS.T) >= (10.0 / c.norm(dim=-1, keepdim=True))
    margin = ((chat @ NORMALS.T) - 10.0 / c.norm(dim=-1, keepdim=True)).abs() > 1e-12
    assert torch.equal(seen[margin], expected[margin])


def test_sun_along_y_lights_the_points_above_the_threshold():
    eps = 1e-5
    threshold = -math.sqrt(2 * 10 * eps + eps**2) / (10 + eps)
    sun_angle = torch.tensor([[-math.pi / 2]], dtype=torch.float64)  # ŝ = [cos θ, -sin θ, 0] = +y
    assert torch.allclose(chief.sun_vector(sun_angle), torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64), atol=1e-15)
    deputy = torch.tensor([[30.0, 40.0, 20.0]], dtype=torch.float64)
    seen = chief.visible(deputy, POINTS)[0]
    inspected = chief.inspectable(deputy, sun_angle, POINTS, illumination=True)[0]
    assert torch.equal(inspected, seen & (NORMALS[:, 1] >= threshold))
    assert torch.equal(chief.inspectable(deputy, sun_angle, POINTS, illumination=False)[0], seen)


def ray_misses_sphere(point, normal, sun, radius=10.0, eps=1e-5):
    """Independent ray test: the ray from the lifted point toward the Sun does not enter the sphere."""
    origin = point + eps * normal
    b = float(origin @ sun)
    c = float(origin @ origin) - radius**2
    disc = b * b - c
    if disc < 0:
        return True
    t_far = -b + math.sqrt(disc)
    return t_far <= 0  # the sphere lies behind the ray


def test_lighting_agrees_with_an_independent_ray_test():
    angles = torch.linspace(0, 2 * math.pi, 37, dtype=torch.float64)[:, None]
    ours = chief.lit(angles, POINTS)
    for i, theta in enumerate(angles[:, 0].tolist()):
        sun = np.array([math.cos(theta), -math.sin(theta), 0.0])
        for j in range(99):
            p, n = POINTS[j].numpy(), NORMALS[j].numpy()
            if abs(n @ sun) < 1e-9:
                continue  # grazing: either answer is within rounding
            assert bool(ours[i, j]) == ray_misses_sphere(p, n, sun), (theta, j)


def lloyd_fixed_point(points, eligible, centers, active):
    """Each active centre is the mean of the eligible points nearest to it."""
    pts = points[eligible]
    cs = centers[active]
    d = ((pts[:, None, :] - cs[None]) ** 2).sum(-1)
    nearest = d.argmin(1)
    for k in range(cs.shape[0]):
        if (nearest == k).any():
            assert torch.allclose(cs[k], pts[nearest == k].mean(0), atol=1e-9)


def test_kmeans_returns_lloyd_fixed_points_with_k_per_env():
    gen = torch.Generator().manual_seed(1)
    eligible = torch.rand(64, 99, generator=gen) < torch.rand(64, 1, generator=gen)
    eligible[0] = False
    eligible[1] = True
    centers = torch.zeros(64, chief.MAX_CLUSTERS, 3, dtype=torch.float64)
    fresh = torch.ones(64, dtype=torch.bool)
    centers, active, _ = chief.kmeans(POINTS, eligible, centers, fresh)
    counts = eligible.sum(-1)
    assert torch.equal(active.sum(-1), (counts + 9) // 10)
    for b in range(64):
        if counts[b]:
            lloyd_fixed_point(POINTS, eligible[b], centers[b], active[b])
    direction = chief.nearest_cluster_direction(torch.full((64, 3), 40.0, dtype=torch.float64), centers, active)
    norms = direction.norm(dim=-1)
    assert torch.equal(norms[counts == 0], torch.zeros(int((counts == 0).sum()), dtype=torch.float64))
    assert torch.allclose(norms[counts > 0], torch.ones(int((counts > 0).sum()), dtype=torch.float64))
    assert counts[0] == 0 and counts[1] == 99


def test_kmeans_warm_start_keeps_converged_centres():
    eligible = torch.zeros(2, 99, dtype=torch.bool)
    eligible[:, 40:75] = True
    centers, active, _ = chief.kmeans(POINTS, eligible, torch.zeros(2, 10, 3, dtype=torch.float64), torch.ones(2, dtype=torch.bool))
    again, active2, _ = chief.kmeans(POINTS, eligible, centers.clone(), torch.zeros(2, dtype=torch.bool))
    assert torch.equal(active, active2) and torch.allclose(again, centers)


def test_cluster_direction_points_to_the_nearest_centre():
    centers = torch.zeros(1, 10, 3, dtype=torch.float64)
    centers[0, 0] = torch.tensor([0.0, 0.0, 8.0])
    centers[0, 1] = torch.tensor([8.0, 0.0, 0.0])
    active = torch.zeros(1, 10, dtype=torch.bool)
    active[0, :2] = True
    d = chief.nearest_cluster_direction(torch.tensor([[60.0, 0.0, 5.0]], dtype=torch.float64), centers, active)
    assert torch.allclose(d, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))


@pytest.mark.parametrize("position", [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
def test_inside_the_chief_nothing_is_visible(position):
    assert not chief.visible(torch.tensor([position], dtype=torch.float64), POINTS).any()
