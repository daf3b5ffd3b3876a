"""The library's classes and the harness's tasks satisfy the typed extension points
(``dgtorch.interfaces``); objects missing a member do not."""

import pytest
import torch
from toy_tasks import ReadOutTask

from dgtorch import interfaces
from dgtorch.containers import AdaptiveGrid, ArchiveSamplingGrid, DeepGrid, LowSpreadGrid, MapElitesGrid
from dgtorch.grids import CartesianGrid, PolarGrid
from dgtorch.interfaces import (
    Container,
    ContainerView,
    EvaluationProtocol,
    Evaluator,
    Grid,
    KeyedEvaluator,
    Mutation,
    Selector,
    Task,
)
from dgtorch.noise import NoisyEvaluator
from dgtorch.protocols import (
    AdaptiveSampling,
    ArchiveSampling,
    ExplicitAveraging,
    ExtractMapElites,
    LowSpreadSampling,
    ParallelAdaptiveSampling,
    SingleEvaluation,
)
from dgtorch.selection import EliteSelector, RouletteSelector, UniformSelector
from dgtorch.task import Evaluation
from dgtorch.variants import VARIANT_NAMES, build_loop
from dgtorch.variation import GaussianMutation, PolynomialMutation, make_mutation
from tasks.rastrigin import RastriginTask

GRID = CartesianGrid((4, 4))


@pytest.mark.parametrize("grid", [CartesianGrid((5, 5)), CartesianGrid((3, 4, 2), binning="floor"), PolarGrid()],
                         ids=repr)
def test_grids_are_grids(grid):
    assert isinstance(grid, Grid)


@pytest.mark.parametrize("container", [DeepGrid(GRID, 2, depth=3), DeepGrid(GRID, 2, depth=3, replications=2),
                                       MapElitesGrid(GRID, 2), LowSpreadGrid(GRID, 2)], ids=repr)
def test_containers_are_containers(container):
    assert isinstance(container, Container) and isinstance(container, ContainerView)


@pytest.mark.parametrize("container", [AdaptiveGrid(GRID, 2, depth=1),
                                       AdaptiveGrid(GRID, 2, depth=4, replications=3, drift=True),
                                       ArchiveSamplingGrid(GRID, 2, depth=2)], ids=repr)
def test_containers_filled_by_their_protocols_are_views_only(container):
    assert isinstance(container, ContainerView) and not isinstance(container, Container)


@pytest.mark.parametrize("selector", [RouletteSelector(), RouletteSelector("multinomial"), EliteSelector(),
                                      UniformSelector()], ids=lambda s: type(s).__name__)
def test_selectors_are_selectors(selector):
    assert isinstance(selector, Selector)


def test_noisy_evaluator_is_a_keyed_evaluator():
    evaluator = NoisyEvaluator(RastriginTask())
    assert isinstance(evaluator, Evaluator) and isinstance(evaluator, KeyedEvaluator)


@pytest.mark.parametrize("mutation", [PolynomialMutation(0.1), GaussianMutation(0.05),
                                      make_mutation("polynomial", 0.05),
                                      lambda genotypes, generator=None: genotypes.clone()],
                         ids=["polynomial", "gaussian", "make_mutation", "function"])
def test_mutations_are_mutations(mutation):
    assert isinstance(mutation, Mutation)


@pytest.mark.parametrize("protocol", [SingleEvaluation(), ExplicitAveraging(5), LowSpreadSampling(4),
                                      AdaptiveSampling(), ArchiveSampling(), ParallelAdaptiveSampling(),
                                      ExtractMapElites()],
                         ids=lambda p: type(p).__name__)
def test_evaluation_protocols_are_protocols(protocol):
    assert isinstance(protocol, EvaluationProtocol)
    assert protocol.accepts and all(isinstance(kind, type) for kind in protocol.accepts)


@pytest.mark.parametrize("protocol,container", [
    (SingleEvaluation(), AdaptiveGrid(GRID, 2, depth=1)), (ExplicitAveraging(3), ArchiveSamplingGrid(GRID, 2, depth=2)),
    (LowSpreadSampling(4), DeepGrid(GRID, 2, depth=3)), (AdaptiveSampling(), MapElitesGrid(GRID, 2)),
    (ArchiveSampling(), AdaptiveGrid(GRID, 2, depth=1))], ids=lambda x: type(x).__name__)
def test_a_protocol_refuses_a_container_it_does_not_accept(protocol, container):
    """Before evaluating anything, naming itself, the container and those it accepts."""
    accepted = " or ".join(kind.__name__ for kind in protocol.accepts)
    calls = []

    def evaluator(genotypes, generator=None, keys=None):
        calls.append(genotypes)
        raise AssertionError("evaluated")

    with pytest.raises(TypeError, match=f"{type(protocol).__name__} accepts {accepted} .*; got "
                                        f"{type(container).__name__}"):
        protocol(container, torch.rand(2, 2), torch.zeros(2, dtype=torch.long), evaluator)
    assert calls == []


def test_harness_tasks_are_tasks():
    from tasks import TASK_NAMES, make_task

    for name in TASK_NAMES:
        if name == "arm":
            pytest.importorskip("pytorch_kinematics")
        task = make_task(name)
        assert isinstance(task, Task), name
        assert isinstance(task.grid, Grid), name
    assert isinstance(ReadOutTask(), Task)


@pytest.mark.parametrize("algo", [n.replace("-N", "-3") for n in VARIANT_NAMES])
def test_every_variant_is_built_from_the_extension_points(algo):
    loop = build_loop(algo, ReadOutTask(), replications=2)
    assert isinstance(loop.container, ContainerView)
    assert isinstance(loop.container, Container) == (loop.container.kind in ("deep-grid", "map-elites", "low-spread"))
    assert isinstance(loop.container, loop.protocol.accepts)
    assert isinstance(loop.selector, Selector)
    assert isinstance(loop.evaluator, Evaluator)
    assert isinstance(loop.mutation, Mutation)
    assert isinstance(loop.protocol, EvaluationProtocol)
    loop.run(budget=400)  # and they work together
    assert bool((loop.evaluations >= 400).all())


class _HandMadeTask:
    """A task written from the contract alone, inheriting nothing."""

    name = "hand-made"
    genotype_dim = 2
    descriptor_dim = 2
    fitness_range = (-1.0, 0.0)
    grid = CartesianGrid((3, 3))

    def phenotype(self, genotypes):
        return genotypes

    def evaluate(self, x):
        return Evaluation(-(x * x).sum(1), x.clone(), torch.ones(x.shape[0], dtype=torch.bool))


def test_a_structural_task_needs_no_base_class():
    assert isinstance(_HandMadeTask(), Task)


@pytest.mark.parametrize("missing", ["grid", "fitness_range", "evaluate"])
def test_an_object_missing_a_member_is_not_a_task(missing):
    members = {k: v for k, v in vars(_HandMadeTask).items() if not k.startswith("__")}
    del members[missing]
    assert not isinstance(type("Partial", (), members)(), Task)


def test_missing_members_fail_the_other_protocols():
    class IndexOnly:
        descriptor_dim, num_cells = 2, 4

        def index(self, descriptors):
            return torch.zeros(descriptors.shape[0], dtype=torch.long)

    assert not isinstance(IndexOnly(), Grid)  # no centers, no config
    assert not isinstance(GRID, Container)
    assert not isinstance(DeepGrid(GRID, 2, depth=2), Grid)
    assert not isinstance(lambda container, n, generator=None: None, Selector)  # no in-cell rule
    assert not isinstance(object(), Mutation)


def test_every_protocol_is_exported():
    import dgtorch

    for name in interfaces.__all__:
        assert getattr(dgtorch, name) is getattr(interfaces, name)
        assert getattr(interfaces, name).__doc__, name
