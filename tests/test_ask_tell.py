"""Ask/tell drives every variant to the container ``step()`` gives, bit for bit."""

import pytest
import torch

from dgtorch import AskTell, Evaluation, MapElitesLoop, build_loop
from dgtorch.containers import DeepGrid
from dgtorch.grids import CartesianGrid
from dgtorch.variation import PolynomialMutation
from tasks.rastrigin import RastriginTask

VARIANTS = ("deep-grid", "map-elites", "noise-free", "naive-5", "adaptive", "adaptive-drift", "deep-grid-sampling",
            "me-ls-4", "archive-sampling", "pas", "extract-me")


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
