"""Ask/tell: drive any variant's loop from outside, one evaluation request at a time.

The loop and its evaluation protocols call their evaluator (adaptive sampling calls it
many times a generation, with requests that depend on earlier answers). ``AskTell``
turns that around without a second form of any protocol: the generation runs, unchanged,
in a worker thread whose evaluator hands each request out through ``ask()`` and waits for
``tell()``. Only one side runs at a time, so the run is the same program with the same
random draws: an ask/tell loop whose answers are the task's outputs gives the container
``step()`` gives, bit for bit.

Two modes, chosen from the loop's evaluator:

- a ``NoisyEvaluator`` (what ``build_loop`` makes): ``tell`` takes the task's raw outputs;
  the evaluator still normalises the fitness, applies its descriptor policy and adds the
  paper's noise (from the loop's generator or from the request's keys);
- any other evaluator: ``tell`` takes the evaluation itself (normalised, noisy as the
  protocol expects); a keyed protocol's keys are in ``request.keys``.
"""

from __future__ import annotations

import atexit
import threading
import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, cast

import torch

from dgtorch.interfaces import ContainerView, Evaluator, Task
from dgtorch.loop import MapElitesLoop
from dgtorch.task import Evaluation, check_task_output

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from dgtorch.noise import NoisyEvaluator

__all__ = ["AskTell", "Request"]

# how a driven loop refuses step(), run(), state_dict() and load_state_dict() meanwhile
_DRIVER = ("driven by an AskTell with a generation in flight (a request is pending): answer it with tell() "
           "or close() the AskTell")


@dataclass(frozen=True)
class Request:
    """What ``ask()`` hands out: ``genotypes (B, G)`` in ``[0, 1]`` (apply your task's
    phenotype map), and the int64 ``keys (B,)`` of a keyed request (adaptive sampling) or
    None. In raw mode the keys are for information: the evaluator draws the noise."""

    genotypes: torch.Tensor
    keys: torch.Tensor | None


class _Cancelled(Exception):
    """Raised inside the worker to unwind a generation that ``close()`` abandons."""


class _Worker:
    """A thread that runs the generations it is handed, one at a time, and hands each of
    their evaluator calls out as a request (one thread for a driver's life: a new thread
    per generation would pay torch's per-thread start-up every time)."""

    def __init__(self) -> None:
        self.condition = threading.Condition()
        self.request: Request | None = None  # asked, not yet told
        self.answer: Evaluation | None = None
        self.job: Callable[[], None] | None = None  # the generation to run
        self.running = False  # a generation is in flight
        self.error: BaseException | None = None
        self.cancelled = False
        self.stopped = False
        self.thread = threading.Thread(target=self._serve, name="dgtorch-ask-tell", daemon=True)
        self.thread.start()
        _LIVE_WORKERS.add(self)

    def _serve(self) -> None:
        while True:
            with self.condition:
                self.condition.wait_for(lambda: self.job is not None or self.stopped)
                if self.stopped:
                    return
                job = self.job
            assert job is not None  # woken, not stopped: handed a job
            error = None
            try:
                job()
            except _Cancelled:
                pass
            except BaseException as raised:  # handed to the caller's thread
                error = raised
            with self.condition:
                self.job, self.request, self.answer = None, None, None
                self.running, self.cancelled, self.error = False, False, error
                self.condition.notify_all()

    # -- caller side
    def start(self, job: Callable[[], None]) -> None:
        with self.condition:
            self.job, self.running, self.error = job, True, None
            self.condition.notify_all()

    def wait_for_request(self) -> None:
        """Wait until the generation asks or ends."""
        with self.condition:
            self.condition.wait_for(lambda: self.request is not None or not self.running)

    def give(self, answer: Evaluation) -> None:
        with self.condition:
            self.request, self.answer = None, answer
            self.condition.notify_all()

    def cancel(self) -> None:
        """Unwind the generation in flight, if any, and wait for it."""
        with self.condition:
            if self.running:
                self.cancelled = True
                self.condition.notify_all()
                self.condition.wait_for(lambda: not self.running)
            self.error = None

    def stop(self, wait: bool = False) -> None:
        with self.condition:
            self.stopped = self.cancelled = True
            self.condition.notify_all()
        if wait and self.thread is not threading.current_thread():
            self.thread.join(timeout=5.0)

    # -- worker side
    def evaluate(self, genotypes: torch.Tensor, keys: torch.Tensor | None) -> Evaluation:
        """Post a request and wait for its answer."""
        with self.condition:
            self.request, self.answer = Request(genotypes, keys), None
            self.condition.notify_all()
            self.condition.wait_for(lambda: self.answer is not None or self.cancelled)
            if self.cancelled:
                raise _Cancelled()
            answer, self.answer = self.answer, None
            assert answer is not None  # woken, not cancelled: answered
            return answer


_LIVE_WORKERS: "weakref.WeakSet[_Worker]" = weakref.WeakSet()


@atexit.register
def _stop_workers() -> None:
    # a worker thread still parked at interpreter exit can abort torch's teardown
    for worker in list(_LIVE_WORKERS):
        worker.stop(wait=True)


class _ExternalTask:
    """The loop's task with ``evaluate`` answered through ``tell`` (raw mode). The
    phenotype map is the identity: the caller gets genotypes and maps them itself."""

    def __init__(self, task: Task, caller: "_ExternalEvaluator"):
        self.name, self.grid = task.name, task.grid
        self.genotype_dim, self.descriptor_dim = task.genotype_dim, task.descriptor_dim
        self.fitness_range = task.fitness_range
        self._caller = caller
        self.keys: torch.Tensor | None = None  # the keys of the evaluator call in flight

    def phenotype(self, genotypes: torch.Tensor) -> torch.Tensor:
        return genotypes

    def evaluate(self, phenotypes: torch.Tensor) -> Evaluation:
        return self._caller.exchange.evaluate(phenotypes, self.keys)


class _ExternalEvaluator:
    """Raw mode: the loop's ``NoisyEvaluator`` around an ``_ExternalTask``, noting each
    call's keys so the request can show them. Evaluator mode: every call is a request."""

    def __init__(self, worker: _Worker, noisy_evaluator: NoisyEvaluator | None = None):
        self.exchange = worker
        self._task: _ExternalTask | None = None
        self._evaluator = None
        if noisy_evaluator is not None:
            self._task = _ExternalTask(noisy_evaluator.task, self)
            self._evaluator = noisy_evaluator.with_task(self._task)

    def __call__(self, genotypes: torch.Tensor, generator: torch.Generator | None = None,
                 keys: torch.Tensor | None = None) -> Evaluation:
        if self._evaluator is None:
            return self.exchange.evaluate(genotypes, keys)
        assert self._task is not None  # set with _evaluator
        self._task.keys = keys
        return self._evaluator(genotypes, generator, keys=keys)


class AskTell:
    """Drive ``loop`` (any variant, any number of replications) by ask and tell.

    ``ask()`` returns the genotypes ``(B, G)`` of the next request (offspring, or the
    re-evaluations a sampling protocol needs; ``pending`` is the whole ``Request``, keys
    included), ``tell(fitness, descriptors, valid=None)`` answers it; a generation
    ends when its protocol asks nothing more, and ``tell`` returns then with the container
    updated. Between generations (``in_generation`` False) the loop is consistent:
    ``loop.state_dict()`` checkpoints it, ``loop.step()`` may be mixed in. While a request
    is pending, the loop's ``step``, ``run``, ``state_dict`` and ``load_state_dict`` raise a
    RuntimeError (``loop.in_flight`` says why): ``tell()`` or ``close()`` first.

    Args:
        loop: a ``MapElitesLoop`` (e.g. ``build_loop(name, task)``). With a
            ``NoisyEvaluator``, ``task`` needs its attributes (name, genotype_dim,
            descriptor_dim, fitness_range, grid) but not ``evaluate``.
        budget: evaluations per replication; replications that spent it sit out later
            generations as in ``loop.run`` and ``done`` turns True. None: no limit.
    """

    def __init__(self, loop: MapElitesLoop, budget: int | None = None):
        if not isinstance(loop, MapElitesLoop):
            raise TypeError(f"AskTell drives a MapElitesLoop, got {type(loop).__name__}")
        self.loop = loop
        self.budget = None if budget is None else int(budget)
        self.raw = hasattr(loop.evaluator, "with_task")
        self._worker: _Worker | None = None  # started by the first ask()
        self._proxy: _ExternalEvaluator | None
        self._proxy_of: Evaluator | None
        self._proxy, self._proxy_of = None, None  # the evaluator the worker's loop calls, and whose

    # ------------------------------------------------------------- state
    @property
    def container(self) -> ContainerView:
        return self.loop.container

    @property
    def evaluations(self) -> torch.Tensor:
        """``(R,)`` evaluations spent per replication (updated when a generation ends)."""
        return self.loop.evaluations

    @property
    def in_generation(self) -> bool:
        return self._worker is not None and self._worker.running

    @property
    def done(self) -> bool:
        """Every replication spent ``budget`` (never, without a budget)."""
        return self.budget is not None and not self.in_generation and \
            not bool((self.loop.evaluations < self.budget).any())

    @property
    def pending(self) -> Request | None:
        """The request asked and not yet told, if any."""
        return None if self._worker is None else self._worker.request

    # --------------------------------------------------------- ask / tell
    def ask(self) -> torch.Tensor:
        """The genotypes ``(B, G)`` to evaluate next (``pending.keys`` has their keys).

        A request stays pending until told: asking again returns it again.

        Raises:
            RuntimeError: the budget is spent.
        """
        while self.pending is None:
            if self.done:
                raise RuntimeError(f"the budget of {self.budget} evaluations per replication is spent")
            self._start_generation()
            assert self._worker is not None  # started by _start_generation
            self._worker.wait_for_request()
            self._raise_if_failed()
        return self.pending.genotypes

    def tell(self, fitness: torch.Tensor | ArrayLike, descriptors: torch.Tensor | ArrayLike,
             valid: torch.Tensor | ArrayLike | None = None) -> None:
        """Answer the pending request.

        Args:
            fitness: ``(B,)`` float, the task's raw fitness (raw mode) or the evaluation's.
            descriptors: ``(B, d)`` float.
            valid: ``(B,)`` bool, False for rows that could not be evaluated (default: all
                valid; non-finite values count as invalid either way).
        """
        request = self.pending
        if request is None:
            raise RuntimeError("tell() without a pending request: call ask() first")
        assert self._worker is not None  # a pending request is the worker's
        self._worker.give(self._answer(request, fitness, descriptors, valid))
        self._worker.wait_for_request()
        self._raise_if_failed()

    def close(self) -> None:
        """Abandon the generation in flight, if any (its container changes so far stay:
        restore a checkpoint taken between generations to undo them)."""
        if self._worker is not None:
            self._worker.cancel()

    def __del__(self):
        if getattr(self, "_worker", None) is not None:
            self._worker.stop()

    # ---------------------------------------------------------- internals
    def _answer(self, request: Request, fitness: torch.Tensor | ArrayLike, descriptors: torch.Tensor | ArrayLike,
                valid: torch.Tensor | ArrayLike | None) -> Evaluation:
        """The told values as an ``Evaluation``, checked as a task's output would be."""
        genotypes = request.genotypes
        rows, device = genotypes.shape[0], genotypes.device
        if valid is None:
            valid = torch.ones(rows, dtype=torch.bool, device=device)
        valid = torch.as_tensor(valid, device=device)
        answer = Evaluation(torch.as_tensor(fitness, device=device), torch.as_tensor(descriptors, device=device), valid)
        check_task_output(answer, rows, self.loop.container.descriptor_dim, source="tell()")
        return answer

    def _start_generation(self) -> None:
        loop = self.loop
        if self._worker is None:
            self._worker = _Worker()
        active = None
        if self.budget is not None and loop.generation > 0:
            active = loop.evaluations < self.budget
        if self._proxy is None or self._proxy_of is not loop.evaluator:
            self._proxy_of = loop.evaluator
            # raw: the evaluator has with_task (a NoisyEvaluator, or one like it)
            self._proxy = _ExternalEvaluator(self._worker, cast("NoisyEvaluator", loop.evaluator) if self.raw else None)
        proxy, threads = self._proxy, torch.get_num_threads()

        def generation():
            # OpenMP's thread count is per thread and a new one starts at the default (all
            # cores), while torch.get_num_threads() reports the caller's: set it every time
            torch.set_num_threads(threads)
            own = loop.evaluator
            loop.evaluator = proxy
            try:
                loop.step(active, driver=_DRIVER)
            finally:
                loop.evaluator = own

        self._worker.start(generation)

    def _raise_if_failed(self) -> None:
        assert self._worker is not None  # called once a generation has started
        error = self._worker.error
        if error is not None and not self._worker.running:
            self._worker.error = None
            raise error
