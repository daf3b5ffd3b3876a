"""Adaptive sampling, with and without drift: the batched protocol against the sequential
oracle (identical containers and evaluation counts on scripted, keyed noise)."""

from collections import Counter

import pytest
import torch
from qd_oracles import AdaptiveOracle
from toy_tasks import ReadOutTask

from dgtorch.containers import AdaptiveGrid
from dgtorch.grids import CartesianGrid, PolarGrid
from dgtorch.interfaces import Container, ContainerView
from dgtorch.noise import NoisyEvaluator, key_of, splitmix64
from dgtorch.protocols import AdaptiveSampling, SingleEvaluation


def scripted(grid, fitness_noise=0.1, descriptor_noise=0.06):
    task = ReadOutTask()
    task.grid = grid
    return NoisyEvaluator(task, fitness_noise=fitness_noise, descriptor_noise=descriptor_noise)


class Flaky:
    """Keyed noise, and one sample in ``every`` invalid (a robot that sometimes falls)."""

    def __init__(self, grid, every=6):
        self.inner, self.every = scripted(grid), every

    def __call__(self, genotypes, generator=None, keys=None):
        evaluation = self.inner(genotypes, keys=keys)
        falls = splitmix64(keys) % self.every == 0
        return type(evaluation)(evaluation.fitness, evaluation.descriptors, evaluation.valid & ~falls)


def compare(container, oracle, replication, depth):
    c = container.num_cells
    def view(t):
        return t[:-1].view(-1, c, depth)[replication]
    counts = container.counts.reshape(-1, c)[replication]
    for cell in range(c):
        members = oracle.cells.get(cell, [])
        k = len(members)
        assert int(counts[cell]) == k, cell
        assert view(container._uids)[cell, :k].tolist() == [m.uid for m in members], cell
        assert view(container._samples)[cell, :k].tolist() == [m.n for m in members], cell
        assert view(container._sum_fitness)[cell, :k].tolist() == [m.sum_f for m in members], cell
        fitness = view(container._fitness)[cell]
        assert torch.isnan(fitness[k:]).all() and torch.isfinite(fitness[:k]).all()
        assert (fitness[:k].diff() <= 0).all()  # sorted, best first
    assert int(container.num_rejected[replication]) == oracle.rejected


def run_both(grid, depth, drift, generations, batch, replications=None, seed=0, centre=(0.25, 0.25),
             spread=(0.5, 0.5), evaluator=None, protocol=None, device="cpu"):
    """The batched protocol on ``device`` against the oracle, generation by generation."""
    evaluator = evaluator or scripted(grid)
    container = AdaptiveGrid(grid, 3, depth=depth, replications=replications, drift=drift, device=device)
    protocol = protocol or AdaptiveSampling(max_burst=8)
    r = replications or 1
    oracles = [AdaptiveOracle(grid, depth, drift, None) for _ in range(r)]
    g = torch.Generator(device).manual_seed(seed)
    low = torch.tensor([*centre, -0.1], device=device)
    for _ in range(generations):
        genotypes = torch.rand(batch * r, 3, generator=g, device=device) * torch.tensor([*spread, 1.0],
                                                                                     device=device) + low
        rep = None if replications is None else torch.arange(r, device=device).repeat_interleave(batch)
        seed_twin = torch.Generator(device).set_state(g.get_state())
        call_seed = int(torch.randint(-(2 ** 62), 2 ** 62, (1,), generator=seed_twin, device=device).item())
        first_uid = int(container.next_uid)
        evaluations = protocol(container, genotypes, rep, evaluator, g)

        def evaluate(genotype, uid, k):
            e = evaluator(genotype[None], keys=key_of(call_seed, torch.tensor([uid], device=device), k))
            return float(e.fitness[0]), e.descriptors[0].double().cpu().numpy(), bool(e.valid[0])

        for i, oracle in enumerate(oracles):
            oracle.evaluate = evaluate
            before = oracle.evaluations
            for row in range(i * batch, (i + 1) * batch):
                oracle.offer(genotypes[row], first_uid + row)
            assert oracle.evaluations - before == int(evaluations[i])  # exact evaluation counts
            compare(container, oracle, i, depth)
    return container, oracles, protocol


@pytest.mark.parametrize("depth", [1, 3])
@pytest.mark.parametrize("grid", [CartesianGrid((5, 5), "floor"), PolarGrid(rings=4, outer_sectors=10)],
                         ids=["cartesian", "polar"])
def test_adaptive_sampling_equals_the_sequential_protocol(grid, depth):
    container, oracles, protocol = run_both(grid, depth, drift=False, generations=12, batch=30, replications=2)
    events = sum((o.events for o in oracles), Counter())
    assert events["challenge"] > 50 and events["lost challenge"] > 0 and events["inserted"] > 0
    assert events["empty cell"] > 0
    assert int(container._samples.max()) > 20  # elites accumulate samples


@pytest.mark.parametrize("depth", [10, 2])
@pytest.mark.parametrize("grid", [CartesianGrid((5, 5), "floor"), PolarGrid(rings=4, outer_sectors=10)],
                         ids=["cartesian", "polar"])
def test_drifting_elites_equal_the_sequential_protocol(grid, depth):
    container, oracles, protocol = run_both(grid, depth, drift=True, generations=12, batch=30, replications=2)
    events = sum((o.events for o in oracles), Counter())
    assert events["drift"] > 5  # drifting elites moved (and were re-added recursively)
    assert events["minority visits"] > 0 and events["challenge"] > 20 and events["inserted"] > 0


@pytest.mark.parametrize("drift,depth", [(False, 1), (True, 4)])
def test_without_speculation_the_result_is_the_same(drift, depth):
    protocol = AdaptiveSampling(first_burst=1, max_burst=1, speculate_challenges=False)
    _, oracles, _ = run_both(CartesianGrid((5, 5), "floor"), depth, drift=drift, generations=8,
                             batch=30, protocol=protocol)  # run_both compares with the oracle
    assert oracles[0].events["challenge"] > 20


@pytest.mark.parametrize("drift,depth", [(False, 1), (True, 3)])
def test_members_that_turn_invalid_are_dropped(drift, depth):
    # A sample can be invalid (a fall): re-evaluated members that fall leave their cell.
    grid = PolarGrid(rings=3, outer_sectors=8)
    _, oracles, _ = run_both(grid, depth, drift=drift, generations=10, batch=40, evaluator=Flaky(grid))
    events = oracles[0].events
    assert events["dropped invalid member"] > 0 and oracles[0].rejected > 0


def test_a_newcomer_to_an_empty_cell_ends_with_two_evaluations():
    grid = CartesianGrid((4, 4), "floor")
    container = AdaptiveGrid(grid, 3, depth=1)
    evaluations = AdaptiveSampling()(container, torch.tensor([[0.1, 0.1, 0.5]]), None, scripted(grid, 0, 0),
                                     torch.Generator().manual_seed(0))
    assert evaluations.tolist() == [2]
    assert container.samples[0, 0].item() == 2 and container.counts[0].item() == 1


def test_elites_accumulate_samples_as_the_protocol_says():
    # Noise-free: an elite of quality 0.5 faces worse challengers; each challenger is
    # re-evaluated up to the elite's count, and every challenge re-samples the elite once.
    grid = CartesianGrid((4, 4), "floor")
    container = AdaptiveGrid(grid, 3, depth=1)
    protocol = AdaptiveSampling()
    evaluator = scripted(grid, 0, 0)
    g = torch.Generator().manual_seed(0)
    protocol(container, torch.tensor([[0.1, 0.1, 0.5]]), None, evaluator, g)  # elite: 2 samples
    spent = protocol(container, torch.tensor([[0.1, 0.1, 0.3]]), None, evaluator, g)
    # challenger: 1 + 1 re-evaluation (n=2 = n(elite))... then no better: challenge (+1 elite sample),
    # still worse: rejected
    assert spent.tolist() == [3] and container.samples[0, 0].item() == 3
    spent = protocol(container, torch.tensor([[0.1, 0.1, 0.9]]), None, evaluator, g)
    # a better newcomer needs as many samples as the elite (3) before it replaces it
    assert spent.tolist() == [3] and container.samples[0, 0].item() == 3
    assert container.fitness[0, 0].item() == pytest.approx(0.9)


def test_adaptive_grid_is_a_view_only_and_checks_its_state():
    grid = CartesianGrid((4, 4), "floor")
    container = AdaptiveGrid(grid, 3, depth=2, drift=True)
    # it fills through the protocol's re-evaluations: no add, not an inserting Container
    assert isinstance(container, ContainerView) and not isinstance(container, Container)
    assert not hasattr(container, "add")
    with pytest.raises(TypeError, match=r"SingleEvaluation accepts Container \(dgtorch.interfaces\); got AdaptiveGrid"):
        SingleEvaluation()(container, torch.rand(2, 3), torch.zeros(2, dtype=torch.long), scripted(grid))
    with pytest.raises(TypeError, match=r"AdaptiveSampling accepts AdaptiveGrid \(dgtorch.containers.adaptive\); "
                                        r"got object"):
        AdaptiveSampling()(object(), torch.rand(2, 3), None, scripted(grid))
    AdaptiveSampling()(container, torch.rand(20, 3), None, scripted(grid), torch.Generator().manual_seed(1))
    state = container.state_dict()
    clone = AdaptiveGrid.from_state_dict(state)
    assert clone.drift and torch.equal(clone.counts, container.counts)
    state["tensors"]["samples"] = torch.zeros_like(state["tensors"]["samples"])
    with pytest.raises(ValueError, match="at least one sample"):
        clone.load_state_dict(state)
