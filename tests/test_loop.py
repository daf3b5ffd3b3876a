"""The MAP-Elites loop: evaluation counting, variants, replications, determinism."""

import pytest
import torch
from qd_oracles import identical
from scipy import stats
from toy_tasks import ReadOutTask

from dgtorch.containers import AdaptiveGrid, DeepGrid, MapElitesGrid
from dgtorch.loop import MapElitesLoop
from dgtorch.noise import NoisyEvaluator
from dgtorch.selection import EliteSelector, RouletteSelector, UniformSelector
from dgtorch.variants import VARIANTS, build_loop, variant_spec
from dgtorch.variation import PolynomialMutation
from tasks.rastrigin import RastriginTask

TASK = RastriginTask()


def test_variant_settings_follow_the_reference():
    deep = variant_spec("deep-grid")
    assert (deep.depth, deep.mutation_rate, deep.selector, deep.noisy) == (50, 0.05, None, True)
    me = variant_spec("map-elites")
    assert (me.depth, me.mutation_rate, me.selector, me.noisy) == (1, 0.1, None, True)
    assert variant_spec("noise-free").noisy is False
    assert variant_spec("naive-50").samples == 50
    assert variant_spec("deep-grid", depth=10).depth == 10
    with pytest.raises(ValueError, match="unknown algorithm"):
        variant_spec("cma-me")
    with pytest.raises(ValueError, match="depth-1 map-elites container; depth 5"):
        variant_spec("map-elites", depth=5)
    with pytest.raises(ValueError, match="unknown variant settings"):
        variant_spec("deep-grid", colour="red")


# A variant's selector, decided in build_loop: the paper's for its container (None in the
# spec), or the one it is given.
@pytest.mark.parametrize("algo,selector", [("deep-grid", None), ("map-elites", None), ("noise-free", None),
                                           ("naive-3", None), ("adaptive", None), ("adaptive-drift", None),
                                           ("deep-grid", "uniform"), ("map-elites", "roulette"),
                                           ("adaptive-drift", "uniform")])
def test_build_loop_decides_the_variants_selector(algo, selector):
    paper = RouletteSelector if algo == "deep-grid" else EliteSelector
    expected = {"roulette": RouletteSelector, "uniform": UniformSelector}.get(selector, paper)
    assert type(build_loop(algo, TASK, selector=selector).selector) is expected


def test_the_loop_draws_parents_with_the_selector_build_loop_gave_it():
    def final(selector):
        loop = build_loop("deep-grid", TASK, seed=2, batch_size=20, init_size=20, selector=selector)
        loop.run(budget=400)
        return loop.container.state_dict()["tensors"]["fitness"]

    assert identical(final(None), final("roulette"))
    assert not identical(final(None), final("uniform"))


@pytest.mark.parametrize("container,selector", [(DeepGrid(TASK.grid, 6, depth=3), RouletteSelector),
                                                (MapElitesGrid(TASK.grid, 6), EliteSelector),
                                                (AdaptiveGrid(TASK.grid, 6, depth=2), EliteSelector)])
def test_a_bare_loop_takes_the_papers_selector_for_its_container(container, selector):
    loop = MapElitesLoop(container, NoisyEvaluator(TASK), PolynomialMutation(0.1))
    assert type(loop.selector) is selector
    given = UniformSelector()
    assert MapElitesLoop(container, NoisyEvaluator(TASK), PolynomialMutation(0.1), selector=given).selector is given


def test_build_loop_defaults_are_the_settings():
    from dgtorch.settings import Settings

    settings = Settings()
    loop = build_loop("deep-grid", TASK)
    assert (loop.batch_size, loop.init_size, loop.seed) == (settings.batch_size, settings.init_size, settings.seed)
    paper = settings.for_task(TASK)  # the noise left to the task: the paper's, which its tasks declare
    assert (loop.evaluator.fitness_noise, loop.evaluator.descriptor_noise) == (paper.fitness_noise,
                                                                               paper.descriptor_noise) == (0.05, 0.01)
    assert (loop.mutation.eta, loop.mutation.rate) == (settings.eta, 0.05)
    tuned = build_loop("map-elites", TASK, batch_size=7, mutation="gaussian", sigma=0.2, mutation_rate=0.3)
    assert tuned.batch_size == 7 and (tuned.mutation.sigma, tuned.mutation.rate) == (0.2, 0.3)
    with pytest.raises(ValueError, match="unknown variant settings"):
        build_loop("deep-grid", TASK, colour="red")


def test_run_stops_when_its_callback_says_so():
    seen = []

    def stop_at_third(loop):
        seen.append(int(loop.evaluations.item()))
        return len(seen) == 3

    loop = build_loop("deep-grid", TASK, batch_size=50, init_size=100)
    assert loop.run(budget=1000, callback=stop_at_third) is False
    assert seen == [100, 150, 200] and loop.generation == 3
    assert loop.run(budget=1000, callback=lambda loop: None) is True  # continues to the budget
    assert loop.evaluations.item() == 1000


@pytest.mark.parametrize("algo,per_offspring", [("deep-grid", 1), ("map-elites", 1), ("noise-free", 1),
                                                ("naive-5", 5)])
def test_evaluation_counts_are_exact(algo, per_offspring):
    loop = build_loop(algo, TASK, replications=2, seed=0, batch_size=30, init_size=50)
    loop.initialise()
    assert loop.evaluations.tolist() == [50 * per_offspring] * 2
    for _ in range(7):
        loop.step()
    assert loop.evaluations.tolist() == [(50 + 7 * 30) * per_offspring] * 2
    loop.step(active=torch.tensor([True, False]))
    assert loop.evaluations.tolist() == [(50 + 8 * 30) * per_offspring, (50 + 7 * 30) * per_offspring]
    loop.run(budget=(50 + 10 * 30) * per_offspring)
    assert loop.evaluations.tolist() == [(50 + 10 * 30) * per_offspring] * 2


def test_run_is_reproducible_from_its_seed():
    def final(seed):
        loop = build_loop("deep-grid", TASK, seed=seed, batch_size=50)
        loop.run(budget=3000)
        return loop.container.state_dict()["tensors"]

    a, b, c = final(1), final(1), final(2)
    assert all(identical(a[k], b[k]) for k in a)
    assert not identical(a["fitness"], c["fitness"])


@pytest.mark.parametrize("algo", ["deep-grid", "adaptive-drift"])
def test_inference_mode_changes_nothing_but_speed(algo):
    def final(inference_mode):
        loop = build_loop(algo, TASK, seed=4, batch_size=50, init_size=60)
        loop.inference_mode = inference_mode
        loop.run(budget=1500)
        return loop

    on, off = final(True), final(False)
    a, b = on.container.state_dict()["tensors"], off.container.state_dict()["tensors"]
    assert all(identical(a[k], b[k]) for k in a) and torch.equal(on.evaluations, off.evaluations)
    # The container stays made of normal tensors: a user may still update it outside.
    assert not any(v.is_inference() for v in on.container._state_tensors().values())
    if algo == "deep-grid":
        on.container.add(torch.zeros(1, 6), torch.zeros(1), torch.full((1, 2), 0.5))


def test_an_evaluator_can_use_autograd_without_inference_mode():
    class GradientStep:
        """Evaluates after one gradient step on the genotype (needs autograd)."""

        def __init__(self):
            self.inner = NoisyEvaluator(TASK)

        def __call__(self, genotypes, generator=None):
            x = genotypes.detach().clone().requires_grad_(True)
            (x ** 2).sum().backward()
            return self.inner((x - 0.01 * x.grad).detach().clamp(0, 1), generator)

    container = DeepGrid(TASK.grid, depth=3, genotype_dim=6)
    loop = MapElitesLoop(container, GradientStep(), PolynomialMutation(0.05), batch_size=20, init_size=20,
                         inference_mode=False)
    loop.run(budget=100)
    assert loop.evaluations.tolist() == [100]
    loop.inference_mode = True
    with pytest.raises(RuntimeError):
        loop.step()


def test_noise_free_variant_has_no_noise():
    loop = build_loop("noise-free", TASK, seed=0)
    loop.run(budget=1000)
    container = loop.container
    filled = container.counts > 0
    genotypes = container.genotypes[filled][:, 0]
    truth = NoisyEvaluator(TASK, 0, 0)(genotypes)
    assert torch.allclose(container.fitness[filled][:, 0], truth.fitness)


def coverage_after(loop, generations):
    loop.initialise()
    for _ in range(generations):
        loop.step()
    filled = (loop.container.counts > 0).reshape(loop.num_replications, -1)
    best = loop.container.best_fitness().reshape(loop.num_replications, -1)
    return filled.sum(dim=1).float(), torch.where(filled, best, 0.0).sum(dim=1)


def test_replications_are_independent_and_distributed_like_lone_runs():
    generations, n = 15, 48
    batched = build_loop("deep-grid", TASK, replications=n, seed=123, batch_size=20, init_size=20)
    cov_b, qd_b = coverage_after(batched, generations)
    cov_l, qd_l = [], []
    for seed in range(n):
        lone = build_loop("deep-grid", TASK, seed=1000 + seed, batch_size=20, init_size=20)
        c, q = coverage_after(lone, generations)
        cov_l.append(c.item())
        qd_l.append(q.item())
    # Same distribution as lone runs (two-sample KS at a fixed seed)...
    assert stats.ks_2samp(cov_b.numpy(), cov_l).pvalue > 1e-3
    assert stats.ks_2samp(qd_b.numpy(), qd_l).pvalue > 1e-3
    # ... not copies of each other, and uncorrelated between neighbours.
    assert len(set(qd_b.tolist())) == n
    assert abs(stats.pearsonr(qd_b[0::2].numpy(), qd_b[1::2].numpy()).statistic) < 0.5


def test_a_replication_evolves_the_same_whatever_its_neighbours_hold():
    # Isolation: replication 0's container only ever receives replication 0's offspring.
    loop = build_loop("deep-grid", TASK, replications=3, seed=5, batch_size=25)
    loop.run(budget=2000)
    size = loop.container.counts.sum(dim=1)
    assert size.tolist() == [200 + (2000 - 200) // 25 * 25] * 3  # no cell full yet: all kept


def test_empty_containers_draw_random_genotypes():
    task = ReadOutTask()

    class Dead(ReadOutTask):
        def evaluate(self, x):
            ev = super().evaluate(x)
            return type(ev)(ev.fitness, ev.descriptors, torch.zeros_like(ev.valid))

    loop = MapElitesLoop(DeepGrid(task.grid, 3, depth=3), NoisyEvaluator(Dead(), 0, 0), PolynomialMutation(0.1),
                         batch_size=10, init_size=10)
    loop.run(budget=100)
    assert loop.evaluations.item() == 100
    assert loop.container.num_rejected.item() == 100 and loop.container.counts.sum() == 0


def test_loop_argument_errors():
    container = DeepGrid(TASK.grid, 6, depth=3)
    with pytest.raises(ValueError, match="batch_size"):
        MapElitesLoop(container, NoisyEvaluator(TASK), PolynomialMutation(0.1), batch_size=0)
    loop = MapElitesLoop(container, NoisyEvaluator(TASK), PolynomialMutation(0.1))
    loop.initialise()
    with pytest.raises(RuntimeError, match="already initialised"):
        loop.initialise()
    assert set(VARIANTS) >= {"deep-grid", "map-elites", "noise-free"}


def test_mixed_up_loop_parts_get_errors_that_say_what_to_do():
    container = DeepGrid(TASK.grid, 6, depth=3)
    with pytest.raises(TypeError, match=r"RastriginTask looks like a task: wrap it as NoisyEvaluator\(task\)"):
        MapElitesLoop(container, TASK, PolynomialMutation(0.1))
    with pytest.raises(TypeError, match="evaluator must be a callable .* got int"):
        MapElitesLoop(container, 3, PolynomialMutation(0.1))
    with pytest.raises(TypeError, match="mutation must be a callable"):
        MapElitesLoop(container, NoisyEvaluator(TASK), 0.1)
    with pytest.raises(TypeError, match="container must be a grid container"):
        MapElitesLoop(TASK.grid, NoisyEvaluator(TASK), PolynomialMutation(0.1))
