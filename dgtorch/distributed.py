"""Evaluation on Ray: a task whose batches are split over a pool of Ray actors.

``RayTask(factory)`` stands for the task ``factory()`` (``dgtorch.interfaces.Task``): the same
``name``, ``genotype_dim``, ``descriptor_dim``, ``fitness_range``, ``grid`` and ``phenotype``,
from a copy of the task built in this process, and an ``evaluate`` that cuts each batch into
ordered chunks, evaluates them on Ray actors (each builds its own task once: a DART world,
the native hexapod, your simulator) and puts the ``Evaluation`` back together in order.

Only ``evaluate`` leaves the process, and ``NoisyEvaluator`` adds the paper's noise here, from
the loop's generator or keys: ``NoisyEvaluator(RayTask(factory))`` runs a search bit for bit
as ``NoisyEvaluator(factory())`` does, provided that a row's result does not depend on the
other rows of its batch (true of row-wise torch code, of the native and DART hexapods) and
that the actors compute as this process would (same torch build and CPU kind; the actors
compute on the CPU, so compare with a CPU run).

Intrinsic task noise travels as keys: a task whose ``evaluate`` takes ``keys=`` gets each
chunk's keys; one that takes ``generator=`` is refused (a generator cannot be split over
processes). An actor that dies is replaced and its chunk resubmitted (at most
``max_retries`` times per chunk); an exception raised by the task is raised here, its
actor and chunk named.

Ray is imported on first use (``pip install "dgtorch[ray]"``). Without an address, a local
instance is started that listens on 127.0.0.1 only, with no dashboard; with one, the cluster
is joined. Ray's control plane is not a security boundary: see docs/ray.md. The connection
itself (``connect``, ``disconnect``, ``import_ray``, ...) is ``dgtorch.ray_session``'s; its
names are importable from here too.
"""

from __future__ import annotations

import functools
import math
import os
import socket
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, NoReturn, overload

import numpy as np
import torch

from dgtorch.interfaces import Task
from dgtorch.ray_session import LOOPBACK_ENV, connect, disconnect, import_ray, machine_cores, parse_address
from dgtorch.task import Evaluation, check_task_output, describe_callable, task_noise_arguments

if TYPE_CHECKING:
    from types import ModuleType

    from ray.exceptions import ObjectLostError, RayActorError, RayTaskError

__all__ = ["DEFAULT_MAX_RETRIES", "LOOPBACK_ENV", "RayEvaluationError", "RayTask", "connect", "disconnect",
           "from_wire", "import_ray", "machine_cores", "parse_address", "to_wire"]

DEFAULT_MAX_RETRIES = 3  # resubmissions of one chunk whose actor died, per evaluate call


class RayEvaluationError(RuntimeError):
    """A batch could not be evaluated on Ray: a chunk whose actors kept dying, actors that
    could not start, or (before Python 3.11, which cannot annotate an exception) a task's
    exception, named with its actor and chunk."""


# ------------------------------------------------------------------------ the actors
@overload
def to_wire(tensor: torch.Tensor) -> np.ndarray | torch.Tensor: ...


@overload
def to_wire(tensor: None) -> None: ...


def to_wire(tensor: torch.Tensor | None) -> np.ndarray | torch.Tensor | None:
    """A CPU tensor as Ray sends it fastest: a numpy array (same bytes; Ray pickles arrays
    out of band), or the tensor itself for a dtype numpy lacks (bfloat16, ...)."""
    if tensor is None:
        return None
    try:
        return np.ascontiguousarray(tensor.detach().cpu().numpy())
    except TypeError:
        return tensor.detach().cpu().clone()


@overload
def from_wire(value: np.ndarray | torch.Tensor) -> torch.Tensor: ...


@overload
def from_wire(value: None) -> None: ...


def from_wire(value: np.ndarray | torch.Tensor | None) -> torch.Tensor | None:
    """``to_wire``'s output back as a tensor (a copy: arrays from Ray's store are read-only)."""
    if value is None or isinstance(value, torch.Tensor):
        return value
    return torch.from_numpy(np.array(value))


def _describe(obj: object) -> str:
    """A short name for a task or factory in error messages."""
    if isinstance(obj, functools.partial):
        text = repr(obj)
        return text if len(text) <= 160 else text[:157] + "..."
    if isinstance(obj, type):
        return f"class {obj.__qualname__}"
    if callable(obj) and not isinstance(obj, Task):
        return describe_callable(obj)
    return f"{type(obj).__qualname__} instance"


def _is_factory(obj: object) -> bool:
    """A class, or a callable that is not itself a task."""
    return isinstance(obj, type) or (callable(obj) and not isinstance(obj, Task))


def _build(source: Any, is_factory: bool):
    """The task: ``source()`` for a factory, else ``source``; TypeError unless it is a task."""
    task = source() if is_factory else source
    if isinstance(task, type) or not isinstance(task, Task):
        raise TypeError(f"{_describe(source)} {'returned' if is_factory else 'is'} {type(task).__qualname__}, "
                        f"not a task (name, genotype_dim, descriptor_dim, fitness_range, grid, phenotype, "
                        f"evaluate: dgtorch.interfaces.Task)")
    return task


class _TaskHost:
    """The body of one Ray actor (it runs in the actor's process): builds the task once,
    with ``threads`` torch threads, then evaluates the chunks it is sent.

    A failure to build is kept and reported by ``ready`` and ``evaluate`` (an actor whose
    constructor raises would look like a dead one and be replaced again and again)."""

    def __init__(self, payload: bytes, is_factory: bool, slot: int, threads: int) -> None:
        self.slot, self.name, self.task, self.error = slot, "task", None, None
        try:
            torch.set_num_threads(threads)
            self.task = _build(import_ray().cloudpickle.loads(payload), is_factory)
            self.name = self.task.name
        except Exception as error:  # noqa: BLE001 (reported by ready/evaluate)
            self.error = error

    def __repr__(self) -> str:
        return f"TaskHost({self.name!r}, actor {self.slot})"

    def ready(self) -> tuple[int, str, str | None]:
        """``(pid, host name, the build error as text or None)``."""
        return os.getpid(), socket.gethostname(), None if self.error is None else repr(self.error)

    def evaluate(self, phenotypes: np.ndarray | torch.Tensor, keys: np.ndarray | torch.Tensor | None = None
                 ) -> tuple[np.ndarray | torch.Tensor, np.ndarray | torch.Tensor, np.ndarray | torch.Tensor]:
        """``(b, P)`` phenotypes (and ``(b,)`` int64 keys), as ``to_wire`` sends them ->
        ``(fitness (b,), descriptors (b, d), valid (b,))``, checked, as ``to_wire`` sends them."""
        if self.task is None:
            raise RuntimeError(f"building the task in this actor failed: {self.error!r}") from self.error
        phenotypes, keys = from_wire(phenotypes), from_wire(keys)
        raw = self.task.evaluate(phenotypes) if keys is None else self.task.evaluate(phenotypes, keys=keys)
        check_task_output(raw, phenotypes.shape[0], self.task.descriptor_dim, source=self.name)
        return to_wire(raw.fitness), to_wire(raw.descriptors), to_wire(raw.valid)


@functools.lru_cache(maxsize=1)
def _remote_host_class():
    return import_ray().remote(_TaskHost)


@dataclass
class _Flight:
    """A chunk in flight: its index, the actor slot evaluating it, when it was sent."""

    chunk: int
    slot: int
    sent: float
    timed_out: bool = False


# -------------------------------------------------------------------------- the task
class RayTask:
    """A task whose ``evaluate`` runs on a pool of Ray actors (see the module docstring).

    Attributes (from the local copy ``local``): ``name``, ``genotype_dim``,
    ``descriptor_dim``, ``fitness_range``, ``grid``; other public attributes the task has
    (``config()``, ``metric_points``, ...) are read from the local copy too. ``evaluate``
    takes ``keys=`` exactly when the task's does (``NoisyEvaluator`` reads the signature: a
    stand-in that took keys for a task that does not would draw keys from the loop's
    generator and change the run). ``chunk_size``, ``max_retries`` and ``chunk_timeout_s``
    may be changed between calls; ``restarts`` counts the actors replaced.

    Use it as a context manager, or call ``close()``: it kills the actors and gives back
    the local Ray instance (shut down with its last holder, only if this module started it).

    Args:
        task: a zero-argument factory that returns the task (a class, a module-level
            function, ``functools.partial(tasks.make_task, "hexapod", backend="native",
            workers=1)``), or a task instance; it must pickle (Ray sends it to each actor,
            which builds or unpickles its own task once). It is also called here once.
        actors: number of actors (default: the cluster's CPUs over each actor's ``num_cpus``).
        address: the Ray to use (``connect``): None for this process's or a new local one.
        num_cpus: CPUs of a new local instance (default: this machine's cores).
        chunk_size: most rows per chunk (default: ``ceil(B / actors)``, one chunk per actor);
            smaller chunks balance uneven actors, each costs a round trip.
        max_retries: resubmissions of a chunk whose actor died, per call (then
            ``RayEvaluationError``).
        chunk_timeout_s: an actor busy with one chunk longer than this is killed, replaced and
            the chunk resubmitted (a hung simulator); None: wait forever.
        threads: torch threads in each actor (default 1: one core per actor).
        actor_options: Ray options of each actor (``num_cpus`` (default 1), ``num_gpus``,
            ``resources``, ``runtime_env``, ...).
        start_timeout_s: how long to wait for the actors to start.

    Raises:
        TypeError: not a task or factory, a task whose ``evaluate`` takes ``generator=``, or a
            task or factory that does not pickle (named).
        ConnectionError: ``address`` cannot be reached (named).
        RayEvaluationError: the actors could not start or build the task.
    """

    def __init__(self, task: Task | Callable[[], Task], actors: int | None = None, *, address: str | None = None,
                 num_cpus: int | None = None, chunk_size: int | None = None,
                 max_retries: int = DEFAULT_MAX_RETRIES, chunk_timeout_s: float | None = None,
                 threads: int = 1, actor_options: dict | None = None, start_timeout_s: float = 300.0) -> None:
        if actors is not None and int(actors) < 1:
            raise ValueError(f"actors must be >= 1, got {actors}")
        if int(threads) < 1 or int(max_retries) < 0:
            raise ValueError(f"threads must be >= 1 and max_retries >= 0, got {threads} and {max_retries}")
        self.hosts: list = []
        self.holds_share, self.closed = False, False
        self.chunk_size, self.max_retries, self.chunk_timeout_s = chunk_size, int(max_retries), chunk_timeout_s
        self.threads, self.restarts, self.start_timeout_s = int(threads), 0, float(start_timeout_s)
        self.actor_options = {"num_cpus": 1, **(actor_options or {})}
        self.is_factory = _is_factory(task)
        self.source = _describe(task)
        self.local = _build(task, self.is_factory)
        self.name, self.genotype_dim = self.local.name, self.local.genotype_dim
        self.descriptor_dim, self.fitness_range, self.grid = (self.local.descriptor_dim, self.local.fitness_range,
                                                              self.local.grid)
        try:
            self.takes_keys = self._noise_by_keys()
            payload = self._pickled(task)
            self.holds_share = connect(address, num_cpus)
            self._start(payload, actors)
        except BaseException:
            self.close()
            raise
        if not self.takes_keys:  # the signature NoisyEvaluator reads: no keys=
            # per instance on purpose (no typed form): the signature read depends on the task
            self.evaluate = self._evaluate_without_keys  # type: ignore[method-assign, assignment]

    def _noise_by_keys(self) -> bool:
        """Whether the task's ``evaluate`` takes ``keys=``; TypeError if it takes ``generator=``."""
        takes_generator, takes_keys = task_noise_arguments(self.local)
        if takes_generator:
            raise TypeError(f"task {self.name!r} ({self.source}) cannot be evaluated on Ray: its evaluate takes "
                            f"generator= (or **kwargs), and a torch.Generator cannot be split across processes. "
                            f"Let evaluate take keys= instead (int64 keys (B,), one per row; draw with "
                            f"dgtorch.noise.keyed_normal(splitmix64(keys ^ MY_CONSTANT), count)): keys are cut "
                            f"into chunks with the rows")
        return takes_keys

    def _pickled(self, task: Task | Callable[[], Task]) -> bytes:
        what = "task factory" if self.is_factory else "task"
        try:
            return import_ray().cloudpickle.dumps(task)
        except Exception as error:  # noqa: BLE001 (pickling raises TypeError, PicklingError, AttributeError, ...)
            raise TypeError(f"the {what} {self.source} cannot be pickled, so Ray cannot send it to its actors: "
                            f"{type(error).__name__}: {error}. Pass a class, a module-level function or a "
                            f"functools.partial of one with picklable arguments, and build unpicklable state "
                            f"(open files, locks, processes, simulator handles) inside the factory") from error

    def _start(self, payload: bytes, actors: int | None) -> None:
        """Start the actors and wait until each has built its task."""
        ray = import_ray()
        if actors is None:
            per_actor = float(self.actor_options.get("num_cpus") or 1)
            actors = max(1, int(ray.cluster_resources().get("CPU", 1) // per_actor))
        self.payload = ray.put(payload)
        self.hosts = [self._spawn(slot) for slot in range(int(actors))]
        try:
            answers = ray.get([host.ready.remote() for host in self.hosts], timeout=self.start_timeout_s)
        except ray.exceptions.GetTimeoutError as error:
            raise RayEvaluationError(f"{len(self.hosts)} Ray actors for task {self.name!r} did not start within "
                                     f"{self.start_timeout_s:g} s (each asks {self.actor_options}; free now: "
                                     f"{ray.available_resources()}): ask for fewer actors or fewer CPUs each"
                                     ) from error
        except ray.exceptions.RayActorError as error:
            raise RayEvaluationError(f"a Ray actor for task {self.name!r} died while starting: {error}") from error
        for slot, (pid, host, failure) in enumerate(answers):
            if failure is not None:
                raise RayEvaluationError(f"building task {self.name!r} from {self.source} failed in Ray actor "
                                         f"{slot} (pid {pid} on {host}): {failure}")

    def _spawn(self, slot: int):
        return _remote_host_class().options(**self.actor_options).remote(self.payload, self.is_factory, slot,
                                                                          self.threads)

    @property
    def actors(self) -> tuple:
        """The actor handles, by slot (a replaced actor's slot holds its replacement)."""
        return tuple(self.hosts)

    def phenotype(self, genotypes: torch.Tensor) -> torch.Tensor:
        """``(B, G)`` genotypes -> ``(B, P)`` phenotypes, the local copy's map (in this process)."""
        return self.local.phenotype(genotypes)

    def chunks(self, rows: int) -> list[slice]:
        """The ordered chunks of a batch of ``rows`` rows (one, empty, for an empty batch)."""
        size = self.chunk_size if self.chunk_size is not None else math.ceil(rows / max(1, len(self.hosts)))
        size = max(1, int(size))
        return [slice(start, min(start + size, rows)) for start in range(0, rows, size)] or [slice(0, 0)]

    def evaluate(self, phenotypes: torch.Tensor, keys: torch.Tensor | None = None) -> Evaluation:
        """``(B, P)`` phenotypes (and ``(B,)`` int64 keys, for a task that takes them) ->
        the task's raw ``Evaluation``: fitness ``(B,)``, descriptors ``(B, d)``, valid ``(B,)``
        bool, in row order, on the device of ``phenotypes`` (dtypes as the task returns them).

        Raises:
            Exception: the task's own, with its remote traceback and a note naming the actor
                and the chunk (Python >= 3.11; before: a ``RayEvaluationError`` from it).
            RayEvaluationError: a chunk whose actors died more than ``max_retries`` times, or
                a replacement actor that could not start.
        """
        if not isinstance(phenotypes, torch.Tensor) or phenotypes.ndim != 2:
            raise TypeError(f"phenotypes must be a (B, P) tensor, got {type(phenotypes).__name__}")
        if keys is not None and not self.takes_keys:
            raise TypeError(f"task {self.name!r} does not take keys=")
        rows = phenotypes.shape[0]
        if keys is not None and keys.shape != (rows,):
            raise ValueError(f"keys must have shape ({rows},), got {tuple(keys.shape)}")
        if self.closed:
            raise RuntimeError(f"RayTask for {self.name!r} is closed")
        cpu = phenotypes.detach().cpu()
        parts = self._run(cpu, None if keys is None else keys.detach().cpu(), self.chunks(rows))
        fields = [torch.cat(column) if len(parts) > 1 else column[0] for column in zip(*parts)]
        device = phenotypes.device
        return Evaluation(*(field.to(device) for field in fields))

    def _evaluate_without_keys(self, phenotypes: torch.Tensor) -> Evaluation:
        """``evaluate`` for a task that takes no keys (same contract)."""
        return RayTask.evaluate(self, phenotypes)

    def _run(self, phenotypes: torch.Tensor, keys: torch.Tensor | None, slices: list[slice]) -> list[tuple]:
        """Evaluate every chunk, one in flight per actor, chunk ``i`` on actor ``i`` first;
        resubmit a chunk whose actor died. Returns each chunk's ``(fitness, descriptors,
        valid)`` in chunk order."""
        ray = import_ray()
        results: list = [None] * len(slices)
        attempts = [0] * len(slices)
        pending, free = deque(range(len(slices))), deque(range(len(self.hosts)))
        flights: dict = {}
        while pending or flights:
            while pending and free:
                chunk, slot = pending.popleft(), free.popleft()
                rows = slices[chunk]
                part_keys = None if keys is None else to_wire(keys[rows])
                ref = self.hosts[slot].evaluate.remote(to_wire(phenotypes[rows]), part_keys)
                flights[ref] = _Flight(chunk, slot, time.monotonic())
            for ref in self._wait(ray, flights):
                flight = flights.pop(ref)
                try:
                    results[flight.chunk] = tuple(from_wire(field) for field in ray.get(ref))
                except ray.exceptions.RayTaskError as error:
                    self._raise_task_error(error, flight, slices)
                except (ray.exceptions.RayActorError, ray.exceptions.ObjectLostError) as error:
                    self._replace(flight.slot)
                    attempts[flight.chunk] += 1
                    if attempts[flight.chunk] > self.max_retries:
                        raise RayEvaluationError(self._lost_message(flight, slices, attempts, error)) from error
                    pending.appendleft(flight.chunk)
                free.append(flight.slot)
        return results

    def _wait(self, ray: ModuleType, flights: dict) -> list:
        """Refs of finished chunks (at least one, unless a chunk timed out: its actor is then
        killed, and its ref finishes as a dead actor's on the next wait)."""
        timeout = None
        if self.chunk_timeout_s is not None:
            sent = [flight.sent for flight in flights.values() if not flight.timed_out]
            timeout = max(0.0, min(sent) + self.chunk_timeout_s - time.monotonic()) if sent else None
        ready, _ = ray.wait(list(flights), num_returns=1, timeout=timeout)
        if not ready and self.chunk_timeout_s is not None:
            now = time.monotonic()
            for flight in flights.values():
                if not flight.timed_out and now - flight.sent >= self.chunk_timeout_s:
                    flight.timed_out = True
                    ray.kill(self.hosts[flight.slot])
        return ready

    def _replace(self, slot: int) -> None:
        """A new actor in ``slot`` (the old one is killed if it still runs), waited for until it
        has built its task, so that a chunk's time (``chunk_timeout_s``) starts when it can run.

        Raises:
            RayEvaluationError: the new actor could not start or build the task.
        """
        ray = import_ray()
        try:
            ray.kill(self.hosts[slot])
        except Exception:  # noqa: BLE001 (already gone)
            pass
        self.hosts[slot] = self._spawn(slot)
        self.restarts += 1
        try:
            pid, host, failure = ray.get(self.hosts[slot].ready.remote(), timeout=self.start_timeout_s)
        except (ray.exceptions.GetTimeoutError, ray.exceptions.RayActorError) as error:
            raise RayEvaluationError(f"the Ray actor replacing actor {slot} of task {self.name!r} could not start "
                                     f"within {self.start_timeout_s:g} s: {type(error).__name__}: {error}") from error
        if failure is not None:
            raise RayEvaluationError(f"building task {self.name!r} from {self.source} failed in the Ray actor "
                                     f"replacing actor {slot} (pid {pid} on {host}): {failure}")

    def _chunk(self, flight: _Flight, slices: list[slice]) -> str:
        rows = slices[flight.chunk]
        return (f"chunk {flight.chunk + 1} of {len(slices)} (rows {rows.start}:{rows.stop} of a batch of "
                f"{slices[-1].stop})")

    def _actor(self, flight: _Flight) -> str:
        return f"Ray actor {flight.slot} of {len(self.hosts)}"

    def _raise_task_error(self, error: RayTaskError, flight: _Flight, slices: list[slice]) -> NoReturn:
        """Raise the task's own exception (with the remote traceback), a note naming where."""
        note = f"raised by task {self.name!r} in {self._actor(flight)}, {self._chunk(flight, slices)}"
        cause = error.as_instanceof_cause()
        if hasattr(cause, "add_note"):
            cause.add_note(note)
            raise cause from None
        raise RayEvaluationError(f"{note}: {error}") from error

    def _lost_message(self, flight: _Flight, slices: list[slice], attempts: list[int],
                      error: RayActorError | ObjectLostError) -> str:
        last = str(error).strip().splitlines()[0][:300] if str(error).strip() else type(error).__name__
        why = f" (the last one killed after chunk_timeout_s={self.chunk_timeout_s:g} s)" if flight.timed_out else ""
        return (f"task {self.name!r}: the Ray actors evaluating {self._chunk(flight, slices)} died "
                f"{attempts[flight.chunk]} times{why}, the last one {self._actor(flight)}; giving up after "
                f"max_retries={self.max_retries} resubmissions (last error: {last}). Its process crashes on "
                f"these rows (a segfault, os._exit, out of memory?) or the cluster is losing nodes")

    def close(self) -> None:
        """Kill the actors, close the local copy if the factory made it (its ``close()``, if
        any) and give back this task's share of a local Ray instance (see the class
        docstring); safe to call twice."""
        if self.closed:
            return
        self.closed = True
        hosts, self.hosts = self.hosts, []
        local_close = getattr(self.__dict__.get("local"), "close", None) if self.is_factory else None
        if local_close is not None:
            local_close()
        if hosts:
            ray = import_ray()
            for host in hosts:
                try:
                    ray.kill(host)
                except Exception:  # noqa: BLE001 (already gone)
                    pass
        if self.holds_share:
            self.holds_share = False
            disconnect()

    def __enter__(self) -> "RayTask":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __getattr__(self, name: str) -> Any:
        # Only for attributes RayTask lacks: the local copy's public ones (config(), metric_points, ...).
        local = self.__dict__.get("local")
        if local is None or name.startswith("_"):
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        return getattr(local, name)

    def __repr__(self) -> str:
        return f"RayTask({self.name!r}, {len(self.hosts)} actors, from {self.source})"
