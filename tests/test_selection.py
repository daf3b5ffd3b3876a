"""Selectors: uniform filled cells and in-cell rules against their exact probabilities."""

import pytest
import torch
from qd_oracles import roulette_probabilities
from scipy import stats

from dgtorch.containers import DeepGrid, MapElitesGrid
from dgtorch.grids import CartesianGrid
from dgtorch.selection import (
    EliteSelector,
    RouletteSelector,
    UniformSelector,
    best_slots,
    make_selector,
    roulette_slots,
    uniform_filled_cells,
)

NAN = float("nan")


@pytest.mark.parametrize("method", ["inverse-cdf", "multinomial"])
@pytest.mark.parametrize("fitness", [
    [0.1, 0.5, 0.3, 0.9, -0.2],
    [2.0, 2.0, 2.0, 2.0, 2.0],  # all equal: uniform
    [0.3, 0.7],  # two members: the worst is never drawn
    [-5.0, 1e-6, 3.0, 3.0],
])
def test_roulette_frequencies_match_the_probabilities(method, fitness):
    depth = 6
    n = 60000
    rows = torch.full((n, depth), NAN)
    rows[:, : len(fitness)] = torch.tensor(fitness)
    counts = torch.full((n,), len(fitness))
    g = torch.Generator().manual_seed(len(fitness))
    slots = roulette_slots(rows, counts, g, method)
    observed = torch.bincount(slots, minlength=depth).tolist()
    expected = roulette_probabilities(fitness)
    assert sum(observed[len(fitness):]) == 0  # empty slots never drawn
    support = [i for i, p in enumerate(expected) if p > 0]
    assert all(observed[i] == 0 for i, p in enumerate(expected) if p == 0)  # worst: probability 0
    if len(support) == 1:
        assert observed[support[0]] == n
        return
    p = stats.chisquare([observed[i] for i in support], [expected[i] * n for i in support]).pvalue
    assert p > 1e-3


@pytest.mark.parametrize("method", ["inverse-cdf", "multinomial"])
def test_roulette_single_member_and_empty_cells(method):
    rows = torch.tensor([[0.4, NAN, NAN], [NAN, NAN, NAN]]).repeat(100, 1)
    counts = torch.tensor([1, 0]).repeat(100)
    slots = roulette_slots(rows, counts, torch.Generator().manual_seed(0), method)
    assert (slots == 0).all()


def test_containers_keep_empty_slots_at_nan():
    # roulette_slots relies on it: the slots past a cell's count are NaN.
    grid = CartesianGrid((2, 2), binning="floor")
    g = torch.Generator().manual_seed(0)
    container = DeepGrid(grid, depth=4, genotype_dim=1)
    for _ in range(20):
        container.add(torch.rand(3, 1, generator=g), torch.rand(3, generator=g), torch.rand(3, 2, generator=g),
                      generator=g)
        occupied = container.occupied()
        assert torch.isnan(container.fitness[~occupied]).all()
        assert torch.isfinite(container.fitness[occupied]).all()


def test_best_slots_prefers_the_lowest_slot_on_ties():
    rows = torch.tensor([[0.1, 0.9, 0.9, 5.0]])
    assert best_slots(rows, torch.tensor([3])).item() == 1


def test_uniform_filled_cells_is_uniform_over_filled_cells():
    counts = torch.zeros(2, 50, dtype=torch.long)
    filled = [3, 7, 8, 20, 49]
    counts[0, filled] = torch.tensor([1, 5, 2, 1, 3])
    n = 50000
    cells, valid = uniform_filled_cells(counts, n, torch.Generator().manual_seed(0))
    assert valid[:n].all() and not valid[n:].any()  # replication 1 is empty
    hist = torch.bincount(cells[:n], minlength=50)
    assert set(torch.nonzero(hist).squeeze(1).tolist()) == set(filled)
    assert stats.chisquare(hist[filled].tolist()).pvalue > 1e-3


def test_container_filled_list_draws_uniformly():
    grid = CartesianGrid((10, 10), binning="floor")
    container = DeepGrid(grid, depth=3, genotype_dim=1)
    g = torch.Generator().manual_seed(1)
    bd = torch.rand(40, 2, generator=g) * torch.tensor([0.3, 1.0])  # 30 cells reachable
    for _ in range(3):  # cells hit several times: some fuller than others
        container.add(torch.rand(40, 1, generator=g), torch.rand(40, generator=g), bd, generator=g)
    n = 60000
    cells, valid = container.random_filled_cells(n, g)
    filled = torch.nonzero(container.counts > 0).squeeze(1)
    hist = torch.bincount(cells, minlength=100)
    assert valid.all() and set(torch.nonzero(hist).squeeze(1).tolist()) == set(filled.tolist())
    assert stats.chisquare(hist[filled].tolist()).pvalue > 1e-3


def test_selectors_on_containers():
    grid = CartesianGrid((2, 2), binning="floor")
    g = torch.Generator().manual_seed(2)
    deep = DeepGrid(grid, depth=3, genotype_dim=1, replications=2)
    bd = torch.tensor([[0.1, 0.1]] * 3)
    deep.add(torch.tensor([[1.0], [2.0], [3.0]]), torch.tensor([0.0, 1.0, 3.0]), bd,
             torch.zeros(3, dtype=torch.long), generator=g)
    selection = RouletteSelector()(deep, 4000, g)
    assert selection.genotypes.shape == (8000, 1)
    assert selection.valid[:4000].all() and not selection.valid[4000:].any()
    assert (selection.genotypes[4000:] == 0).all()
    assert selection.replication.tolist() == [0] * 4000 + [1] * 4000
    first = selection.genotypes[:4000, 0]
    assert (first != 1.0).all()  # worst member: probability 0
    frac = (first == 3.0).float().mean().item()
    assert abs(frac - 0.75) < 0.03
    assert (EliteSelector()(deep, 10, g).genotypes[:10, 0] == 3.0).all()
    uniform = UniformSelector()(deep, 6000, g).genotypes[:6000, 0]
    assert stats.chisquare(torch.bincount(uniform.long())[1:].tolist()).pvalue > 1e-3
    elites = MapElitesGrid(grid, genotype_dim=1)
    elites.add(torch.tensor([[5.0]]), torch.tensor([0.2]), torch.tensor([[0.9, 0.9]]))
    assert (elites.sample(5, g).genotypes == 5.0).all()


def test_selector_errors():
    with pytest.raises(ValueError, match="unknown selector"):
        make_selector("tournament")
    with pytest.raises(ValueError, match="roulette method"):
        RouletteSelector("alias")


@pytest.mark.parametrize("method", ["inverse-cdf", "multinomial"])
def test_many_draws_per_cell_match_the_probabilities(method):
    fitness = [[0.1, 0.5, 0.3, 0.9], [1.0, 1.0, NAN, NAN]]
    rows, counts = torch.tensor(fitness), torch.tensor([4, 2])
    slots = roulette_slots(rows, counts, torch.Generator().manual_seed(9), method, draws=40000)
    assert slots.shape == (2, 40000)
    first = torch.bincount(slots[0], minlength=4).tolist()
    expected = roulette_probabilities(fitness[0])
    assert first[0] == 0
    assert stats.chisquare(first[1:], [p * 40000 for p in expected[1:]]).pvalue > 1e-3
    second = torch.bincount(slots[1], minlength=4).tolist()
    assert second[2:] == [0, 0] and stats.chisquare(second[:2]).pvalue > 1e-3
    elite = EliteSelector().in_cell_draws(rows, counts, 5)
    assert elite.tolist() == [[3] * 5, [0] * 5]
    uniform = UniformSelector().in_cell_draws(rows, counts, 30000, torch.Generator().manual_seed(1))
    assert stats.chisquare(torch.bincount(uniform[0], minlength=4).tolist()).pvalue > 1e-3
