"""Run safety of the library's state: a loop driven by ``AskTell`` refuses, at once, the
calls that would hang or capture a half-applied generation while a request is pending;
containers refuse states whose members hold what ``add`` refuses, and configs with keys
their constructor does not take.

That an ask/tell run matches ``step()`` bit for bit is ``test_ask_tell.py``'s
``test_ask_tell_equals_step`` (every variant); here the same comparison checks that the
refused calls changed nothing.
"""

import re
import threading

import pytest
import torch
from test_ask_tell import TaskSpec, assert_same_state, drive

from dgtorch import AskTell, Evaluation, MapElitesLoop, build_loop
from dgtorch.containers import CellContainer, DeepGrid, load_container
from dgtorch.grids import CartesianGrid
from dgtorch.variation import PolynomialMutation
from tasks.rastrigin import RastriginTask

HANG = 30.0  # seconds: a refused call returns at once; one that waits this long hangs
DRIVEN = r"this loop is driven by an AskTell with a generation in flight \(a request is pending\): answer it " \
         r"with tell\(\) or close\(\) the AskTell before calling "


def raised_by(call):
    """What ``call()`` raises (None if nothing), run in a thread so that a call that hangs
    fails the test instead of blocking the run."""
    outcome = {}

    def target():
        try:
            call()
            outcome["error"] = None
        except BaseException as error:  # handed to the test
            outcome["error"] = error

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(HANG)
    assert not thread.is_alive(), f"the call still runs after {HANG:.0f} s: it must be refused at once"
    return outcome["error"]


# ------------------------------------------------------------ ask/tell in flight
@pytest.mark.parametrize("algo", ("deep-grid", "adaptive"))
def test_a_pending_request_refuses_step_run_and_state_at_once_and_changes_nothing(algo):
    task = RastriginTask()
    reference = build_loop(algo, task, seed=3, batch_size=16)
    for _ in range(4):
        reference.step()
    driver = AskTell(build_loop(algo, TaskSpec(task), seed=3, batch_size=16))
    loop = driver.loop
    drive(driver, task, generations=2)
    saved = loop.state_dict()  # between generations: allowed
    driver.ask()
    assert driver.pending is not None and loop.in_flight is not None
    calls = {"step()": loop.step, "run()": lambda: loop.run(10**9), "initialise()": loop.initialise,
             "state_dict()": loop.state_dict, "load_state_dict()": lambda: loop.load_state_dict(saved)}
    for action, call in calls.items():
        error = raised_by(call)
        assert isinstance(error, RuntimeError), f"{action} gave {error!r}"
        assert re.fullmatch(DRIVEN + re.escape(action), str(error)), str(error)
    assert driver.pending is not None  # the generation goes on
    drive(driver, task, generations=3)
    assert loop.in_flight is None and not driver.in_generation
    assert loop.state_dict()["generation"] == 3  # after tell() ended the generation
    drive(driver, task, generations=4)
    assert_same_state(reference, loop)  # the refused calls changed nothing
    loop.load_state_dict(saved)  # a checkpoint taken between generations resumes exactly
    drive(driver, task, generations=4)
    assert_same_state(reference, loop)


def test_close_ends_the_refusals():
    task = RastriginTask()
    driver = AskTell(build_loop("map-elites", task, seed=0, batch_size=10))  # step() evaluates with the task
    drive(driver, task, generations=2)
    driver.ask()
    assert isinstance(raised_by(driver.loop.state_dict), RuntimeError)
    driver.close()
    assert driver.loop.in_flight is None
    assert raised_by(driver.loop.step) is None and driver.loop.generation == 3  # step() may be mixed in


def test_a_call_from_inside_a_generation_is_refused():
    """The evaluator re-enters its own loop: refused, and the loop is usable afterwards."""
    calls = []

    def evaluator(genotypes, generator=None):
        if calls:
            calls[0]()
        return Evaluation(-(genotypes - 0.5).pow(2).sum(1), genotypes[:, :2].clone(),
                          torch.ones(genotypes.shape[0], dtype=torch.bool))

    container = DeepGrid(CartesianGrid((8, 8)), depth=2, genotype_dim=3)
    loop = MapElitesLoop(container, evaluator, PolynomialMutation(0.2), batch_size=8, init_size=8, seed=1)
    loop.step()
    for action, call in (("state_dict()", loop.state_dict), ("step()", loop.step)):
        calls[:] = [call]
        with pytest.raises(RuntimeError, match=r"this loop is running a generation of step\(\) \(this call comes "
                                               r"from inside it.*let step\(\) return before calling "
                                               + re.escape(action)):
            loop.step()
        assert loop.in_flight is None
    calls.clear()
    assert loop.state_dict()["generation"] == 1  # the refused generations did not count
    loop.step()
    assert loop.generation == 2


# ------------------------------------------------------------- container states
KINDS = ("deep-grid", "map-elites", "me-ls-4", "adaptive", "adaptive-drift", "archive-sampling")


def filled(algo: str):
    """A container of ``algo``'s kind with 2 replications, filled by a short run."""
    loop = build_loop(algo, RastriginTask(grid_shape=(8, 8)), replications=2, seed=4, batch_size=16, init_size=32)
    for _ in range(4):
        loop.step()
    return loop.container


def member_slots(state) -> torch.Tensor:
    config, counts = state["config"], state["tensors"]["counts"]
    depth = config["depth"]
    return torch.nonzero((torch.arange(depth) < counts.reshape(-1, 1)).reshape(-1)).squeeze(1)


def where(slot: int, state) -> str:
    depth = state["config"]["depth"]
    cells = len(state["tensors"]["counts"]) // 2
    replication, cell = divmod(slot // depth, cells)
    return f"replication {replication}, cell {cell}, slot {slot % depth}"


def corrupted(state, name: str, slots, column: int, value: float) -> dict:
    tensors = {key: tensor.clone() for key, tensor in state["tensors"].items()}
    tensors[name][slots, column] = value
    return {"config": dict(state["config"]), "tensors": tensors}


def assert_same_tensors(a: dict, b: dict) -> None:
    assert a["config"] == b["config"] and a["tensors"].keys() == b["tensors"].keys()
    for key, tensor in a["tensors"].items():
        torch.testing.assert_close(tensor, b["tensors"][key], rtol=0, atol=0, equal_nan=True, msg=key)


@pytest.mark.parametrize("algo", KINDS)
def test_a_clean_state_round_trips_exactly(algo):
    container = filled(algo)
    state = container.state_dict()
    assert len(member_slots(state)) > 4
    copy = load_container(state)
    assert type(copy) is type(container)
    assert_same_tensors(copy.state_dict(), state)


@pytest.mark.parametrize("algo", KINDS)
def test_members_that_add_would_refuse_are_refused_naming_the_first(algo):
    container = filled(algo)
    state = container.state_dict()
    slots = member_slots(state)
    first, later = int(slots[len(slots) // 2]), int(slots[-1])
    pick = torch.tensor([later, first])
    cases = [("genotypes", 1, float("nan"), rf"'genotypes': {where(first, state)} \(a member\) holds nan at index 1"),
             ("descriptors", 0, float("inf"),
              rf"'descriptors': {where(first, state)} \(a member\) holds inf at index 0"),
             ("descriptors", 1, 7.0, rf"'descriptors': {where(first, state)} \(a member\) holds \[.*7\.0\], in no cell "
                                     r"of CartesianGrid.*outside its bounds")]
    for name, column, value, message in cases:
        bad = corrupted(state, name, pick, column, value)
        with pytest.raises(ValueError, match=message):
            load_container(bad)
        with pytest.raises(ValueError, match=message):
            container.load_state_dict(bad)
        assert_same_tensors(container.state_dict(), state)  # nothing loaded
    fitness = {key: tensor.clone() for key, tensor in state["tensors"].items()}
    fitness["fitness"][pick] = float("inf")
    with pytest.raises(ValueError, match=rf"'fitness'.*{where(first, state)} \(a member\) holds inf"):
        load_container({"config": state["config"], "tensors": fitness})


def test_empty_slots_may_hold_anything_but_fitness():
    container = DeepGrid(CartesianGrid((4, 4)), depth=3, genotype_dim=2)
    x = torch.tensor([[0.1, 0.2], [0.9, 0.8]])
    container.add(x, torch.tensor([1.0, 2.0]), x.clone())
    state = container.state_dict()
    empty = int(torch.nonzero(torch.isnan(state["tensors"]["fitness"]))[0, 0])
    stale = corrupted(state, "descriptors", torch.tensor([empty]), 0, 7.0)
    stale["tensors"]["genotypes"][empty] = float("nan")
    assert_same_tensors(load_container(stale).state_dict(), stale)


@pytest.mark.parametrize("extra", [{"device": "cpu"}, {"bogus": 1}, {"device": "cpu", "bogus": 1}])
def test_a_config_with_keys_the_constructor_does_not_take_is_refused(extra):
    state = DeepGrid(CartesianGrid((4, 4)), depth=2, genotype_dim=3).state_dict()
    bad = {"config": {**state["config"], **extra}, "tensors": state["tensors"]}
    accepted = (r"it accepts \['kind', 'grid', 'dtype', 'genotype_dim', 'depth', 'replications', 'genotype_bounds', "
                r"'out_of_bounds'\]")
    unknown = re.escape(str(sorted(extra)))
    with pytest.raises(ValueError, match=rf"DeepGrid config has unknown keys {unknown}.*; {accepted}"):
        load_container(bad)
    with pytest.raises(ValueError, match="unknown keys"):
        CellContainer.from_state_dict(bad)


def test_accepted_config_keys_follow_each_constructor():
    adaptive = filled("adaptive").config()
    with pytest.raises(ValueError, match=r"AdaptiveGrid config has unknown keys \['bogus'\].*'drift', .*\]"):
        type(filled("adaptive")).from_config({**adaptive, "bogus": 0})
    archive = filled("archive-sampling").config()
    with pytest.raises(ValueError, match=r"ArchiveSamplingGrid config has unknown keys \['drift'\]"):
        load_container({"config": {**archive, "drift": True}, "tensors": {}})
    config = DeepGrid(CartesianGrid((4, 4)), depth=2, genotype_dim=3).config()
    del config["genotype_dim"]
    with pytest.raises(ValueError, match=r"DeepGrid config lacks keys \['genotype_dim'\]"):
        DeepGrid.from_config(config)
