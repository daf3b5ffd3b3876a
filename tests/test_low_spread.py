"""MAP-Elites Low-Spread (ME-LS): the grid's rule against the sequential oracle, the
sampling protocol's cell, fitness, spread and counts against plain Python, and the variant
in the loop."""

import itertools
import math

import pytest
import torch
from qd_oracles import low_spread_sequential, most_frequent_smallest

from dgtorch.containers import LowSpreadGrid, load_container
from dgtorch.grids import CartesianGrid
from dgtorch.noise import NoisyEvaluator
from dgtorch.protocols import LowSpreadSampling, mean_pairwise_distance, most_frequent
from dgtorch.task import Evaluation
from dgtorch.variants import build_loop, variant_spec
from tasks.rastrigin import RastriginTask

GRID = CartesianGrid((4, 4), binning="floor")


def centres(cells):
    cells = torch.as_tensor(cells)
    return torch.stack([(cells // 4 + 0.5) / 4, (cells % 4 + 0.5) / 4], dim=1).float()


@pytest.mark.parametrize("replications", [None, 2])
def test_add_equals_the_sequential_rule(replications):
    add_against_the_oracle(replications)


def add_against_the_oracle(replications, device="cpu"):
    """60 batches of rows meeting in few cells, with ties and invalid rows, into a grid on
    ``device``; after each, the grid and the add's flags against the sequential rule."""
    g = torch.Generator().manual_seed(0)
    container = LowSpreadGrid(GRID, genotype_dim=1, replications=replications, device=device)
    r = replications or 1
    states, item, entered_any, overtaken = [{} for _ in range(r)], 0, 0, 0
    for batch in range(60):
        n = int(torch.randint(1, 30, (1,), generator=g))
        cells = torch.randint(-1, 3, (n,), generator=g)  # few cells: many rows meet in one
        fitness = torch.randint(0, 6, (n,), generator=g).float() + batch  # ties; later rows can win
        spread = torch.randint(1, 5, (n,), generator=g).float() * 0.9 ** batch  # ties; later rows can win
        fitness[torch.rand(n, generator=g) < 0.05] = float("nan")
        spread[torch.rand(n, generator=g) < 0.05] = float("inf")
        rep = torch.randint(0, r, (n,), generator=g)
        items = torch.arange(item, item + n).float()
        item += n
        descriptors = centres(cells.clamp(min=0))
        descriptors[cells < 0] = 2.0
        result = container.add(items[:, None].to(device), fitness.to(device), descriptors.to(device),
                               None if replications is None else rep.to(device), spread=spread.to(device))
        entered = [False] * n
        for k in range(r):
            rows = [i for i in range(n) if int(rep[i]) == k]
            states[k], flags = low_spread_sequential(states[k], [(int(cells[i]), float(fitness[i]), float(spread[i]),
                                                                  float(items[i])) for i in rows])
            for i, flag in zip(rows, flags):
                entered[i] = flag
        assert result.inserted.tolist() == entered
        entered_any += sum(entered)
        overtaken += int((result.inserted & ~result.survived).sum())  # beaten later in the batch
        for k in range(r):
            counts = container.counts if replications is None else container.counts[k]
            fit = container.fitness if replications is None else container.fitness[k]
            spreads = container.spread if replications is None else container.spread[k]
            genes = container.genotypes if replications is None else container.genotypes[k]
            for cell in range(16):
                if cell in states[k]:
                    f, s, it = states[k][cell]
                    assert (int(counts[cell]), fit[cell, 0].item(), spreads[cell, 0].item(), genes[cell, 0, 0].item()) \
                        == (1, f, s, it), (k, cell)
                else:
                    assert int(counts[cell]) == 0 and math.isinf(spreads[cell, 0].item())
        survivors = {st[2] for state in states for st in state.values()}
        assert result.survived.tolist() == [float(v) in survivors for v in items]
    assert entered_any > 40 and overtaken >= 5 and int(container.num_rejected.sum()) > 0


def test_the_rule_needs_a_spread_and_checks_it():
    container = LowSpreadGrid(GRID, genotype_dim=1)
    with pytest.raises(TypeError, match="LowSpreadSampling"):
        container.add(torch.zeros(2, 1), torch.zeros(2), centres([0, 1]))
    with pytest.raises(ValueError, match=r"spread must be a floating tensor of shape \(2,\)"):
        container.add(torch.zeros(2, 1), torch.zeros(2), centres([0, 1]), spread=torch.zeros(3))


def test_state_round_trips_and_is_checked():
    container = LowSpreadGrid(GRID, genotype_dim=2, replications=2)
    container.add(torch.rand(6, 2), torch.rand(6), centres([0, 1, 2, 3, 4, 5]), torch.tensor([0, 1] * 3),
                  spread=torch.rand(6))
    state = container.state_dict()
    again = load_container(state)
    assert isinstance(again, LowSpreadGrid)
    assert torch.equal(again.spread, container.spread) and torch.equal(again.counts, container.counts)
    assert "spread" in container.data() and len(list(container)) == 6
    assert next(iter(container)).spread == pytest.approx(float(container.data()["spread"][0]))
    state["tensors"]["spread"][0] = -1.0
    with pytest.raises(ValueError, match="spread"):
        LowSpreadGrid(GRID, genotype_dim=2, replications=2).load_state_dict(state)


def test_most_frequent_and_mean_pairwise_distance_match_plain_python():
    g = torch.Generator().manual_seed(1)
    values = torch.randint(-1, 4, (500, 7), generator=g)
    assert most_frequent(values).tolist() == [most_frequent_smallest(row) for row in values.tolist()]
    points = torch.rand(50, 6, 3, generator=g, dtype=torch.float64)
    expected = [sum(math.dist(a, b) for a, b in itertools.combinations(row, 2)) / 15 for row in points.tolist()]
    torch.testing.assert_close(mean_pairwise_distance(points), torch.tensor(expected, dtype=torch.float64))
    assert mean_pairwise_distance(points[:, :1]).tolist() == [0.0] * 50


class Scripted:
    """A task whose k-th sample of a genotype is written in it: each genotype holds, per
    sample, a descriptor (x, y) and a fitness; sample k is picked by the call number."""

    name, genotype_dim, descriptor_dim, fitness_range = "scripted", 9, 2, (0.0, 1.0)

    def __init__(self):
        self.grid = GRID

    def phenotype(self, genotypes):
        return genotypes

    def evaluate(self, x):
        samples = 3
        k = torch.arange(x.shape[0]) // (x.shape[0] // samples)  # sample-major batches
        columns = x.view(x.shape[0], samples, 3)[torch.arange(x.shape[0]), k]
        return Evaluation(columns[:, 2].clone(), columns[:, :2].clone(), columns[:, 2] >= 0)


def test_the_protocol_takes_the_mode_cell_mean_fitness_and_spread():
    g = torch.Generator().manual_seed(2)
    genotypes = torch.rand(40, 3, 3, generator=g)
    genotypes[:5, 1, 2] = -1.0  # one invalid sample invalidates the row
    container = LowSpreadGrid(GRID, genotype_dim=9)
    evaluator = NoisyEvaluator(Scripted(), 0.0, 0.0)
    spent = LowSpreadSampling(3)(container, genotypes.view(40, 9), torch.zeros(40, dtype=torch.long), evaluator)
    assert spent.tolist() == [120]
    arrivals = []
    for i, row in enumerate(genotypes.tolist()):
        cells = [int(GRID.index(torch.tensor([s[:2]]))[0]) for s in row]
        valid = all(s[2] >= 0 for s in row)
        spread = sum(math.dist(a[:2], b[:2]) for a, b in itertools.combinations(row, 2)) / 3
        arrivals.append((most_frequent_smallest(cells) if valid else -1, sum(s[2] for s in row) / 3, spread, i))
    state, _ = low_spread_sequential({}, arrivals)
    assert int(container.counts.sum()) == len(state) > 5
    for cell, (fitness, spread, item) in state.items():
        assert container.fitness[cell, 0].item() == pytest.approx(fitness, abs=1e-6)
        assert container.spread[cell, 0].item() == pytest.approx(spread, abs=1e-6)
        assert torch.equal(container.genotypes[cell, 0], genotypes.view(40, 9)[item])
        assert torch.equal(container.descriptors[cell, 0], GRID.centers()[cell])  # the cell's centre


def test_variants_in_the_loop_count_their_samples():
    assert variant_spec("me-ls").samples == 32 and variant_spec("me-ls-8").samples == 8
    assert variant_spec("deep-grid-sampling").samples == 8 and variant_spec("deep-grid-sampling").depth == 32
    with pytest.raises(ValueError, match="naive-N"):
        variant_spec("naive")
    for algo, per_offspring in (("me-ls-4", 4), ("deep-grid-sampling-3", 3)):
        loop = build_loop(algo, RastriginTask(), replications=2, seed=0, batch_size=20, init_size=40)
        loop.initialise()
        for _ in range(5):
            loop.step()
        assert loop.evaluations.tolist() == [(40 + 5 * 20) * per_offspring] * 2
        assert loop.protocol.config()["samples"] == per_offspring
    assert build_loop("deep-grid-sampling", RastriginTask()).container.kind == "deep-grid"
