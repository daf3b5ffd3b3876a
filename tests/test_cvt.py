"""The CVT grid against a sequential oracle, its k-means, its config, and every container
and protocol on it (Deep-Grid and adaptive sampling included), with checkpoints and figures."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from toy_tasks import ReadOutTask

from dgtorch.containers import load_container
from dgtorch.cvt import CVTGrid, kmeans_centroids, nearest_centroid
from dgtorch.grids import grid_from_config
from dgtorch.variants import build_loop


def oracle_cell(point: list[float], centroids: list[list[float]]) -> int:
    """One descriptor's cell, one centroid at a time: -1 outside [0, 1]^d or with a NaN,
    else the nearest centroid, the lowest id among equals."""
    if any(math.isnan(x) or not 0.0 <= x <= 1.0 for x in point):
        return -1
    best, best_distance = -1, math.inf
    for cell, centroid in enumerate(centroids):
        distance = sum((x - c) ** 2 for x, c in zip(point, centroid))
        if distance < best_distance:
            best, best_distance = cell, distance
    return best


@pytest.mark.parametrize("dim", [1, 2, 5])
def test_index_is_the_nearest_centroid_of_the_oracle(dim):
    grid = CVTGrid(40, dim, samples=2000, seed=dim)
    g = torch.Generator().manual_seed(7)
    points = torch.rand(300, dim, generator=g, dtype=torch.float64) * 1.2 - 0.1  # some outside [0, 1]^d
    points[5, 0] = float("nan")
    points[6] = grid.centroids[3]  # exactly on a centroid
    centroids = grid.centroids.tolist()
    expected = [oracle_cell(row, centroids) for row in points.tolist()]
    assert grid.index(points).tolist() == expected
    assert grid.index(points.float()).shape == (300,) and expected[5] == -1 and expected[6] == 3
    assert torch.equal(grid.index(grid.centers(dtype=torch.float64)), torch.arange(40))


def test_ties_go_to_the_lowest_id_and_blocks_do_not_change_the_answer(monkeypatch):
    centroids = torch.tensor([[0.25, 0.5], [0.75, 0.5]], dtype=torch.float64)
    assert nearest_centroid(torch.tensor([[0.5, 0.5]], dtype=torch.float64), centroids).tolist() == [0]
    grid = CVTGrid(30, 3, samples=1000, seed=1)
    points = torch.rand(500, 3, generator=torch.Generator().manual_seed(2))
    whole = grid.index(points)
    monkeypatch.setattr("dgtorch.cvt.DISTANCE_BLOCK", 64)  # 2 rows at a time
    assert torch.equal(grid.index(points), whole)


def test_kmeans_is_seeded_and_lloyd_converges():
    first, again = kmeans_centroids(20, 2, 3000, 5, 100), kmeans_centroids(20, 2, 3000, 5, 100)
    assert torch.equal(first, again)
    assert not torch.equal(first, kmeans_centroids(20, 2, 3000, 6, 100))
    assert bool(((first >= 0) & (first <= 1)).all())
    # converged: one more Lloyd step moves no centroid (each is the mean of its samples)
    points = torch.rand(3000, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    owner = nearest_centroid(points, first)
    for cell in range(20):
        assert torch.allclose(points[owner == cell].mean(dim=0), first[cell], atol=1e-9)
    # the cells end up of similar size (the point of a CVT): no cell holds 3x the mean
    assert int(torch.bincount(owner, minlength=20).max()) < 3 * 3000 / 20


def test_config_rebuilds_the_same_cells_without_kmeans(monkeypatch):
    grid = CVTGrid(25, 2, samples=500, seed=3)
    monkeypatch.setattr("dgtorch.cvt.kmeans_centroids", lambda *args: pytest.fail("k-means ran again"))
    rebuilt = grid_from_config(grid.config())
    assert isinstance(rebuilt, CVTGrid) and torch.equal(rebuilt.centroids, grid.centroids)
    points = torch.rand(200, 2, generator=torch.Generator().manual_seed(4))
    assert torch.equal(rebuilt.index(points), grid.index(points))


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="cells >= 1"):
        CVTGrid(0, 2)
    with pytest.raises(ValueError, match="samples .* at least cells"):
        CVTGrid(10, 2, samples=5)
    with pytest.raises(ValueError, match=r"centroids must have shape \(2, 2\)"):
        CVTGrid(2, 2, centroids=[[0.1, 0.2]])
    with pytest.raises(ValueError, match="inside"):
        CVTGrid(1, 2, centroids=[[0.1, 1.5]])
    with pytest.raises(ValueError, match="distinct"):
        CVTGrid(2, 1, centroids=[[0.3], [0.3]])
    with pytest.raises(ValueError, match=r"shape \(B, 2\)"):
        CVTGrid(4, 2, samples=100).index(torch.zeros(3, 3))


class CVTReadOut(ReadOutTask):
    """The read-out toy task on a CVT of its descriptor square."""

    def __init__(self):
        super().__init__()
        self.grid = CVTGrid(12, 2, samples=600, seed=0)


@pytest.mark.parametrize("variant", ["deep-grid", "map-elites", "adaptive", "adaptive-drift", "archive-sampling",
                                     "me-ls", "naive-4"])
def test_every_container_and_protocol_runs_on_it_and_checkpoints(variant):
    loop = build_loop(variant, CVTReadOut(), replications=2, batch_size=16, init_size=32, seed=1,
                      fitness_noise=0.05, descriptor_noise=0.01)
    loop.run(400)
    container = loop.container
    assert len(container) > 0 and container.num_cells == 12
    copy = load_container(container.state_dict())
    assert isinstance(copy.grid, CVTGrid) and torch.equal(copy.grid.centroids, container.grid.centroids)
    assert torch.equal(copy.store.counts, container.store.counts)


def test_a_2d_cvt_draws_its_voronoi_cells():
    from dgtorch.plots import rasterise

    grid = CVTGrid(9, 2, samples=900, seed=2)
    image = rasterise(grid, torch.arange(9, dtype=torch.float32), resolution=60)
    cells = {int(v) for v in np.unique(image[~np.isnan(image)])}
    assert cells == set(range(9))  # every Voronoi cell has pixels
