import math

import torch

from tasks import make_task
from tasks.rastrigin import RastriginTask


def test_rastrigin_closed_form():
    task = RastriginTask()
    x = torch.tensor([[2.048] * 6, [0.0] * 6, [2.048, 3.048, 2.048, 2.048, 2.048, 2.548]], dtype=torch.float64)
    ev = task.evaluate(x)
    z = 2.048
    expected0 = -60 - 6 * (z * z - 10 * math.cos(2 * math.pi * z))
    assert ev.fitness[0].item() == 0.0
    assert math.isclose(ev.fitness[1].item(), expected0, rel_tol=1e-12)
    # (1)^2 - 10 cos(2 pi) = -9 for x2, (0.5)^2 - 10 cos(pi) = 10.25 for x6: -60 - (-50 - 9 + 10.25)
    assert math.isclose(ev.fitness[2].item(), -60 - (-40 - 9 + 10.25), rel_tol=1e-12)
    assert ev.valid.all()


def test_rastrigin_descriptor_saturates():
    task = RastriginTask()
    x = torch.tensor([[0.0, -5.12, 0, 0, 0, 0], [2.56, -2.56, 0, 0, 0, 0], [4.0, 1.28, 0, 0, 0, 0]])
    bd = task.evaluate(x).descriptors
    assert torch.allclose(bd, torch.tensor([[0.5, 0.0], [1.0, 0.0], [1.0, 0.75]]))


def test_rastrigin_phenotype_and_range():
    task = make_task("rastrigin")
    g = torch.rand(1000, 6, generator=torch.Generator().manual_seed(0))
    x = task.phenotype(g)
    assert x.min() >= -5.12 and x.max() <= 5.12
    assert torch.allclose(task.phenotype(torch.tensor([[0.0] * 6, [1.0] * 6])),
                          torch.tensor([[-5.12] * 6, [5.12] * 6]))
    f = task.evaluate(x).fitness
    assert f.min() > task.fitness_range[0] and f.max() <= 0
    assert task.grid.num_cells == 10000 and task.genotype_dim == 6
