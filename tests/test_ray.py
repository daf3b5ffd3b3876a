"""Evaluation on Ray (dgtorch.distributed): the same runs bit for bit as in-process, keys
cut with their rows, dead and hung actors replaced, errors that name their cause.

One local Ray instance (2 CPUs, at most 2 actors alive at a time) serves the module; its
tests run in file order, and each pool is closed before the next one starts.
"""

from __future__ import annotations

import functools
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from dgtorch import distributed
from dgtorch.experiment import make_config
from dgtorch.grids import CartesianGrid
from dgtorch.keys import splitmix64
from dgtorch.noise import keyed_normal
from dgtorch.sweep import SweepRun, run_sweep
from dgtorch.task import Evaluation, task_noise_arguments
from dgtorch.variants import PAPER_VARIANTS, build_loop
from tasks import task_from_config
from tasks.rastrigin import RastriginTask

try:  # this process's first import of ray, so that a local instance listens on 127.0.0.1 only
    distributed.import_ray()
except ImportError:
    pass  # skipped just below
ray = pytest.importorskip("ray")
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the tasks below travel by value

RAISE, HANG, DIE = 5.0, 6.0, 7.0  # a phenotype's last gene set to one of these (never in [-1, 1])


class KeyedBowl:
    """A user's task: intrinsic noise from keys, invalid rows, and sentinel rows on which an
    actor raises, hangs (once: it leaves a marker file) or dies."""

    name = "keyed-bowl"
    genotype_dim = 4
    descriptor_dim = 2
    fitness_range = (-1.2, 0.2)

    def __init__(self, marker_dir: str | None = None):
        self.grid = CartesianGrid((16, 16))
        self.marker_dir = marker_dir

    def phenotype(self, genotypes):
        return 2.0 * genotypes - 1.0

    def evaluate(self, x, keys=None):
        flag = x[:, 3]
        if bool((flag == RAISE).any()):
            raise ValueError("boom: a row this task refuses")
        if bool((flag == HANG).any()) and self.marker_dir is not None:
            marker = Path(self.marker_dir) / "hang"
            if not marker.exists():
                marker.write_text(str(os.getpid()))
                time.sleep(120)
        if bool((flag == DIE).any()):
            os._exit(3)
        noise = 0.0 if keys is None else 0.05 * keyed_normal(splitmix64(keys ^ 0x5EED), 1, x.dtype)[:, 0]
        return Evaluation(-(x * x).mean(1) + noise, (x[:, :2] + 1) / 2, x[:, 2] < 0.8)


class GeneratorBowl(KeyedBowl):
    def evaluate(self, x, generator=None):
        return super().evaluate(x)


def assert_same_run(algo: str, local_task, remote_task, seed: int = 3, budget: int = 1200):
    expected = build_loop(algo, local_task, seed=seed, batch_size=50)
    got = build_loop(algo, remote_task, seed=seed, batch_size=50)
    expected.run(budget)
    got.run(budget)
    a, b = expected.container.state_dict()["tensors"], got.container.state_dict()["tensors"]
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=0, atol=0, equal_nan=True, msg=f"{algo}: {name}")
    assert torch.equal(got.evaluations, expected.evaluations)
    assert int(got.container.filled().sum()) > 20


def assert_same_evaluation(got: Evaluation, expected: Evaluation):
    for field in ("fitness", "descriptors", "valid"):
        torch.testing.assert_close(getattr(got, field), getattr(expected, field), rtol=0, atol=0, equal_nan=True)


def batch(rows: int, flag_row: int | None = None, flag: float = 0.0, seed: int = 0) -> torch.Tensor:
    x = KeyedBowl().phenotype(torch.rand(rows, 4, generator=torch.Generator().manual_seed(seed)))
    if flag_row is not None:
        x[flag_row, 3] = flag
    return x


def wait_dead(actor, timeout_s: float = 60.0):
    """Until a call of ``actor`` fails as a dead actor's (a kill lands a moment after ray.kill)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            ray.get(actor.ready.remote(), timeout=timeout_s)
        except ray.exceptions.RayActorError:
            return
        time.sleep(0.02)
    pytest.fail(f"{actor} is still alive {timeout_s:g} s after it was killed")


@pytest.fixture(scope="module")
def local_ray():
    assert not ray.is_initialized()
    assert distributed.connect(num_cpus=2)  # started here: this fixture holds a share
    yield
    assert distributed.disconnect(), "a RayTask kept its share of the local instance"
    assert not ray.is_initialized()


@pytest.fixture(scope="module")
def markers(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("markers")


@pytest.fixture(scope="module")
def bowl(local_ray, markers):
    with distributed.RayTask(functools.partial(KeyedBowl, str(markers)), 2, max_retries=1) as task:
        yield task


def test_local_instance_is_loopback_only_without_dashboard(local_ray):
    assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
    assert {node["NodeManagerAddress"] for node in ray.nodes()} == {"127.0.0.1"}
    assert ray.cluster_resources()["CPU"] == 2
    with pytest.raises(OSError):  # the dashboard's port is closed
        socket.create_connection(("127.0.0.1", 8265), timeout=2).close()
    assert distributed.connect()  # a second share of the same instance...
    assert not distributed.disconnect()  # ... given back: the fixture's keeps it running
    assert ray.is_initialized()


def test_rastrigin_runs_bit_for_bit_as_in_process(local_ray):
    with distributed.RayTask(RastriginTask, 2) as remote:
        assert task_noise_arguments(remote) == (False, False)
        assert (remote.name, remote.genotype_dim, remote.grid.config()) == ("rastrigin", 6,
                                                                            RastriginTask().grid.config())
        assert [(s.start, s.stop) for s in remote.chunks(50)] == [(0, 25), (25, 50)]
        for algo in ("deep-grid", "adaptive-drift"):
            assert_same_run(algo, RastriginTask(), remote)
        actors = remote.actors
    for actor in actors:  # close() killed them, and left the fixture's Ray running
        wait_dead(actor)
    assert ray.is_initialized()


def test_train_evaluator_ray_runs_as_the_local_evaluator(local_ray, tmp_path):
    # before the module's fixture pool (bowl) exists: its actors would hold both CPUs
    import train

    common = ["--evals", "1500", "--batch-size", "50", "--metrics-every", "1500", "--n-repeat", "3", "--quiet",
              "--no-images", "--seed", "4"]
    assert train.main([*common, "--logdir", str(tmp_path / "local")]) == 0
    assert train.main([*common, "--evaluator", "ray", "--ray-actors", "2", "--logdir", str(tmp_path / "ray")]) == 0
    local, remote = (torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)["state"]["loop"]
                     for name in ("local", "ray"))
    for key, value in local["container"]["tensors"].items():
        torch.testing.assert_close(remote["container"]["tensors"][key], value, rtol=0, atol=0, equal_nan=True,
                                   msg=key)
    assert torch.equal(local["evaluations"], remote["evaluations"])


class DiesOnceAfterACheckpoint:
    """Rastrigin, whose process exits (once: it leaves a marker file) at the first
    evaluation after any run under ``root`` has written a checkpoint."""

    def __init__(self, config: dict, root: str):
        self.inner, self.root = task_from_config(config), Path(root)
        for name in ("name", "genotype_dim", "descriptor_dim", "fitness_range", "grid", "synthetic_noise"):
            setattr(self, name, getattr(self.inner, name))

    def phenotype(self, genotypes):
        return self.inner.phenotype(genotypes)

    def evaluate(self, x):
        marker = self.root / "died"
        if not marker.exists() and any(self.root.glob("*/checkpoint.pt")):
            marker.write_text(str(os.getpid()))
            os._exit(3)
        return self.inner.evaluate(x)


def test_sweep_on_ray_matches_local_runs_and_survives_a_dead_worker(local_ray, tmp_path):
    # before the module's fixture pool (bowl) exists: its actors would hold both CPUs
    common = {"task": {"name": "rastrigin"}, "evals": 1200, "batch_size": 50, "replications": 2,
              "metrics_every": 600, "n_repeat": 3, "seed": 5, "images": False, "checkpoint_every": 300}
    runs = {where: [SweepRun(algo, tmp_path / where / algo, make_config(**common, algo=algo))
                    for algo in ("deep-grid", "adaptive-drift")] for where in ("here", "ray")}
    run_sweep(runs["here"], task_from_config, progress=False, log=lambda text: None)
    notes = []
    summaries = run_sweep(runs["ray"], functools.partial(DiesOnceAfterACheckpoint, root=str(tmp_path / "ray")),
                          on="ray", log=notes.append)
    assert (tmp_path / "ray" / "died").exists(), "no worker died: the test did not test recovery"
    assert {name: s["status"] for name, s in summaries.items()} == {"deep-grid": "finished",
                                                                   "adaptive-drift": "finished"}
    assert sum(note.startswith("sweep: ") and " finished (" in note for note in notes) == 2
    for here, there in zip(runs["here"], runs["ray"]):
        assert json.loads((here.folder / "metrics.json").read_text()) == \
            json.loads((there.folder / "metrics.json").read_text()), here.name
        a, b = (torch.load(run.folder / "checkpoint.pt", weights_only=True)["state"]["loop"]["container"]["tensors"]
                for run in (here, there))
        for key, value in a.items():
            torch.testing.assert_close(b[key], value, rtol=0, atol=0, equal_nan=True, msg=key)


def test_train_algo_all_on_ray_gives_the_local_runs(local_ray, tmp_path):
    import train

    flags = ["--algo", "all", "--evals", "300", "--batch-size", "50", "--metrics-every", "300", "--n-repeat", "2",
             "--quiet", "--no-images", "--seed", "2"]
    assert train.main([*flags, "--logdir", str(tmp_path / "here")]) == 0
    assert train.main([*flags, "--sweep", "ray", "--logdir", str(tmp_path / "ray")]) == 0
    for variant in PAPER_VARIANTS:
        assert json.loads((tmp_path / "here" / variant / "metrics.json").read_text()) == \
            json.loads((tmp_path / "ray" / variant / "metrics.json").read_text()), variant


def test_sweep_refuses_a_build_task_ray_cannot_send(local_ray, tmp_path):
    lock = threading.Lock()
    run = SweepRun("a", tmp_path / "a", make_config(task={"name": "rastrigin"}, algo="map-elites", evals=100))
    with pytest.raises(TypeError, match="cannot be sent to Ray workers"):
        run_sweep([run], functools.partial(task_from_config_with, lock), on="ray")
    assert not (tmp_path / "a").exists()


def task_from_config_with(lock, config):
    return task_from_config(config)


def test_user_task_with_keyed_noise_runs_bit_for_bit(bowl):
    assert task_noise_arguments(bowl) == (False, True)
    for algo in ("deep-grid", "adaptive-drift"):
        assert_same_run(algo, KeyedBowl(), bowl)


def test_keys_are_cut_with_their_rows(bowl):
    x = batch(45).double()
    keys = torch.randint(-(2 ** 62), 2 ** 62, (45,), generator=torch.Generator().manual_seed(1))
    bowl.chunk_size = 7
    try:
        got = bowl.evaluate(x, keys=keys)
        empty = bowl.evaluate(x[:0], keys=keys[:0])
    finally:
        bowl.chunk_size = None
    assert got.fitness.dtype == torch.float64 and got.valid.dtype == torch.bool
    assert_same_evaluation(got, KeyedBowl().evaluate(x, keys=keys))
    assert not torch.equal(got.fitness, bowl.evaluate(x, keys=keys + 1).fitness)  # the keys reach the task
    assert empty.fitness.shape == (0,) and empty.descriptors.shape == (0, 2)


def test_task_exception_is_raised_with_its_actor_and_chunk(bowl):
    restarts = bowl.restarts
    with pytest.raises(ValueError, match="boom") as caught:
        bowl.evaluate(batch(40, flag_row=30, flag=RAISE))
    notes = "\n".join(getattr(caught.value, "__notes__", [str(caught.value)]))
    assert "Ray actor 1 of 2, chunk 2 of 2 (rows 20:40 of a batch of 40)" in notes
    assert_same_evaluation(bowl.evaluate(batch(40)), KeyedBowl().evaluate(batch(40)))
    assert bowl.restarts == restarts


def test_actor_killed_between_evaluations_is_replaced(bowl):
    restarts, dead = bowl.restarts, bowl.actors[0]
    ray.kill(dead)
    wait_dead(dead)
    x, keys = batch(40, seed=2), torch.arange(40)
    assert_same_evaluation(bowl.evaluate(x, keys=keys), KeyedBowl().evaluate(x, keys=keys))
    assert bowl.restarts == restarts + 1 and bowl.actors[0] != dead


def test_actor_killed_with_a_chunk_in_flight_is_replaced(bowl, markers):
    marker, restarts, victim = markers / "hang", bowl.restarts, bowl.actors[1]
    victim_pid = ray.get(victim.ready.remote())[0]
    marker.unlink(missing_ok=True)
    hung = []

    def kill_when_hung():  # chunk 2 goes to actor 1, which hangs on its last row
        deadline = time.monotonic() + 60
        while not marker.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)  # the marker's text is written
        hung.append(int(marker.read_text()))
        ray.kill(victim)

    killer = threading.Thread(target=kill_when_hung)
    killer.start()
    x = batch(40, flag_row=39, flag=HANG, seed=3)
    got = bowl.evaluate(x)
    killer.join()
    assert hung == [victim_pid] and bowl.restarts == restarts + 1
    assert_same_evaluation(got, KeyedBowl(str(markers)).evaluate(x))  # the marker exists: no hang here


def test_chunk_timeout_kills_a_hung_actor(bowl, markers):
    marker, restarts = markers / "hang", bowl.restarts
    marker.unlink(missing_ok=True)
    x = batch(40, flag_row=0, flag=HANG, seed=4)
    bowl.chunk_timeout_s = 1.0
    try:
        started = time.monotonic()
        got = bowl.evaluate(x)
    finally:
        bowl.chunk_timeout_s = None
    assert 1.0 <= time.monotonic() - started < 60 and bowl.restarts == restarts + 1
    assert_same_evaluation(got, KeyedBowl(str(markers)).evaluate(x))


def test_retries_are_bounded(bowl):
    restarts = bowl.restarts
    with pytest.raises(distributed.RayEvaluationError,
                       match=r"chunk 2 of 2 \(rows 20:40 of a batch of 40\) died 2 times.*max_retries=1"):
        bowl.evaluate(batch(40, flag_row=25, flag=DIE))
    assert bowl.restarts == restarts + 2
    assert_same_evaluation(bowl.evaluate(batch(40)), KeyedBowl().evaluate(batch(40)))  # the pool recovered


def test_generator_task_is_refused(local_ray):
    with pytest.raises(TypeError, match=r"generator=.*cannot be split across processes.*keys="):
        distributed.RayTask(GeneratorBowl)


def test_unpicklable_factory_is_named(local_ray):
    lock = threading.Lock()
    with pytest.raises(TypeError, match=r"task factory function .*<lambda> cannot be pickled"):
        distributed.RayTask(lambda: (lock, KeyedBowl())[1])


def test_unreachable_address_is_named(local_ray):
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(ConnectionError, match=f"address '127.0.0.1:{port}'"):
        distributed.RayTask(KeyedBowl, address=f"127.0.0.1:{port}", chunk_size=None)
    with pytest.raises(ValueError, match="not 'host:port'"):
        distributed.parse_address("my-cluster")

