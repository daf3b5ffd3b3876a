"""The evaluation side's contract: a task's own noise (seeded from the loop's generator or
drawn from keys), one policy for descriptors outside [0, 1], the fitness-range warning, the
checks of what an evaluator returns, and the mutations' argument checks."""

import math
import warnings

import pytest
import torch

from dgtorch import kernels
from dgtorch.checks import CHECK_EVERY as FITNESS_CHECK_EVERY
from dgtorch.checks import CHECKS_IN_FULL as FITNESS_CHECKS_IN_FULL
from dgtorch.containers import AdaptiveGrid, DeepGrid, MapElitesGrid
from dgtorch.grids import CartesianGrid
from dgtorch.loop import MapElitesLoop
from dgtorch.metrics import estimate_cells
from dgtorch.noise import NoisyEvaluator, keyed_normal, splitmix64
from dgtorch.protocols import AdaptiveSampling, ExplicitAveraging
from dgtorch.selection import EliteSelector
from dgtorch.task import Evaluation, task_noise_arguments
from dgtorch.variants import build_loop
from dgtorch.variation import (
    GaussianMutation,
    PolynomialMutation,
    gaussian_mutation,
    make_mutation,
    polynomial_mutation,
)
from tasks.rastrigin import RastriginTask

TASK_SALT = 0x5DEECE66D  # mixes the keys into the task's own noise stream


def state_bytes(loop) -> dict:
    """The container's tensors as bytes (NaN-safe equality) and the evaluation counts."""
    tensors = loop.container.state_dict()["tensors"]
    out = {name: t.contiguous().numpy().tobytes() for name, t in tensors.items()}
    out["evaluations"] = loop.evaluations.numpy().tobytes()
    return out


# --------------------------------------------------------------------- intrinsic task noise
class NoisyBowl:
    """A task with noise of its own: fitness ``-|x - 0.5|^2`` and descriptors ``x[:2]``,
    both perturbed. ``source``: where ``evaluate`` takes its noise from (``generator``,
    ``keys``, ``kwargs`` or ``global``: torch's global generator, the unseedable case)."""

    name = "noisy-bowl"
    genotype_dim = 4
    descriptor_dim = 2
    fitness_range = (-2.0, 1.0)

    def __init__(self, source: str):
        self.grid = CartesianGrid((8, 8), binning="floor")
        self.source = source
        self.seen = []  # what each call was given
        if source == "generator":
            self.evaluate = self._from_generator
        elif source == "keys":
            self.evaluate = self._from_keys
        elif source == "kwargs":
            self.evaluate = self._from_kwargs
        else:
            self.evaluate = self._from_global

    def phenotype(self, genotypes):
        return genotypes

    def _result(self, x, noise):
        fitness = -((x - 0.5) ** 2).sum(dim=1) + 0.05 * noise[:, 0]
        descriptors = torch.clamp(x[:, :2] + 0.05 * noise[:, 1:], 0.0, 1.0)
        return Evaluation(fitness, descriptors, torch.ones(x.shape[0], dtype=torch.bool))

    def _from_generator(self, x, generator=None):
        self.seen.append(("generator", generator))
        return self._result(x, torch.randn(x.shape[0], 3, generator=generator, dtype=x.dtype))

    def _from_keys(self, x, keys=None):
        self.seen.append(("keys", keys))
        return self._result(x, keyed_normal(splitmix64(keys ^ TASK_SALT), 3, x.dtype))

    def _from_kwargs(self, x, **options):
        self.seen.append(("kwargs", tuple(sorted(options))))
        if options.get("keys") is not None:
            return self._from_keys(x, options["keys"])
        return self._from_generator(x, options.get("generator"))

    def _from_global(self, x):
        return self._result(x, torch.randn(x.shape[0], 3, dtype=x.dtype))


def run_noisy_bowl(variant: str, source: str, seed: int, budget: int = 1500) -> dict:
    loop = build_loop(variant, NoisyBowl(source), seed=seed, batch_size=50, init_size=50)
    loop.run(budget)
    return state_bytes(loop)


def test_the_evaluator_reads_which_noise_a_task_takes():
    class Plain:
        def evaluate(self, x):
            ...

    class Both:
        def evaluate(self, x, *, keys=None, generator=None):
            ...

    class Positional:
        def evaluate(self, x, generator):  # by keyword too
            ...

    assert task_noise_arguments(Plain()) == (False, False)
    assert task_noise_arguments(Both()) == (True, True)
    assert task_noise_arguments(Positional()) == (True, False)
    assert task_noise_arguments(NoisyBowl("keys")) == (False, True)
    assert task_noise_arguments(NoisyBowl("kwargs")) == (True, True)
    assert task_noise_arguments(RastriginTask()) == (False, False)


def test_a_task_with_its_own_noise_is_reproducible_from_the_seed():
    first = run_noisy_bowl("deep-grid", "generator", seed=0)
    assert first == run_noisy_bowl("deep-grid", "generator", seed=0)
    assert first != run_noisy_bowl("deep-grid", "generator", seed=1)
    # Without the loop's generator such a task is not reproducible: what the test guards against.
    assert run_noisy_bowl("deep-grid", "global", seed=0) != run_noisy_bowl("deep-grid", "global", seed=0)


def test_the_task_gets_the_loop_generator_and_its_noise_counts():
    task = NoisyBowl("generator")
    loop = build_loop("deep-grid", task, seed=0, batch_size=50, init_size=50)
    loop.run(200)
    assert [kind for kind, _ in task.seen] == ["generator"] * 4
    assert all(given is loop.generator for _, given in task.seen)
    # The value of the task's own draw, from the generator the call was given:
    noise_free = NoisyEvaluator(NoisyBowl("generator"), 0.0, 0.0)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    x = torch.full((6, 4), 0.5)
    out = noise_free(x, g1)
    assert torch.equal(out.fitness, (0.05 * torch.randn(6, 3, generator=g2)[:, 0] + 2.0) / 3.0)


@pytest.mark.parametrize("variant", ["adaptive", "adaptive-drift"])
def test_a_keyed_task_noise_is_reproducible_under_adaptive_sampling(variant):
    first = run_noisy_bowl(variant, "keys", seed=0)
    assert first == run_noisy_bowl(variant, "keys", seed=0)
    assert first != run_noisy_bowl(variant, "keys", seed=1)
    # Samples drawn again come out the same: the native program equals the batched torch rounds.
    with kernels.native_switched(False):
        assert first == run_noisy_bowl(variant, "keys", seed=0)


def test_keys_reach_the_task_and_a_kwargs_task_gets_what_the_call_has():
    task = NoisyBowl("kwargs")
    evaluator = NoisyEvaluator(task)
    keys = torch.arange(5) * 7
    evaluator(torch.rand(5, 4), keys=keys)
    evaluator(torch.rand(5, 4), torch.Generator().manual_seed(0))
    assert [seen for seen in task.seen if seen[0] == "kwargs"] == [("kwargs", ("keys",)), ("kwargs", ("generator",))]
    assert torch.equal(task.seen[1][1], keys)
    # the same keys, the same task noise; other keys, other noise
    keyed = NoisyEvaluator(NoisyBowl("keys"), 0.0, 0.0)
    x = torch.full((5, 4), 0.5)
    a, b = keyed(x, keys=keys), keyed(x, keys=keys)
    assert torch.equal(a.fitness, b.fitness) and not torch.equal(a.fitness, keyed(x, keys=keys + 1).fitness)
    expected = -0.0 + 0.05 * keyed_normal(splitmix64(keys ^ TASK_SALT), 3)[:, 0]
    assert torch.equal(a.fitness, (expected + 2.0) / 3.0)


def test_a_keyed_call_refuses_a_task_whose_noise_needs_a_generator():
    evaluator = NoisyEvaluator(NoisyBowl("generator"))
    with pytest.raises(TypeError, match="'noisy-bowl' draws its noise from a generator .* takes generator= but "
                                        "not keys="):
        evaluator(torch.rand(4, 4), keys=torch.arange(4))
    with pytest.raises(TypeError, match="takes generator= but not keys="):
        build_loop("adaptive", NoisyBowl("generator"), seed=0, batch_size=10, init_size=10).run(20)


def test_a_keyed_task_on_a_generator_call_gets_keys_drawn_from_the_generator():
    task = NoisyBowl("keys")
    g, twin = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    NoisyEvaluator(task, 0.0, 0.0)(torch.rand(6, 4), g)
    assert torch.equal(task.seen[0][1], torch.randint(-(2 ** 62), 2 ** 62, (6,), generator=twin))
    assert run_noisy_bowl("deep-grid", "keys", seed=0, budget=500) == \
        run_noisy_bowl("deep-grid", "keys", seed=0, budget=500)


def test_tasks_without_noise_arguments_are_called_as_before():
    class Recorder(RastriginTask):
        def evaluate(self, x):  # would fail with any keyword argument
            return super().evaluate(x)

    evaluator = NoisyEvaluator(Recorder())
    x = torch.rand(10, 6, generator=torch.Generator().manual_seed(0))
    plain = NoisyEvaluator(RastriginTask())
    for kwargs in ({}, {"keys": torch.arange(10)}):
        a = evaluator(x, torch.Generator().manual_seed(1), **kwargs)
        b = plain(x, torch.Generator().manual_seed(1), **kwargs)
        assert torch.equal(a.fitness, b.fitness) and torch.equal(a.descriptors, b.descriptors)


# ------------------------------------------------------------------ descriptors out of range
class Wide:
    """Descriptors ``3 x[:2] - 1`` in ``[-1, 2]``: a row is in range when both genes lie in
    ``[1/3, 2/3]``. Fitness ``x[2]``; it records every batch it evaluates."""

    name = "wide"
    genotype_dim = 3
    descriptor_dim = 2
    fitness_range = (0.0, 1.0)

    def __init__(self):
        self.grid = CartesianGrid((10, 10), binning="floor")
        self.batches = []

    def phenotype(self, genotypes):
        return genotypes

    @staticmethod
    def raw_descriptors(x):
        return 3.0 * x[:, :2] - 1.0

    def evaluate(self, x):
        self.batches.append(x.clone())
        return Evaluation(x[:, 2].clone(), self.raw_descriptors(x), torch.ones(x.shape[0], dtype=torch.bool))


def out_of_range(descriptors):
    """The direct computation: some component below 0 or above 1."""
    return ((descriptors < 0) | (descriptors > 1)).any(dim=1)


@pytest.mark.parametrize("noise", [(0.05, 0.01), (0.0, 0.0)])
def test_out_of_range_rows_are_rejected_with_or_without_noise(noise):
    task = Wide()
    loop = MapElitesLoop(DeepGrid(task.grid, 3, depth=3), NoisyEvaluator(task, *noise), PolynomialMutation(0.3),
                         batch_size=50, init_size=100, seed=4)
    loop.run(2000)
    evaluated = torch.cat(task.batches)
    outside = int(out_of_range(task.raw_descriptors(evaluated)).sum())
    assert evaluated.shape[0] == 2000 and 100 < outside < 2000
    assert loop.container.num_rejected.item() == outside
    assert loop.evaluator.out_of_range_rows.item() == outside
    # what is stored lies in range: the border cells hold no clamped outsiders
    descriptors = loop.container.descriptors[loop.container.counts > 0]
    assert bool(((descriptors >= 0) & (descriptors <= 1)).all())


def test_both_noise_settings_reject_the_same_rows_as_the_noise_free_grid():
    x = torch.rand(500, 3, generator=torch.Generator().manual_seed(0))
    expected_valid = ~out_of_range(Wide.raw_descriptors(x))
    for noise in ((0.0, 0.0), (0.05, 0.01)):
        evaluator = NoisyEvaluator(Wide(), *noise)
        for keys in (None, torch.arange(500)):
            out = evaluator(x, torch.Generator().manual_seed(1), keys=keys)
            assert torch.equal(out.valid, expected_valid)
        assert evaluator.out_of_range_rows.item() == 2 * int((~expected_valid).sum())
    # noise off: the grid alone rejected the same rows before (no cell for them)
    assert torch.equal(Wide().grid.index(Wide.raw_descriptors(x)) >= 0, expected_valid)


def test_clip_clamps_the_raw_descriptors_before_the_noise():
    x = torch.rand(300, 3, generator=torch.Generator().manual_seed(2))
    raw = Wide.raw_descriptors(x)
    evaluator = NoisyEvaluator(Wide(), 0.05, 0.01, out_of_range="clip")
    g, twin = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    out = evaluator(x, g)
    noise = torch.randn(raw.shape, generator=twin)
    assert torch.equal(out.descriptors, torch.clamp(torch.clamp(raw, 0.0, 1.0) + 0.01 * noise, 0.0, 1.0))
    assert bool(out.valid.all())
    keys = torch.arange(300) + 11
    keyed = evaluator(x, keys=keys)
    assert torch.equal(keyed.descriptors, torch.clamp(torch.clamp(raw, 0.0, 1.0) + 0.01 * keyed_normal(keys, 3)[:, 1:],
                                                      0.0, 1.0))
    assert evaluator.out_of_range_rows.item() == 2 * int(out_of_range(raw).sum())
    quiet = NoisyEvaluator(Wide(), 0.0, 0.0, out_of_range="clip")(x)
    assert torch.equal(quiet.descriptors, torch.clamp(raw, 0.0, 1.0))


def test_clip_keeps_the_loop_rejection_free():
    task = Wide()
    loop = MapElitesLoop(DeepGrid(task.grid, 3, depth=3), NoisyEvaluator(task, out_of_range="clip"),
                         PolynomialMutation(0.3), batch_size=50, init_size=100, seed=4)
    loop.run(1000)
    assert loop.container.num_rejected.item() == 0
    raw = task.raw_descriptors(torch.cat(task.batches))
    assert loop.evaluator.out_of_range_rows.item() == int(out_of_range(raw).sum())


def test_non_finite_descriptors_are_invalid_under_both_policies():
    class Holes(Wide):
        def evaluate(self, x):
            ev = super().evaluate(x)
            bd = torch.full_like(ev.descriptors, 0.5)
            bd[0, 0], bd[1, 1], bd[2, 0], bd[3, 1] = math.nan, math.inf, -math.inf, 1.5
            return Evaluation(ev.fitness, bd, ev.valid)

    x = torch.rand(6, 3)
    for policy, valid in (("reject", [False, False, False, False, True, True]),
                          ("clip", [False, False, False, True, True, True])):
        evaluator = NoisyEvaluator(Holes(), 0.0, 0.0, out_of_range=policy)
        assert evaluator(x).valid.tolist() == valid
        assert evaluator.out_of_range_rows.item() == 4  # every row not inside [0, 1]
    with pytest.raises(ValueError, match="out_of_range must be one of \\('reject', 'clip'\\), got 'wrap'"):
        NoisyEvaluator(Wide(), out_of_range="wrap")


def test_metrics_re_evaluations_drop_out_of_range_cells():
    task = Wide()
    container = MapElitesGrid(task.grid, genotype_dim=3)
    genotypes = torch.tensor([[0.5, 0.5, 0.9], [0.1, 0.5, 0.8], [0.4, 0.6, 0.7], [0.5, 0.95, 0.6]])
    stored = torch.tensor([[0.05, 0.05], [0.25, 0.05], [0.45, 0.05], [0.65, 0.05]])  # four cells
    container.add(genotypes, genotypes[:, 2], stored, generator=torch.Generator())
    for noise in ((0.0, 0.0), (0.05, 0.01)):
        estimates = estimate_cells(container, EliteSelector(), NoisyEvaluator(task, *noise), n_repeat=5,
                                   generator=torch.Generator().manual_seed(0))
        members = container.flat_genotypes(estimates.cells, torch.zeros_like(estimates.cells))
        inside = ~out_of_range(task.raw_descriptors(members))
        assert inside.tolist() == [True, False, True, False]
        assert torch.equal(torch.isfinite(estimates.quality), inside)
        assert torch.equal(estimates.corrected_cells >= 0, inside)


def test_the_shipped_tasks_descriptors_stay_in_range():
    corners = torch.cartesian_prod(*[torch.tensor([0.0, 1.0])] * 6)
    genotypes = torch.cat([corners, torch.rand(4000, 6, generator=torch.Generator().manual_seed(0))])
    evaluator = NoisyEvaluator(RastriginTask())
    assert bool(evaluator(genotypes, torch.Generator().manual_seed(0)).valid.all())
    assert evaluator.out_of_range_rows.item() == 0
    pytest.importorskip("pytorch_kinematics")
    from tasks.arm import ArmTask

    arm = NoisyEvaluator(ArmTask())
    stretched = torch.full((64, 8), 0.5)
    stretched[:, 0] = torch.linspace(0, 1, 64)  # the arm straight, at its full reach, all round
    arm(torch.cat([stretched, torch.rand(4000, 8, generator=torch.Generator().manual_seed(1))]),
        torch.Generator().manual_seed(0))
    assert arm.out_of_range_rows.item() == 0


def test_the_counter_is_shared_with_a_twin_and_moves_no_data_to_the_host():
    evaluator = NoisyEvaluator(Wide(), 0.0, 0.0)
    twin = evaluator.with_task(Wide())
    x = torch.tensor([[0.5, 0.5, 0.5], [0.0, 0.5, 0.5]])
    with torch.inference_mode():  # as in the loop: counted in place on a normal tensor
        evaluator(x)
    twin(x)
    assert isinstance(evaluator.out_of_range_rows, torch.Tensor) and evaluator.out_of_range_rows.item() == 2
    assert twin.out_of_range == "reject" and twin.counters is evaluator.counters


# ----------------------------------------------------------------------- the fitness range
class Overshoot(Wide):
    """In range until call ``from_call`` (1-based), then one row's fitness is 1.5 (range (0, 1))."""

    def __init__(self, from_call=1, valid=True):
        super().__init__()
        self.from_call, self.calls, self.row_valid = from_call, 0, valid

    def evaluate(self, x):
        self.calls += 1
        ev = super().evaluate(x)
        if self.calls < self.from_call:
            return ev
        fitness, valid = ev.fitness.clone(), ev.valid.clone()
        fitness[1], valid[1] = 1.5, self.row_valid
        return Evaluation(fitness, ev.descriptors, valid)


def calls_with_warnings(evaluator, calls: int) -> list[int]:
    x = torch.full((4, 3), 0.5)
    fired = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for call in range(1, calls + 1):
            before = len(caught)
            evaluator(x, torch.Generator().manual_seed(call))
            fired += [call] * (len(caught) - before)
    assert all(issubclass(w.category, RuntimeWarning) for w in caught)
    return fired


def test_fitness_outside_the_range_warns_once_per_evaluator():
    with pytest.warns(RuntimeWarning, match=r"task 'wide' returned raw fitness outside its fitness_range "
                                            r"\(0, 1\): 1 of 4 rows of one call, e.g. 1.5"):
        NoisyEvaluator(Overshoot())(torch.full((4, 3), 0.5))
    assert calls_with_warnings(NoisyEvaluator(Overshoot()), 300) == [1]
    assert calls_with_warnings(NoisyEvaluator(Overshoot(from_call=40)), 300) == [40]
    # after the first calls the check is sampled: a late overshoot is seen at the next checked call
    late = 100
    seen = next(c for c in range(late, 10 ** 6) if c % FITNESS_CHECK_EVERY == 0)
    assert late > FITNESS_CHECKS_IN_FULL and seen == 128
    assert calls_with_warnings(NoisyEvaluator(Overshoot(from_call=late)), 300) == [seen]
    assert calls_with_warnings(NoisyEvaluator(Overshoot(valid=False)), 100) == []  # invalid rows: not checked
    assert calls_with_warnings(NoisyEvaluator(Wide()), 100) == []


def test_the_shipped_loops_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for variant in ("deep-grid", "adaptive"):
            build_loop(variant, RastriginTask(), seed=0).run(3000)


# ----------------------------------------------------------- what an evaluator returns
class Returns:
    """An evaluator returning what ``make(genotypes)`` builds from a correct evaluation."""

    def __init__(self, make, after: int = 0):
        self.inner = NoisyEvaluator(RastriginTask())
        self.make, self.after, self.calls = make, after, 0

    def __call__(self, genotypes, generator=None, keys=None):
        self.calls += 1
        ev = self.inner(genotypes, generator, keys=keys)
        return ev if self.calls <= self.after else self.make(ev)


BAD_OUTPUTS = [
    (lambda ev: (ev.fitness, ev.descriptors), TypeError,
     r"the evaluator \(Returns\) returned tuple, not an Evaluation: an evaluator must return "
     r"dgtorch\.Evaluation\(fitness, descriptors, valid\)"),
    (lambda ev: Evaluation(ev.fitness[:, None], ev.descriptors, ev.valid), ValueError,
     r"the Returns evaluator's fitness must be a float tensor of shape \((\d+),\), got torch\.float32 tensor "
     r"of shape \(\1, 1\)"),
    (lambda ev: Evaluation(ev.fitness, ev.descriptors[:, :1], ev.valid), ValueError,
     r"the Returns evaluator's descriptors must be a float tensor of shape \((\d+), 2\), got torch\.float32 "
     r"tensor of shape \(\1, 1\)"),
    (lambda ev: Evaluation(ev.fitness, ev.descriptors, ev.valid.float()), ValueError,
     r"the Returns evaluator's validity must be a bool tensor of shape \((\d+),\), got torch\.float32"),
    (lambda ev: Evaluation(ev.fitness.long(), ev.descriptors, ev.valid), ValueError,
     r"fitness must be a float tensor .* got torch\.int64"),
]


@pytest.mark.parametrize("make,error,message", BAD_OUTPUTS)
def test_bad_evaluator_outputs_are_named_by_every_protocol(make, error, message):
    task = RastriginTask()
    for protocol in (None, ExplicitAveraging(3)):
        loop = MapElitesLoop(DeepGrid(task.grid, 6, depth=3), Returns(make), PolynomialMutation(0.1), protocol=protocol,
                             batch_size=10, init_size=10)
        with pytest.raises(error, match=message):
            loop.initialise()
    small = RastriginTask(grid_shape=(2, 2))  # offspring share cells: they need later samples
    for use_native in (True, False):  # the first sample, then the later ones (rounds or fetches)
        for after in (0, 1):
            loop = MapElitesLoop(AdaptiveGrid(small.grid, 6, depth=3), Returns(make, after), PolynomialMutation(0.1),
                                 protocol=AdaptiveSampling(), batch_size=10, init_size=10)
            with kernels.native_switched(use_native), pytest.raises(error, match=message):
                loop.initialise()


def test_a_function_evaluator_is_named_and_metrics_check_too():
    def tuple_evaluator(genotypes, generator=None):
        return genotypes[:, 0], genotypes[:, :2]

    loop = MapElitesLoop(DeepGrid(RastriginTask().grid, 6, depth=3), tuple_evaluator, PolynomialMutation(0.1))
    with pytest.raises(TypeError, match=r"the evaluator \(function .*tuple_evaluator\) returned tuple"):
        loop.step()
    good = build_loop("deep-grid", RastriginTask(), seed=0)
    good.run(300)
    with pytest.raises(ValueError, match=r"the Returns evaluator's descriptors must be a float tensor"):
        estimate_cells(good.container, good.selector, Returns(BAD_OUTPUTS[2][0]), n_repeat=3)


def test_the_task_side_message_names_the_task_and_the_fix():
    class TupleTask(Wide):
        def evaluate(self, x):
            ev = super().evaluate(x)
            return ev.fitness, ev.descriptors

    with pytest.raises(TypeError, match=r"wide\.evaluate must return an Evaluation, got tuple: return "
                                        r"dgtorch\.Evaluation\(fitness, descriptors, valid\)"):
        NoisyEvaluator(TupleTask())(torch.rand(3, 3))


# ------------------------------------------------------------------ mutation arguments
@pytest.mark.parametrize("call,message", [
    (lambda x: polynomial_mutation(x, rate=2), r"polynomial_mutation: rate must lie in \[0, 1\].* got 2$"),
    (lambda x: polynomial_mutation(x, rate=-0.1), r"rate must lie in \[0, 1\].* got -0\.1"),
    (lambda x: polynomial_mutation(x, rate=math.nan), r"rate must lie in \[0, 1\].* got nan"),
    (lambda x: polynomial_mutation(x, 0.1, eta=-1.0), r"polynomial_mutation: eta must be a finite number >= 0, "
                                                      r"got -1\.0"),
    (lambda x: polynomial_mutation(x, 0.1, eta=math.inf), r"eta must be a finite number >= 0, got inf"),
    (lambda x: gaussian_mutation(x, sigma=-0.5), r"gaussian_mutation: sigma must be a finite number >= 0, got -0\.5"),
    (lambda x: gaussian_mutation(x, 0.1, rate=1.5), r"gaussian_mutation: rate must lie in \[0, 1\].* got 1\.5"),
    (lambda x: PolynomialMutation(3), r"PolynomialMutation: rate must lie in \[0, 1\].* got 3"),
    (lambda x: PolynomialMutation(0.1, eta=math.nan), r"PolynomialMutation: eta must be .* got nan"),
    (lambda x: GaussianMutation(-1), r"GaussianMutation: sigma must be a finite number >= 0, got -1"),
    (lambda x: GaussianMutation(0.1, rate=2), r"GaussianMutation: rate must lie .* got 2"),
    (lambda x: make_mutation("polynomial", 1.2), r"make_mutation: rate must lie .* got 1\.2"),
    (lambda x: make_mutation("polynomial", 0.1, eta=-2), r"make_mutation: eta must be .* got -2"),
    (lambda x: make_mutation("gaussian", 0.1, sigma=-0.01), r"make_mutation: sigma must be .* got -0\.01"),
])
def test_mutation_arguments_are_checked(call, message):
    with pytest.raises(ValueError, match=message):
        call(torch.rand(4, 3))


def test_the_edges_of_the_mutation_arguments_are_accepted():
    x = torch.rand(50, 3, generator=torch.Generator().manual_seed(0))
    assert torch.equal(polynomial_mutation(x, 0.0, eta=0.0, generator=torch.Generator()), x)
    assert not torch.equal(polynomial_mutation(x, 1.0, eta=0.0, generator=torch.Generator().manual_seed(1)), x)
    assert torch.equal(gaussian_mutation(x, 0.0, 1.0, generator=torch.Generator()), x)
    assert make_mutation("gaussian", 1.0, eta=0.0, sigma=0.0).config() == {"name": "gaussian", "sigma": 0.0,
                                                                            "rate": 1.0}
