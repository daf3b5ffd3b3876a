import math

import pytest
import torch

from dgtorch.grids import CartesianGrid, PolarGrid, grid_from_config


def test_polar_grid_has_the_reference_rings():
    grid = PolarGrid()
    assert grid.num_cells == 10062
    assert len(grid.sectors_per_ring) == 57
    assert grid.sectors_per_ring[:4] == (3, 9, 15, 22)
    assert grid.sectors_per_ring[-2:] == (344, 350)
    expected = [int(math.floor(350 * (k + 0.5) / 56.5 + 0.5)) for k in range(57)]
    assert list(grid.sectors_per_ring) == expected


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("grid", [PolarGrid(), CartesianGrid((100, 100)), CartesianGrid((7, 5), "floor"),
                                  CartesianGrid((3, 4, 5))])
def test_centres_map_back_to_their_cells(grid, dtype):
    centres = grid.centers(dtype=dtype)
    assert centres.shape == (grid.num_cells, grid.descriptor_dim)
    assert torch.equal(grid.index(centres), torch.arange(grid.num_cells))


def test_polar_index_matches_the_formula_on_random_points():
    grid = PolarGrid()
    g = torch.Generator().manual_seed(3)
    bd = torch.rand(5000, 2, generator=g, dtype=torch.float64)
    cells = grid.index(bd).tolist()
    seg = 0.5 / 56.5
    offsets = [sum(grid.sectors_per_ring[:k]) for k in range(57)]
    for (x, y), cell in zip(bd.tolist(), cells):
        r = math.hypot(x - 0.5, y - 0.5)
        if r > 0.5:
            assert cell == -1
            continue
        t = math.atan2(y - 0.5, x - 0.5) % (2 * math.pi)
        ring = min(56, math.floor(r / seg + 0.5))
        sectors = grid.sectors_per_ring[ring]
        sector = math.floor(t * sectors / (2 * math.pi) + 0.5) % sectors
        assert cell == offsets[ring] + sector


def test_polar_invalid_descriptors():
    grid = PolarGrid()
    bd = torch.tensor([[0.5, 0.5], [1.0, 0.5], [0.0, 0.0], [float("nan"), 0.5], [0.5, 1.0001], [float("inf"), 0]])
    cells = grid.index(bd)
    assert cells[0] == 0  # centre: ring 0, sector 0
    assert cells[1] == 10062 - 350  # r = 0.5 exactly, angle 0: outer ring, sector 0
    assert cells[2:].tolist() == [-1, -1, -1, -1]


def test_cartesian_round_binning_is_the_reference_rule():
    grid = CartesianGrid((100, 100), binning="round")
    bd = torch.tensor([[0.0, 1.0], [0.5 / 99, 0.4999 / 99], [1.0, 0.0], [0.5, 0.5]], dtype=torch.float64)
    assert grid.index(bd).tolist() == [99, 100 * 1 + 0, 99 * 100, 50 * 100 + 50]  # round half up


def test_cartesian_floor_binning_and_invalid():
    grid = CartesianGrid((10, 10), binning="floor")
    bd = torch.tensor([[0.0, 0.0], [0.999, 0.05], [1.0, 1.0], [-0.01, 0.5], [0.5, float("nan")]])
    assert grid.index(bd).tolist() == [0, 90, 99, -1, -1]


def test_grid_errors():
    with pytest.raises(ValueError, match="binning"):
        CartesianGrid((10, 10), binning="ceil")
    with pytest.raises(ValueError, match="shape"):
        CartesianGrid(())
    with pytest.raises(ValueError, match=r"shape \(B, 2\)"):
        PolarGrid().index(torch.zeros(3, 3))
    with pytest.raises(TypeError, match="floating"):
        PolarGrid().index(torch.zeros(3, 2, dtype=torch.long))


def test_grid_config_round_trip():
    for grid in (PolarGrid(), CartesianGrid((4, 5), "floor")):
        rebuilt = grid_from_config(grid.config())
        assert rebuilt.config() == grid.config() and rebuilt.num_cells == grid.num_cells
    with pytest.raises(ValueError, match="unknown grid"):
        grid_from_config({"type": "hex"})
