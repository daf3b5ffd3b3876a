"""Ask/tell drives every variant to the container ``step()`` gives, bit for bit: both modes
(the task's raw outputs told, or the evaluation itself), replications, budgets, generations
of ``step()`` mixed in, the torch rounds and the native kernels of adaptive sampling; and
it refuses misuse with a clear error, on one thread, without waiting for anything."""

import pytest
import torch

from dgtorch import AskTell, Evaluation, MapElitesLoop, build_loop
from dgtorch.containers import DeepGrid
from dgtorch.grids import CartesianGrid
from dgtorch.kernels import native_switched
from dgtorch.protocols import SingleEvaluation
from dgtorch.variants import VARIANT_NAMES
from dgtorch.variation import PolynomialMutation
from tasks.rastrigin import RastriginTask

VARIANTS = ("deep-grid", "map-elites", "noise-free", "naive-5", "adaptive", "adaptive-drift", "deep-grid-sampling",
            "me-ls-4", "archive-sampling", "pas", "extract-me")


def test_every_variant_is_covered():
    named = {name.removesuffix("-N") for name in VARIANT_NAMES}
    assert named == {algo.rstrip("-0123456789") if algo[-1].isdigit() else algo for algo in VARIANTS}


class TaskSpec:
    """Rastrigin's attributes without its evaluation: all an ask/tell loop needs."""

    def __init__(self, task):
        self.name, self.grid = task.name, task.grid
        self.genotype_dim, self.descriptor_dim = task.genotype_dim, task.descriptor_dim
        self.fitness_range = task.fitness_range
        self.synthetic_noise = task.synthetic_noise  # the paper's noise, added by the evaluator

    def phenotype(self, genotypes):
        raise AssertionError("ask/tell must not call the task's phenotype map")


def state_of(loop):
    tensors = loop.container.state_dict()["tensors"]
    return {**tensors, "evaluations": loop.evaluations, "generator": loop.generator.get_state()}


def assert_same_state(a, b):
    sa, sb = state_of(a), state_of(b)
    assert sa.keys() == sb.keys()
    for key in sa:
        torch.testing.assert_close(sa[key], sb[key], rtol=0, atol=0, equal_nan=True, msg=key)


def drive(driver, task, generations=None):
    """Answer requests with the task's raw outputs; returns the number of requests."""
    requests = 0
    while not driver.done if generations is None else driver.loop.generation < generations:
        genotypes = driver.ask()
        raw = task.evaluate(task.phenotype(genotypes))
        driver.tell(raw.fitness, raw.descriptors, raw.valid)
        requests += 1
    return requests


@pytest.mark.parametrize("algo", VARIANTS)
def test_ask_tell_equals_step(algo):
    task = RastriginTask()
    reference = build_loop(algo, task, seed=5, batch_size=32)
    for _ in range(30):
        reference.step()
    driver = AskTell(build_loop(algo, TaskSpec(task), seed=5, batch_size=32))
    requests = drive(driver, task, generations=30)
    assert driver.loop.generation == 30 and not driver.in_generation
    assert requests >= 30
    assert_same_state(reference, driver.loop)


@pytest.mark.parametrize("algo", ("deep-grid", "adaptive-drift"))
def test_ask_tell_budget_with_replications_equals_run(algo):
    task = RastriginTask()
    reference = build_loop(algo, task, replications=3, seed=2, batch_size=16)
    reference.run(3000)
    driver = AskTell(build_loop(algo, TaskSpec(task), replications=3, seed=2, batch_size=16), budget=3000)
    drive(driver, task)
    assert driver.done and bool((driver.evaluations >= 3000).all())
    assert_same_state(reference, driver.loop)
    with pytest.raises(RuntimeError, match="budget of 3000"):
        driver.ask()


def test_adaptive_requests_carry_keys():
    task = RastriginTask()
    driver = AskTell(build_loop("adaptive", TaskSpec(task), seed=0, batch_size=8))
    driver.ask()
    assert driver.pending.keys is not None and driver.pending.keys.dtype == torch.long
    assert driver.pending.keys.shape == (driver.pending.genotypes.shape[0],)


def quadratic(genotypes):
    return Evaluation(-(genotypes - 0.5).pow(2).sum(1), genotypes[:, :2].clone(),
                      torch.ones(genotypes.shape[0], dtype=torch.bool))


def test_evaluator_mode_tells_the_evaluation_itself():
    """A loop with a plain evaluator callable: ``tell`` takes that evaluator's output."""
    def make():
        container = DeepGrid(CartesianGrid((8, 8)), depth=4, genotype_dim=3)
        return MapElitesLoop(container, lambda g, generator=None: quadratic(g), PolynomialMutation(0.2),
                             batch_size=10, init_size=20, seed=1)

    reference = make()
    for _ in range(12):
        reference.step()
    driver = AskTell(make())
    assert not driver.raw
    while driver.loop.generation < 12:
        answer = quadratic(driver.ask())
        driver.tell(answer.fitness, answer.descriptors)
    assert_same_state(reference, driver.loop)


def test_misuse_is_refused_with_clear_errors():
    task = RastriginTask()
    driver = AskTell(build_loop("deep-grid", TaskSpec(task), seed=0, batch_size=10))
    with pytest.raises(RuntimeError, match="call ask"):
        driver.tell(torch.zeros(10), torch.zeros(10, 2))
    genotypes = driver.ask()
    assert genotypes.shape == (200, task.genotype_dim)  # the initial population first
    assert driver.ask() is genotypes  # a pending request is handed out again
    with pytest.raises(ValueError, match=r"fitness must be a float tensor of shape \(200,\).*got .*\(199,\)"):
        driver.tell(torch.zeros(199), torch.zeros(200, 2))
    with pytest.raises(ValueError, match=r"descriptors .*\(200, 2\).*got .*\(200, 3\)"):
        driver.tell(torch.zeros(200), torch.zeros(200, 3))
    with pytest.raises(ValueError, match=r"validity must be a bool tensor of shape \(200,\)"):
        driver.tell(torch.zeros(200), torch.zeros(200, 2), valid=torch.ones(200))
    assert driver.pending is not None and int(driver.container.size()) == 0  # nothing applied
    raw = task.evaluate(task.phenotype(genotypes))
    driver.tell(raw.fitness, raw.descriptors)
    assert driver.loop.generation == 1 and int(driver.container.size()) > 0


def test_close_abandons_a_generation_and_the_driver_goes_on():
    task = RastriginTask()
    driver = AskTell(build_loop("map-elites", TaskSpec(task), seed=0, batch_size=10))
    drive(driver, task, generations=3)
    before = {k: v.clone() for k, v in driver.container.state_dict()["tensors"].items()}
    driver.ask()
    driver.close()  # single evaluation inserts after the answer: nothing changed
    assert not driver.in_generation and driver.loop.generation == 3
    for key, value in driver.container.state_dict()["tensors"].items():
        torch.testing.assert_close(value, before[key], rtol=0, atol=0, equal_nan=True, msg=key)
    drive(driver, task, generations=5)
    assert driver.loop.generation == 5


def test_errors_inside_a_generation_reach_the_caller(monkeypatch):
    task = RastriginTask()
    driver = AskTell(build_loop("deep-grid", TaskSpec(task), seed=0, batch_size=10))
    genotypes = driver.ask()

    def refuse(*args, **kwargs):
        raise RuntimeError("container refused the batch")

    monkeypatch.setattr(driver.container, "add", refuse)
    raw = task.evaluate(task.phenotype(genotypes))
    with pytest.raises(RuntimeError, match="container refused the batch"):
        driver.tell(raw.fitness, raw.descriptors)
    assert not driver.in_generation and driver.pending is None


def test_ask_tell_needs_a_loop():
    with pytest.raises(TypeError, match="MapElitesLoop"):
        AskTell(RastriginTask())


def answer(driver, task):
    """The answer ``step()``'s evaluator would give the pending request: the task's raw
    outputs in raw mode, else the (wrapped) evaluator's own evaluation, drawn from the
    loop's generator or the request's keys."""
    request = driver.pending
    if driver.raw:
        raw = task.evaluate(task.phenotype(request.genotypes))
        return raw.fitness, raw.descriptors, raw.valid
    evaluator = driver.loop.evaluator
    if request.keys is None:
        evaluation = evaluator(request.genotypes, driver.loop.generator)
    else:
        evaluation = evaluator(request.genotypes, keys=request.keys)
    return evaluation.fitness, evaluation.descriptors, evaluation.valid


class Plain:
    """A loop's ``NoisyEvaluator`` behind a plain callable: the loop is then in evaluator
    mode (``tell`` takes the evaluation itself)."""

    def __init__(self, evaluator):
        self.evaluator = evaluator

    def __call__(self, genotypes, generator=None, keys=None):
        return self.evaluator(genotypes, generator, keys=keys)


@pytest.mark.parametrize("mode", ("raw", "evaluator"))
@pytest.mark.parametrize("algo", VARIANTS)
def test_budget_replications_and_step_mixed_in_equal_run(algo, mode):
    """Two replications and a budget, ask/tell generations alternating with ``step()``
    ones: the container, counts and random stream of ``loop.run(budget)``."""
    task, budget = RastriginTask(), 1200
    reference = build_loop(algo, task, replications=2, seed=7, batch_size=16, init_size=32)
    reference.run(budget)
    loop = build_loop(algo, task, replications=2, seed=7, batch_size=16, init_size=32)
    if mode == "evaluator":
        loop.evaluator = Plain(loop.evaluator)
    driver = AskTell(loop, budget=budget)
    assert driver.raw == (mode == "raw")
    told = stepped = 0
    while not driver.done:
        if loop.generation % 2 and not driver.in_generation:  # every other generation: step()
            loop.step(loop.evaluations < budget)
            stepped += 1
            continue
        driver.ask()
        driver.tell(*answer(driver, task))
        told += 1
    assert stepped >= 2 and told >= 2 and bool((loop.evaluations >= budget).all())
    assert_same_state(reference, loop)


@pytest.mark.parametrize("algo", ("adaptive", "adaptive-drift"))
def test_the_torch_rounds_under_ask_tell_equal_the_native_kernels_under_step(algo):
    task = RastriginTask()
    reference = build_loop(algo, task, replications=2, seed=1, batch_size=24)
    for _ in range(12):
        reference.step()
    driver = AskTell(build_loop(algo, TaskSpec(task), replications=2, seed=1, batch_size=24))
    with native_switched(False):
        drive(driver, task, generations=12)
    assert_same_state(reference, driver.loop)


@pytest.mark.parametrize("passes, backup", [(0, None), (2, None), (8, 3)])
def test_drift_without_an_exact_run_equals_step(passes, backup):
    """Under ask/tell the native drift kernel cannot fetch from inside its exact run: its
    optimistic passes go on until one is exact, whatever their setting (none, few, a
    backup that overflows), to the same container and counts."""
    task = RastriginTask()
    loops = [build_loop("adaptive-drift", task, seed=2, batch_size=40),
             build_loop("adaptive-drift", TaskSpec(task), seed=2, batch_size=40)]
    for loop in loops:
        loop.protocol.optimistic_passes, loop.protocol.backup_cells = passes, backup
    for _ in range(15):
        loops[0].step()
    drive(AskTell(loops[1]), task, generations=15)
    assert_same_state(*loops)


def test_interleaved_drivers_keep_their_own_state():
    """Two ask/tell loops answered turn by turn, and a third loop stepped meanwhile, on
    one thread: each ends as it would alone (a generation waiting for tell() keeps the
    native kernels' scratch it holds)."""
    task = RastriginTask()
    algos = ("adaptive", "adaptive-drift", "adaptive-drift")
    references = [build_loop(algo, task, seed=seed, batch_size=20) for seed, algo in enumerate(algos)]
    for reference in references:
        for _ in range(10):
            reference.step()
    drivers = [AskTell(build_loop(algo, TaskSpec(task), seed=seed, batch_size=20)) for seed, algo in
               enumerate(algos[:2])]
    stepped = build_loop(algos[2], task, seed=2, batch_size=20)
    while any(d.loop.generation < 10 for d in drivers):
        for d in drivers:
            if d.loop.generation < 10:
                d.ask()
                d.tell(*answer(d, task))
        if stepped.generation < 10:
            stepped.step()
    for reference, loop in zip(references, [d.loop for d in drivers] + [stepped]):
        assert_same_state(reference, loop)


def test_inference_mode_does_not_leak_to_the_caller():
    task = RastriginTask()
    driver = AskTell(build_loop("adaptive", TaskSpec(task), seed=0, batch_size=8))
    for _ in range(20):
        genotypes = driver.ask()
        assert not torch.is_inference_mode_enabled() and genotypes.is_inference()
        driver.tell(*answer(driver, task))
    assert not torch.is_inference_mode_enabled()


class CallOnly:
    """A protocol of one's own with only ``__call__``: evaluate once, add."""

    name = "call-only"
    accepts = (DeepGrid,)

    def __init__(self):
        self.calls = 0

    def __call__(self, container, genotypes, replication, evaluator, generator=None):
        self.calls += 1
        evaluation = evaluator(genotypes, generator)
        container.add(genotypes, evaluation.fitness.masked_fill(~evaluation.valid, float("nan")),
                      evaluation.descriptors, generator=generator)
        return torch.full((1,), genotypes.shape[0], dtype=torch.long)


class Logged(SingleEvaluation):
    """A library protocol whose ``__call__`` a user overrode: its ``__call__`` is what it does."""

    calls = 0

    def __call__(self, *args, **kwargs):
        type(self).calls += 1
        return super().__call__(*args, **kwargs)


class OwnGenerator:
    """A protocol of one's own written as a generator, no library base: each offspring
    evaluated twice (two requests), the mean added."""

    name = "twice"
    accepts = (DeepGrid,)

    def requests(self, container, genotypes, replication, generator=None):
        from dgtorch.requests import Request

        first = yield Request(genotypes)
        second = yield Request(genotypes)
        fitness = (first.fitness + second.fitness) / 2
        container.add(genotypes, fitness.masked_fill(~(first.valid & second.valid), float("nan")),
                      (first.descriptors + second.descriptors) / 2, generator=generator)
        return torch.full((1,), 2 * genotypes.shape[0], dtype=torch.long)

    def __call__(self, container, genotypes, replication, evaluator, generator=None):
        from dgtorch.requests import drive, evaluator_answer

        return drive(self.requests(container, genotypes, replication, generator),
                     evaluator_answer(evaluator, generator, container))


def test_protocols_of_ones_own():
    """Only a ``__call__``: run by ``step()``, refused by ``ask()`` with what to do. A
    generator of one's own: the same under ask/tell as under ``step()``."""
    task = RastriginTask()
    for protocol in (CallOnly(), Logged()):
        loop = build_loop("deep-grid", task, seed=0, batch_size=10)
        loop.protocol = protocol
        for _ in range(3):
            loop.step()
        assert (protocol.calls if isinstance(protocol, CallOnly) else Logged.calls) == 3
        with pytest.raises(RuntimeError, match=rf"protocol \({type(protocol).__name__}\) has only a __call__: "
                                               r"give it a requests\(\) generator"):
            AskTell(loop).ask()
        assert loop.in_flight is None
        loop.step()  # nothing was started
    loops = [build_loop("deep-grid", task, seed=4, batch_size=10) for _ in range(2)]
    for loop in loops:
        loop.protocol = OwnGenerator()
    for _ in range(6):
        loops[0].step()
    requests = drive(AskTell(loops[1]), task, generations=6)
    assert requests == 12 and int(loops[1].evaluations.sum()) == 2 * 200 + 5 * 2 * 10
    assert_same_state(*loops)


def test_close_in_the_middle_of_a_sampling_generation():
    """``close()`` at a re-evaluation request: the loop is between generations, the
    generation uncounted, the container valid; a checkpoint taken before restores the run."""
    task = RastriginTask()
    reference = build_loop("adaptive-drift", task, seed=3, batch_size=30)
    for _ in range(8):
        reference.step()
    driver = AskTell(build_loop("adaptive-drift", TaskSpec(task), seed=3, batch_size=30))
    drive(driver, task, generations=5)
    saved = driver.loop.state_dict()
    driver.ask()
    driver.tell(*answer(driver, task))  # the first samples: re-evaluations follow
    assert driver.in_generation and driver.loop.in_flight is not None
    evaluations = driver.evaluations.clone()
    driver.close()
    assert not driver.in_generation and driver.pending is None and driver.loop.in_flight is None
    assert driver.loop.generation == 5 and torch.equal(driver.evaluations, evaluations)
    driver.container.load_state_dict(driver.container.state_dict())  # a valid container
    with pytest.raises(RuntimeError, match="call ask"):
        driver.tell(torch.zeros(1), torch.zeros(1, 2))
    driver.loop.load_state_dict(saved)
    drive(driver, task, generations=8)
    assert_same_state(reference, driver.loop)
