"""Metrics on hand-built containers whose answers are known."""

import pytest
import torch

from dgtorch.containers import DeepGrid, MapElitesGrid
from dgtorch.metrics import all_metrics, corrected_container, estimate_cells, raw_metrics
from dgtorch.noise import NoisyEvaluator
from dgtorch.selection import EliteSelector, RouletteSelector
from toy_tasks import ReadOutTask

TASK = ReadOutTask()
CENTRE = {c: ((c // 4 + 0.5) / 4, (c % 4 + 0.5) / 4) for c in range(16)}


def place(container, stored_cell, genotypes, fitness, replication=None):
    """Put members into ``stored_cell`` (as a noisy descriptor would), whatever their genotype says."""
    n = len(fitness)
    bd = torch.tensor([CENTRE[stored_cell]] * n)
    rep = None if replication is None else torch.full((n,), replication)
    container.add(torch.tensor(genotypes), torch.tensor(fitness), bd, rep, generator=torch.Generator())


def build(container_cls, **kwargs):
    container = container_cls(TASK.grid, genotype_dim=3, **kwargs)
    a, b, c = CENTRE[0], CENTRE[10], CENTRE[10]
    if container.depth > 1:
        # cell 0: its worse member is never drawn by the roulette, the better one scores 0.4
        place(container, 0, [[*a, 0.1], [*a, 0.4]], [0.2, 0.5])
    else:
        place(container, 0, [[*a, 0.4]], [0.5])
    place(container, 5, [[*b, 0.9]], [0.95])  # stored in 5, truly in 10 with quality 0.9
    place(container, 10, [[*c, 0.6]], [0.7])  # truly in 10 with quality 0.6
    place(container, 15, [[*CENTRE[15], -1.0]], [0.3])  # invalid on re-evaluation (dead)
    return container


@pytest.mark.parametrize("cls,selector", [(DeepGrid, RouletteSelector()), (MapElitesGrid, EliteSelector())])
def test_corrected_metrics_on_a_known_container(cls, selector):
    container = build(cls, depth=3) if cls is DeepGrid else build(cls)
    evaluator = NoisyEvaluator(TASK, 0.0, 0.0)
    metrics = all_metrics(container, selector, evaluator, n_repeat=20, generator=torch.Generator().manual_seed(0))
    assert metrics["correct_bd"].tolist() == [2]  # cells 0 and 10 stay; 5 moves; 15 is dropped
    assert metrics["corrected_size"].tolist() == [2]  # cells 0 and 10
    assert metrics["corrected_quality"].item() == pytest.approx(0.4 + 0.9)  # 10 keeps the best arrival
    assert metrics["coverage"].item() == pytest.approx(4 / 16)
    assert metrics["max_fitness"].item() == pytest.approx(0.95)
    best_sum = (0.5 if cls is DeepGrid else 0.5) + 0.95 + 0.7 + 0.3
    assert metrics["qd_score"].item() == pytest.approx(best_sum)
    estimates = estimate_cells(container, selector, evaluator, 5, torch.Generator().manual_seed(1))
    grid = corrected_container(container, estimates)
    assert grid.shape == (1, 16)
    assert grid[0, 0].item() == pytest.approx(0.4) and grid[0, 10].item() == pytest.approx(0.9)
    assert torch.isnan(grid[0, 5]) and torch.isnan(grid[0, 15])


def test_deep_grid_cell_estimates_average_the_roulette_draws():
    container = DeepGrid(TASK.grid, 4, genotype_dim=3)
    a = CENTRE[3]
    # stored fitness 0, 1, 3 -> roulette probabilities 0, 1/4, 3/4 on true qualities 0.2, 0.4, 0.8
    place(container, 3, [[*a, 0.2], [*a, 0.4], [*a, 0.8]], [0.0, 1.0, 3.0])
    estimates = estimate_cells(container, RouletteSelector(), NoisyEvaluator(TASK, 0.0, 0.0), n_repeat=20000,
                               generator=torch.Generator().manual_seed(2))
    assert estimates.quality.item() == pytest.approx(0.25 * 0.4 + 0.75 * 0.8, abs=0.005)


def test_noisy_re_evaluation_moves_borderline_cells():
    container = MapElitesGrid(TASK.grid, genotype_dim=3)
    place(container, 0, [[0.249, 0.1, 0.5]], [0.5])  # right at the border with cell 4
    evaluator = NoisyEvaluator(TASK, 0.05, 0.01)
    estimates = estimate_cells(container, EliteSelector(), evaluator, 50, torch.Generator().manual_seed(3))
    # the mean of 50 noisy descriptors has std 0.01 / sqrt(50): it lands on either side
    assert estimates.corrected_cells.item() in (0, 4)
    assert estimates.quality.item() == pytest.approx(0.5, abs=4 * 0.05 / 50 ** 0.5)


def test_metrics_per_replication():
    container = DeepGrid(TASK.grid, 2, genotype_dim=3, replications=3)
    place(container, 0, [[*CENTRE[0], 0.3]], [0.3], replication=0)
    place(container, 6, [[*CENTRE[6], 0.8]], [0.8], replication=2)
    place(container, 7, [[*CENTRE[6], 0.5]], [0.5], replication=2)
    metrics = all_metrics(container, RouletteSelector(), NoisyEvaluator(TASK, 0.0, 0.0), n_repeat=4)
    assert metrics["correct_bd"].tolist() == [1, 0, 1]
    assert metrics["corrected_size"].tolist() == [1, 0, 1]
    assert metrics["corrected_quality"].tolist() == pytest.approx([0.3, 0.0, 0.8])
    assert raw_metrics(container)["size"].tolist() == [1, 0, 2]
    mask = torch.tensor([False, False, True])
    partial = estimate_cells(container, RouletteSelector(), NoisyEvaluator(TASK, 0.0, 0.0), 4, replications=mask)
    assert (partial.cells // 16).tolist() == [2, 2]
