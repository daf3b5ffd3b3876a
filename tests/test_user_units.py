"""A user's problem in the user's units: descriptor ranges on every grid, genotype bounds on
containers and operators, no synthetic noise unless asked, ``Problem`` without a class,
pictures in the grid's units. Each grid and operator is checked against the unit-box form
it generalises (the oracle), on the values mapped by hand."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from dgtorch import (
    AdaptiveGrid,
    ArchiveSamplingGrid,
    Bounds,
    CartesianGrid,
    CVTGrid,
    DeepGrid,
    LowSpreadGrid,
    MapElitesGrid,
    NoisyEvaluator,
    PolarGrid,
    Problem,
    build_loop,
    load_container,
)
from dgtorch.grids import grid_from_config
from dgtorch.settings import Settings
from dgtorch.variation import gaussian_mutation, iso_line_variation, make_mutation, polynomial_mutation
from tasks.rastrigin import RastriginTask


# ------------------------------------------------------------------ bounds
def test_bounds_specs_and_their_errors():
    assert Bounds.of(None, 3) == Bounds.unit(3) and Bounds.unit(3).is_unit
    assert Bounds.of((-2, 3), 2).pairs() == [(-2.0, 3.0), (-2.0, 3.0)]
    assert Bounds.of([(0, 1), (-5, 5)], 2).pairs() == [(0.0, 1.0), (-5.0, 5.0)]
    assert Bounds.of(np.array([[0.0, 2.0], [1.0, 4.0]]), 2).high == (2.0, 4.0)
    for bad in ([(0, 1)], [(0, 1), (2, 1)], (1, 1), (0, float("inf")), "01", [(0, 1, 2), (0, 1, 2)]):
        with pytest.raises(ValueError, match="ranges"):
            Bounds.of(bad, 2, "ranges")


def test_unit_maps_are_the_identity_and_others_invert():
    x = torch.rand(50, 2, dtype=torch.float64)
    assert Bounds.unit(2).to_unit(x) is x and Bounds.unit(2).from_unit(x) is x
    box = Bounds.of([(-256, 256), (3, 4)], 2)
    torch.testing.assert_close(box.to_unit(box.from_unit(x)), x)
    assert box.contains(torch.tensor([[0.0, 3.5], [-257.0, 3.5], [float("nan"), 3.5]])).tolist() == [True, False,
                                                                                                     False]


# ------------------------------------------------------------------- grids
@pytest.mark.parametrize("binning", ["round", "floor"])
def test_a_cartesian_grid_with_ranges_bins_as_the_unit_grid_on_rescaled_descriptors(binning):
    ranges = [(-256.0, 256.0), (10.0, 12.0)]
    grid, unit = CartesianGrid((7, 5), binning, ranges=ranges), CartesianGrid((7, 5), binning)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2000, 2, generator=g, dtype=torch.float64) * 1.2 - 0.1  # some outside
    low, high = torch.tensor([-256.0, 10.0], dtype=torch.float64), torch.tensor([256.0, 12.0], dtype=torch.float64)
    user = low + x * (high - low)
    assert torch.equal(grid.index(user), unit.index((user - low) / (high - low)))
    assert (grid.index(user)[((x < 0) | (x > 1)).any(1)] == -1).all()
    assert torch.equal(grid.index(grid.centers(dtype=torch.float64)), torch.arange(grid.num_cells))
    assert grid.index(torch.tensor([[-256.0, 10.0], [256.0, 12.0]])).tolist() == [0, grid.num_cells - 1]
    rebuilt = grid_from_config(grid.config())
    assert rebuilt.ranges == grid.ranges and torch.equal(rebuilt.index(user), grid.index(user))
    assert "ranges" not in unit.config()  # unit grids' configs are what they always were


def test_a_polar_grid_on_another_disk_is_the_reference_grid_moved():
    grid, reference = PolarGrid(20, 60, centre=(2.0, -3.0), radius=4.0), PolarGrid(20, 60)
    g = torch.Generator().manual_seed(1)
    points = torch.rand(3000, 2, generator=g, dtype=torch.float64) * 10 - torch.tensor([3.0, 8.0])
    mapped = (points - torch.tensor([2.0, -3.0])) / 8.0 + 0.5
    assert torch.equal(grid.index(points), reference.index(mapped))
    assert torch.equal(grid.index(grid.centers(dtype=torch.float64)), torch.arange(grid.num_cells))
    assert grid.bounds.pairs() == [(-2.0, 6.0), (-7.0, 1.0)]
    assert torch.equal(grid_from_config(grid.config()).index(points), grid.index(points))
    assert set(PolarGrid().config()) == {"type", "rings", "outer_sectors"}


def test_a_cvt_grid_with_ranges_runs_k_means_in_its_units():
    unit = CVTGrid(40, 3, samples=2000, seed=3)
    square = CVTGrid(40, 3, samples=2000, seed=3, ranges=(-4.0, 6.0))  # a similarity: the same cells, scaled
    torch.testing.assert_close(square.centroids, Bounds.of((-4.0, 6.0), 3).from_unit(unit.centroids))
    ranges = [(-5.0, 5.0), (0.0, 100.0), (1.0, 2.0)]
    grid, box = CVTGrid(40, 3, samples=2000, seed=3, ranges=ranges), Bounds.of(ranges, 3)
    assert bool(box.contains(grid.centroids).all())
    spread = grid.centroids.std(dim=0) / torch.tensor([10.0, 100.0, 1.0], dtype=torch.float64)
    assert float(spread[1]) > float(spread[2])  # the long axis gets more cells across it
    g = torch.Generator().manual_seed(2)
    points = box.from_unit(torch.rand(500, 3, generator=g, dtype=torch.float64) * 1.1 - 0.05)
    inside = box.contains(points)
    nearest = ((points[:, None, :] - grid.centroids[None]) ** 2).sum(2).argmin(1)  # the oracle, in user units
    assert torch.equal(grid.index(points), torch.where(inside, nearest, -1))
    rebuilt = grid_from_config(grid.config())
    assert torch.equal(rebuilt.centroids, grid.centroids) and rebuilt.ranges == grid.ranges
    with pytest.raises(ValueError, match="inside the grid's ranges"):
        CVTGrid(2, 3, centroids=[[0.0, 50.0, 1.5], [9.0, 50.0, 1.5]], ranges=ranges)


# -------------------------------------------------------------- containers
CONTAINERS = [lambda grid, **kw: DeepGrid(grid, 3, depth=2, **kw),
              lambda grid, **kw: MapElitesGrid(grid, 3, **kw)]


@pytest.mark.parametrize("make", CONTAINERS, ids=["deep-grid", "map-elites"])
def test_containers_refuse_genotypes_outside_their_bounds_counted_and_warned_once(make):
    grid = CartesianGrid((4, 4), ranges=(-1, 1))
    container = make(grid, genotype_bounds=[(-5, 5), (0, 1), (0, 1)])
    genotypes = torch.tensor([[0.0, 0.5, 0.5], [6.0, 0.5, 0.5], [0.0, 1.5, 0.5], [float("nan"), 0.5, 0.5]])
    descriptors = torch.tensor([[-1.0, -1.0], [-0.3, 0.3], [0.3, -0.3], [1.0, 1.0]])
    with pytest.warns(RuntimeWarning, match=r"2 of 4 rows .* outside the container's genotype_bounds"):
        result = container.add(genotypes, torch.ones(4), descriptors)
    assert result.rejected.tolist() == [False, True, True, True] and int(container.num_rejected) == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once
        container.add(genotypes, torch.ones(4), descriptors)
    copy = load_container(container.state_dict())
    assert copy.genotype_bounds == container.genotype_bounds and copy.config() == container.config()


def test_clip_clamps_genotypes_into_the_bounds_and_no_bounds_takes_any_finite_genotype():
    grid = CartesianGrid((4, 4))
    clipped = DeepGrid(grid, 2, depth=1, genotype_bounds=(0, 2), out_of_bounds="clip")
    with pytest.warns(RuntimeWarning, match="clamped"):
        clipped.add(torch.tensor([[3.0, -1.0]]), torch.ones(1), torch.tensor([[0.0, 0.0]]))
    assert clipped.genotypes[0, 0].tolist() == [2.0, 0.0]
    free = DeepGrid(grid, 2, depth=1)  # no bounds: as before they existed
    assert free.genotype_bounds is None and "genotype_bounds" not in free.config()
    assert not bool(free.add(torch.tensor([[30.0, -10.0]]), torch.ones(1), torch.tensor([[0.0, 0.0]])).rejected.any())
    with pytest.raises(ValueError, match="out_of_bounds"):
        DeepGrid(grid, 2, depth=1, genotype_bounds=(0, 2), out_of_bounds="wrap")


def test_every_container_takes_one_argument_order():
    grid = CartesianGrid((3, 3))
    for kind in (DeepGrid, AdaptiveGrid, ArchiveSamplingGrid):
        container = kind(grid, 4, depth=2, replications=2)
        assert (container.genotype_dim, container.depth, container.num_replications) == (4, 2, 2)
        with pytest.raises(TypeError):
            kind(grid, 2, 4)  # the old (grid, depth, genotype_dim) order fails loudly
    for kind in (MapElitesGrid, LowSpreadGrid):
        assert kind(grid, 4, replications=2).genotype_dim == 4


# --------------------------------------------------------------- variation
@pytest.mark.parametrize("rows", [40, 4000])  # the dense and the sparse (geometric gaps) draws
def test_polynomial_mutation_in_bounds_is_the_unit_one_scaled(rows):
    box = Bounds.of([(-5.12, 5.12), (0, 1), (10, 30)], 3)
    g = torch.Generator().manual_seed(4)
    unit = torch.rand(rows, 3, generator=g, dtype=torch.float64)
    mutated = polynomial_mutation(box.from_unit(unit), 0.2, 10.0, torch.Generator().manual_seed(5), box)
    oracle = polynomial_mutation(unit, 0.2, 10.0, torch.Generator().manual_seed(5))
    torch.testing.assert_close(mutated, box.from_unit(oracle))
    assert bool(box.contains(mutated).all())
    same = polynomial_mutation(unit, 0.2, 10.0, torch.Generator().manual_seed(5), Bounds.unit(3))
    assert torch.equal(same, oracle)  # the unit box is the paper's arithmetic, bit for bit


def test_gaussian_and_iso_line_steps_are_in_the_genes_units_and_clipped():
    box = Bounds.of((-100, 100), 2)
    parents = torch.zeros(20000, 2, dtype=torch.float64)
    moved = gaussian_mutation(parents, 10.0, 1.0, torch.Generator().manual_seed(6), box)
    assert abs(float(moved.std()) - 10.0) < 0.2 and bool(box.contains(moved).all())
    edge = torch.full((1000, 2), 99.0, dtype=torch.float64)
    assert bool(box.contains(iso_line_variation(edge, 5.0, 0.2, torch.Generator().manual_seed(7), box)).all())
    assert make_mutation("gaussian", 1.0, sigma=10.0, bounds=box).bounds == box


# -------------------------------------------------------- noise and policy
class Flat:
    """A task with ranges: descriptors are the first two genes, fitness their sum."""

    name, genotype_dim, descriptor_dim = "flat", 2, 2

    def __init__(self, fitness_range=None):
        self.grid = CartesianGrid((10, 10), ranges=[(-10, 10), (0, 5)])
        if fitness_range is not None:
            self.fitness_range = fitness_range

    def phenotype(self, genotypes):
        return genotypes

    def evaluate(self, phenotypes):
        from dgtorch import Evaluation
        return Evaluation(phenotypes.sum(1), phenotypes, torch.ones(phenotypes.shape[0], dtype=torch.bool))


def test_the_descriptor_policy_and_the_noise_clamp_use_the_grid_ranges():
    x = torch.tensor([[-10.0, 0.0], [10.0, 5.0], [11.0, 2.0], [3.0, -0.1]])
    assert NoisyEvaluator(Flat())(x).valid.tolist() == [True, True, False, False]
    with pytest.warns(RuntimeWarning, match=r"ranges \[-10, 10\] x \[0, 5\]"):
        clipped = NoisyEvaluator(Flat(), out_of_range="clip")(x)
    assert clipped.descriptors.tolist() == [[-10.0, 0.0], [10.0, 5.0], [10.0, 2.0], [3.0, 0.0]]
    noisy = NoisyEvaluator(Flat(), 0.0, 3.0)(x[:2].repeat(500, 1), torch.Generator().manual_seed(8))
    assert bool(Flat().grid.bounds.contains(noisy.descriptors).all())
    assert float(noisy.descriptors[:, 0].min()) < -10.0 + 1.0  # moved inward from the edge, clamped


def test_fitness_is_kept_raw_without_a_fitness_range_and_no_noise_is_added_by_default():
    x = torch.tensor([[1.0, 2.0], [-3.0, 1.0]])
    raw = NoisyEvaluator(Flat())(x, torch.Generator().manual_seed(0))
    assert raw.fitness.tolist() == [3.0, -2.0] and raw.descriptors.tolist() == x.tolist()
    assert NoisyEvaluator(Flat((-10, 10)))(x).fitness.tolist() == pytest.approx([0.65, 0.4])


def test_build_loop_adds_the_paper_noise_to_the_paper_tasks_only():
    assert build_loop("deep-grid", Flat()).evaluator.config() == {"fitness_noise": 0.0, "descriptor_noise": 0.0}
    paper = build_loop("deep-grid", RastriginTask()).evaluator
    assert paper.config() == {"fitness_noise": 0.05, "descriptor_noise": 0.01}
    given = build_loop("deep-grid", Flat(), fitness_noise=0.2).evaluator.config()
    assert given == {"fitness_noise": 0.2, "descriptor_noise": 0.0}
    assert Settings().for_task(RastriginTask()).as_config()["fitness_noise"] == 0.05
    assert Settings().for_task(Flat()).as_config()["descriptor_noise"] == 0.0


# ------------------------------------------------------------------ Problem
def sphere(genotypes):
    values = genotypes.numpy()  # a user's numpy code
    return -(values ** 2).sum(1), values[:, :2] * 50.0


def test_a_problem_runs_every_piece_in_its_units():
    grid = CartesianGrid((20, 20), ranges=[(-256, 256), (-256, 256)])
    problem = Problem(10, grid, sphere, genotype_bounds=(-5.12, 5.12))
    loop = build_loop("deep-grid", problem, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing leaves the ranges: no warning
        loop.run(3000)
    data = loop.container.data()
    assert len(data["fitness"]) > 100 and not loop.evaluator.noisy
    assert float(data["genotypes"].abs().max()) <= 5.12 and float(data["genotypes"].abs().max()) > 4.0
    torch.testing.assert_close(data["descriptors"], data["genotypes"][:, :2] * 50.0)
    torch.testing.assert_close(data["fitness"], -(data["genotypes"] ** 2).sum(1))  # raw, unnormalised
    copy = load_container(loop.container.state_dict())
    assert copy.grid.ranges == grid.ranges and copy.genotype_bounds == problem.genotype_bounds


def test_a_problem_passes_its_function_the_noise_source_it_takes():
    seen = {}

    def noisy(genotypes, keys=None):
        seen["keys"] = keys
        return genotypes.sum(1), genotypes[:, :2], torch.ones(genotypes.shape[0], dtype=torch.bool)

    problem = Problem(3, CartesianGrid((5, 5)), noisy, fitness_range=(0, 3))
    build_loop("adaptive", problem, seed=0, batch_size=4, init_size=4).step()
    assert isinstance(seen["keys"], torch.Tensor) and seen["keys"].dtype == torch.long


def test_problem_errors_name_the_culprit():
    grid = CartesianGrid((5, 5))
    with pytest.raises(ValueError, match="genotype_dim"):
        Problem(0, grid)
    with pytest.raises(TypeError, match="has no index"):
        Problem(3, object())
    with pytest.raises(ValueError, match="fitness_range"):
        Problem(3, grid, sphere, fitness_range=(1, 0))
    with pytest.raises(ValueError, match="genotype_bounds"):
        Problem(3, grid, genotype_bounds=[(0, 1), (0, 1)])
    with pytest.raises(TypeError, match="return an Evaluation or a tuple"):
        NoisyEvaluator(Problem(2, grid, lambda x: x.sum(1)))(torch.rand(4, 2))
    with pytest.raises(ValueError, match=r"descriptors must be a float tensor of shape \(4, 2\)"):
        NoisyEvaluator(Problem(2, grid, lambda x: (x.sum(1), x[:, :1])))(torch.rand(4, 2))


# ---------------------------------------------------------------- pictures
def test_pictures_take_the_grid_units_and_the_data_scale():
    pytest.importorskip("matplotlib")
    from dgtorch.plots import plot_containers, value_range

    values = torch.full((100,), float("nan"))
    values[:10] = torch.linspace(-40, -3, 10)
    assert value_range({"a": values}) == (-40.0, -3.0) and value_range({"a": values}, vmax=0.0) == (-40.0, 0.0)
    grid = CartesianGrid((10, 10), ranges=[(-256, 256), (0, 4)])
    figure = plot_containers(grid, {"fitness": values})
    axis = figure.axes[0]
    assert axis.get_xlim() == (-256.0, 256.0) and axis.get_ylim() == (0.0, 4.0)
    assert axis.images[0].get_clim() == (-40.0, -3.0)
    cvt = CVTGrid(30, 3, samples=600, ranges=[(0, 10), (-1, 1), (5, 6)])
    scatter = plot_containers(cvt, {"a": torch.arange(30.0), "b": torch.zeros(30)}, dims=(0, 2))
    assert scatter.axes[0].get_xlim() == (0.0, 10.0) and scatter.axes[0].get_ylim() == (5.0, 6.0)
    assert len(scatter.axes[0].collections[0].get_offsets()) == 30
    with pytest.raises(ValueError, match="dims"):
        plot_containers(cvt, {"a": torch.arange(30.0)}, dims=(0, 3))


def test_the_pyribs_page_lists_every_setting_as_the_code_describes_it():
    from pathlib import Path

    from dgtorch.variants import options_table

    page = (Path(__file__).resolve().parents[1] / "docs" / "pyribs.md").read_text()
    assert options_table() in page, "docs/pyribs.md's settings table is stale: paste dgtorch.variants.options_table()"
