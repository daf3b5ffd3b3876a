"""Rows whose descriptors leave the grid warn once, with their count, on every path: a
loop's evaluator (run and step), ask/tell, and a container's own add; under the "clip"
policy the warning says they were clamped."""

from __future__ import annotations

import warnings

import pytest
import torch
from toy_tasks import ReadOutTask

from dgtorch import AskTell, Evaluation, build_loop
from dgtorch.containers import DeepGrid
from dgtorch.grids import CartesianGrid


class Stretched(ReadOutTask):
    """The read-out task with descriptors 2x - 0.5: a quarter of each axis off [0, 1]."""

    name = "stretched"

    def evaluate(self, x):
        raw = super().evaluate(x)
        return Evaluation(raw.fitness, 2 * raw.descriptors - 0.5, raw.valid)


def caught(run) -> list[str]:
    with warnings.catch_warnings(record=True) as found:
        warnings.simplefilter("always")
        run()
    return [str(w.message) for w in found if issubclass(w.category, RuntimeWarning)]


@pytest.mark.parametrize("policy, verb", [("reject", "were rejected"), ("clip", "were clamped")])
def test_a_loop_warns_once_with_the_count(policy, verb):
    loop = build_loop("deep-grid", Stretched(), batch_size=32, init_size=64, out_of_range=policy)
    messages = caught(lambda: loop.run(640))
    assert len(messages) == 1 and verb in messages[0] and "outside the grid's ranges [0, 1]^2" in messages[0]
    count = int(messages[0].split(": ")[1].split(" of ")[0])
    assert 0 < count <= 64  # the first call: the initial batch
    assert int(loop.evaluator.counters.out_of_range_rows) > count  # every row counted, warned once
    assert caught(lambda: loop.run(1280)) == []


def test_ask_tell_warns_when_the_told_descriptors_leave_the_grid():
    task = Stretched()
    driver = AskTell(build_loop("map-elites", task, batch_size=16, init_size=16, fitness_noise=0,
                                descriptor_noise=0))

    def answer_one():
        genotypes = driver.ask()
        raw = task.evaluate(genotypes)
        driver.tell(raw.fitness, raw.descriptors, raw.valid)

    messages = caught(answer_one)
    assert len(messages) == 1 and "were rejected" in messages[0]


def test_a_container_warns_once_for_rows_in_no_cell_but_not_for_invalid_ones():
    container = DeepGrid(CartesianGrid((4, 4)), 3, depth=2)
    genotypes = torch.rand(6, 3, generator=torch.Generator().manual_seed(0))
    descriptors = torch.tensor([[0.5, 0.5], [1.5, 0.5], [0.2, -0.1], [float("nan"), 0.3], [2.0, 2.0], [0.1, 0.9]])
    fitness = torch.tensor([0.5, 0.5, 0.5, 0.5, float("nan"), 0.5])  # row 4 is invalid anyway
    messages = caught(lambda: container.add(genotypes, fitness, descriptors))
    assert len(messages) == 1 and messages[0].startswith("3 of 6 rows of one add") and "CartesianGrid" in messages[0]
    assert container.num_rejected == 4
    assert caught(lambda: container.add(genotypes, fitness, descriptors)) == []  # once per container
    clean = DeepGrid(CartesianGrid((4, 4)), 3, depth=2)
    assert caught(lambda: clean.add(genotypes[:1], fitness[:1], descriptors[:1])) == []


@pytest.mark.parametrize("kind", ["deep-grid", "map-elites"])
def test_containers_take_numpy_as_tell_does(kind):
    import numpy as np

    from dgtorch.containers import MapElitesGrid

    grid = CartesianGrid((4, 4))
    made = DeepGrid(grid, 3, depth=2) if kind == "deep-grid" else MapElitesGrid(grid, 3)
    again = DeepGrid(grid, 3, depth=2) if kind == "deep-grid" else MapElitesGrid(grid, 3)
    rng = np.random.default_rng(0)
    genotypes, fitness, descriptors = rng.random((20, 3)), rng.random(20), rng.random((20, 2))
    made.add(genotypes, fitness, descriptors, generator=torch.Generator().manual_seed(1))
    again.add(torch.tensor(genotypes, dtype=torch.float32), torch.tensor(fitness, dtype=torch.float32),
              torch.tensor(descriptors, dtype=torch.float32), generator=torch.Generator().manual_seed(1))
    assert torch.equal(made.store.counts, again.store.counts)
    torch.testing.assert_close(made.store.fitness, again.store.fitness, rtol=0, atol=0, equal_nan=True)
    batched = DeepGrid(grid, 3, depth=2, replications=2)  # replication as a list too
    batched.add(genotypes[:4], fitness[:4], descriptors[:4], [0, 1, 1, 0])
    assert len(batched) == 4
    with pytest.raises(ValueError, match=r"genotypes must have shape \(20, 3\)"):
        made.add(rng.random((20, 4)), fitness, descriptors)
