"""A task declaring ``deterministic = True`` is asked for each distinct phenotype of a call
once (``NoisyEvaluator``); the answers, and everything built on them, stay the same."""

import pytest
import torch
from toy_tasks import ReadOutTask

from dgtorch.containers import DeepGrid
from dgtorch.metrics import estimate_cells
from dgtorch.noise import NoisyEvaluator
from dgtorch.selection import RouletteSelector
from tasks.arm import ArmTask


class CountingTask(ReadOutTask):
    deterministic = True

    def __init__(self):
        super().__init__()
        self.rows = []

    def evaluate(self, x):
        self.rows.append(x.shape[0])
        return super().evaluate(x)


def test_each_distinct_phenotype_is_evaluated_once_and_copied_back():
    task = CountingTask()
    g = torch.Generator().manual_seed(0)
    distinct = torch.rand(5, 3, generator=g)
    distinct[2, 2] = -0.5  # an invalid row stays invalid in every copy
    batch = distinct[torch.tensor([0, 3, 3, 2, 0, 4, 1, 2, 2])]
    noisy = NoisyEvaluator(task, 0.05, 0.01)
    got = noisy(batch, torch.Generator().manual_seed(1))
    assert task.rows == [5]
    task.deterministic = False
    plain = NoisyEvaluator(task, 0.05, 0.01)
    expected = plain(batch, torch.Generator().manual_seed(1))
    assert task.rows == [5, 9]
    for name in ("fitness", "descriptors", "valid"):
        assert torch.equal(getattr(got, name), getattr(expected, name))
    task.deterministic = True
    with_nan = batch.clone()
    with_nan[1, 0] = float("nan")  # non-finite: the batch goes as it is
    NoisyEvaluator(task, 0.05, 0.01)(with_nan, torch.Generator().manual_seed(1))
    assert task.rows[-1] == 9


@pytest.mark.parametrize("compile_fk", [False, True])
def test_the_arm_promises_it_only_in_eager_mode(compile_fk):
    assert ArmTask(compile_fk=compile_fk).deterministic is not compile_fk


def test_arm_metrics_are_the_same_with_the_distinct_rows_only():
    task = ArmTask()
    g = torch.Generator().manual_seed(2)
    container = DeepGrid(task.grid, task.genotype_dim, depth=8)
    evaluator = NoisyEvaluator(task, 0.05, 0.01)
    for _ in range(4):
        genotypes = torch.rand(500, task.genotype_dim, generator=g)
        found = evaluator(genotypes, g)
        container.add(genotypes[found.valid], found.fitness[found.valid], found.descriptors[found.valid], generator=g)
    estimates = []
    for distinct in (True, False):
        evaluator.distinct_once = distinct
        estimates.append(estimate_cells(container, RouletteSelector(), evaluator, 50, torch.Generator().manual_seed(3)))
    for name in ("cells", "quality", "descriptors", "corrected_cells", "fitness_spread", "descriptor_spread"):
        a, b = getattr(estimates[0], name), getattr(estimates[1], name)
        assert torch.equal(a.nan_to_num(-7.0), b.nan_to_num(-7.0)), name
    assert estimates[0].cells.numel() > 100  # a filled grid
