"""MapElitesGrid.add against the sequential strictly-better rule."""

import torch
from qd_oracles import map_elites_sequential

from dgtorch.containers import MapElitesGrid
from dgtorch.grids import CartesianGrid

GRID = CartesianGrid((4, 4), binning="floor")


def descriptors_of(cells):
    cells = torch.as_tensor(cells)
    return torch.stack([(cells // 4 + 0.5) / 4, (cells % 4 + 0.5) / 4], dim=1).float()


def test_batched_add_equals_sequential_including_ties_and_invalid_rows():
    g = torch.Generator().manual_seed(0)
    container = MapElitesGrid(GRID, genotype_dim=1)
    state, item = {}, 0
    for _ in range(40):
        n = int(torch.randint(1, 40, (1,), generator=g))
        cells = torch.randint(-1, 6, (n,), generator=g)  # -1: a descriptor off the grid
        fitness = torch.randint(0, 5, (n,), generator=g).float()  # few values: many ties
        fitness[torch.rand(n, generator=g) < 0.1] = float("nan")
        items = torch.arange(item, item + n).float()
        item += n
        bd = descriptors_of(cells.clamp(min=0))
        bd[cells < 0] = 2.0
        state = map_elites_sequential(state, list(zip(cells.tolist(), fitness.tolist(), items.tolist())))
        result = container.add(items[:, None], fitness, bd)
        for cell in range(16):
            if cell in state:
                assert int(container.counts[cell]) == 1
                assert container.fitness[cell, 0] == state[cell][0]
                assert container.genotypes[cell, 0, 0] == state[cell][1]  # the earliest of tied bests
            else:
                assert int(container.counts[cell]) == 0
        winners = {v[1] for v in state.values()}
        assert all((it in winners) == bool(w) for it, w in zip(items.tolist(), result.inserted))
    assert int(container.num_rejected) > 0


def test_strictly_better_only():
    container = MapElitesGrid(GRID, genotype_dim=1)
    bd = descriptors_of([3])
    container.add(torch.tensor([[1.0]]), torch.tensor([0.5]), bd)
    result = container.add(torch.tensor([[2.0]]), torch.tensor([0.5]), bd)
    assert not result.inserted[0] and container.genotypes[3, 0, 0] == 1.0
    result = container.add(torch.tensor([[3.0]]), torch.tensor([0.6]), bd)
    assert result.inserted[0] and container.genotypes[3, 0, 0] == 3.0


def test_replications_and_filled_lists():
    g = torch.Generator().manual_seed(1)
    container = MapElitesGrid(GRID, genotype_dim=2, replications=3)
    for _ in range(10):
        n = 25
        rep = torch.randint(0, 3, (n,), generator=g)
        container.add(torch.rand(n, 2, generator=g), torch.rand(n, generator=g), torch.rand(n, 2, generator=g), rep)
    filled = container.counts > 0
    assert container.num_filled.tolist() == filled.sum(dim=1).tolist()
    lists = container._filled_list[:-1].view(3, 16)
    for r in range(3):
        listed = sorted(lists[r, : int(container.num_filled[r])].tolist())
        assert listed == torch.nonzero(filled[r]).squeeze(1).tolist()
    container.load_state_dict(container.state_dict())  # the consistency checks accept it
