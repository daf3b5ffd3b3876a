"""Metrics on hand-built containers whose answers are known."""

import pytest
import torch
from toy_tasks import ReadOutTask

from dgtorch.containers import DeepGrid, MapElitesGrid
from dgtorch.metrics import all_metrics, corrected_container, elite_quality, estimate_cells, raw_metrics
from dgtorch.noise import NoisyEvaluator
from dgtorch.selection import EliteSelector, RouletteSelector

TASK = ReadOutTask()
CENTRE = {c: ((c // 4 + 0.5) / 4, (c % 4 + 0.5) / 4) for c in range(16)}


def place(container, stored_cell, genotypes, fitness, replication=None):
    """Put members into ``stored_cell`` (as a noisy descriptor would), whatever their genotype says."""
    n = len(fitness)
    bd = torch.tensor([CENTRE[stored_cell]] * n)
    rep = None if replication is None else torch.full((n,), replication)
    container.add(torch.tensor(genotypes), torch.tensor(fitness), bd, rep, generator=torch.Generator())


def build(container_cls, replication=None, **kwargs):
    container = container_cls(TASK.grid, genotype_dim=3, **kwargs)
    a, b, c = CENTRE[0], CENTRE[10], CENTRE[10]
    if container.depth > 1:
        # cell 0: its worse member is never drawn by the roulette, the better one scores 0.4
        place(container, 0, [[*a, 0.1], [*a, 0.4]], [0.2, 0.5], replication)
    else:
        place(container, 0, [[*a, 0.4]], [0.5], replication)
    place(container, 5, [[*b, 0.9]], [0.95], replication)  # stored in 5, truly in 10 with quality 0.9
    place(container, 10, [[*c, 0.6]], [0.7], replication)  # truly in 10 with quality 0.6
    place(container, 15, [[*CENTRE[15], -1.0]], [0.3], replication)  # invalid on re-evaluation (dead)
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
    container = DeepGrid(TASK.grid, depth=4, genotype_dim=3)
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
    container = DeepGrid(TASK.grid, depth=2, genotype_dim=3, replications=3)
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


class Recording:
    """An evaluator that keeps every (genotypes, evaluation) it was called with."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []

    def __call__(self, genotypes, generator=None):
        evaluation = self.inner(genotypes, generator)
        self.calls.append((genotypes, evaluation))
        return evaluation


def test_uqd_estimates_are_the_median_and_spread_of_each_elites_reevaluations():
    import numpy as np

    from dgtorch.metrics import uqd_metrics

    container = build(MapElitesGrid)
    evaluator = Recording(NoisyEvaluator(TASK, 0.1, 0.05))
    estimates = estimate_cells(container, EliteSelector(), evaluator, 64, torch.Generator().manual_seed(3),
                               statistic="median")
    genotypes = torch.cat([g for g, _ in evaluator.calls])
    fitness = torch.cat([e.fitness for _, e in evaluator.calls]).double().numpy()
    descriptors = torch.cat([e.descriptors for _, e in evaluator.calls]).double().numpy()
    for i, cell in enumerate(estimates.cells.tolist()):
        rows = (genotypes == container.genotypes[cell, 0]).all(dim=1).numpy()
        assert rows.sum() == 64
        if cell == 15:  # its member is invalid on re-evaluation: no estimate
            assert torch.isnan(estimates.quality[i])
        else:
            assert estimates.quality[i].item() == pytest.approx(np.median(fitness[rows]), abs=1e-6)
            assert estimates.descriptors[i].double().numpy() == pytest.approx(np.median(descriptors[rows], axis=0),
                                                                              abs=1e-6)
        assert estimates.fitness_spread[i].item() == pytest.approx(np.std(fitness[rows]), abs=1e-6)
        assert estimates.descriptor_spread[i].item() == pytest.approx(np.std(descriptors[rows], axis=0).mean(),
                                                                      abs=1e-6)
    metrics = uqd_metrics(container, estimates)
    grid = corrected_container(container, estimates)[0]
    landed = torch.isfinite(grid)
    assert metrics["uqd_coverage"].item() == pytest.approx(landed.sum().item() / 16)
    assert metrics["uqd_qd_score"].item() == pytest.approx(grid[landed].sum().item())
    assert metrics["uqd_max_fitness"].item() == pytest.approx(grid[landed].max().item())
    assert metrics["fitness_reproducibility"].item() == pytest.approx(estimates.fitness_spread.mean().item())
    assert 0.05 < metrics["fitness_reproducibility"].item() < 0.15  # the fitness noise's std is 0.1
    with pytest.raises(ValueError, match="statistic"):
        estimate_cells(container, EliteSelector(), evaluator, 4, statistic="mode")


def test_runs_take_the_uqd_metrics_when_asked(tmp_path):
    import json

    import train

    common = ["--evals", "600", "--batch-size", "50", "--metrics-every", "300", "--n-repeat", "2", "--quiet",
              "--no-images"]
    assert train.main([*common, "--uqd-reevals", "8", "--logdir", str(tmp_path / "uqd")]) == 0
    assert train.main([*common, "--logdir", str(tmp_path / "plain")]) == 0
    with_uqd = json.loads((tmp_path / "uqd" / "metrics.json").read_text())["points"]
    plain = json.loads((tmp_path / "plain" / "metrics.json").read_text())["points"]
    for step, values in with_uqd.items():
        assert 0 < values["uqd_coverage"][0] <= 1 and values["fitness_reproducibility"][0] > 0
        # the 2020 metrics come first from the metrics stream: the first point is the same
        assert "uqd_coverage" not in plain[step]
    first = min(with_uqd, key=int)
    assert {k: with_uqd[first][k] for k in plain[first]} == plain[first]


def test_elite_quality_re_evaluates_each_cells_best_stored_member():
    container = build(DeepGrid, replication=0, depth=3, replications=2)
    place(container, 3, [[*CENTRE[3], 0.25]], [0.99], replication=1)  # another replication's member
    evaluator = NoisyEvaluator(TASK, 0.0, 0.0)
    quality = elite_quality(container, evaluator, n_repeat=4, generator=torch.Generator().manual_seed(0))
    # the best stored member of cell 0 (stored 0.5) is worth 0.4; cell 15's is dead
    expected = {0: 0.4, 5: 0.9, 10: 0.6}
    assert quality.shape == (16,)
    for cell in range(16):
        if cell in expected:
            assert quality[cell].item() == pytest.approx(expected[cell]), cell
        else:
            assert torch.isnan(quality[cell]), cell
    other = elite_quality(container, evaluator, 4, torch.Generator(), replication=1)
    assert other[3].item() == pytest.approx(0.25) and int(torch.isfinite(other).sum()) == 1
    # with noise it is the mean of n_repeat draws of the same genotype: the spread shrinks
    noisy = NoisyEvaluator(TASK, 0.05, 0.0)
    draws = torch.stack([elite_quality(container, noisy, 400, torch.Generator().manual_seed(s))[0] for s in range(5)])
    assert float(draws.std()) < 0.05 / 400 ** 0.5 * 3 and abs(float(draws.mean()) - 0.4) < 0.01
