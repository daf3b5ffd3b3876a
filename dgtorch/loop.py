"""The MAP-Elites loop: select, mutate, evaluate, insert; R replications in one program.

Every tensor op of a generation works on the rows of all replications at once, so 50
replications cost one (bigger) program per generation rather than 50. Replications share
one random generator: each gets its own independent draws, distributed exactly like a
lone run (they are not bit-identical to lone runs with other seeds).
"""

from __future__ import annotations

from typing import Callable

import torch

from dgtorch.interfaces import ContainerView, EvaluationProtocol, Evaluator, Mutation, Selector
from dgtorch.memory import check_fits, evaluation_rows_bytes
from dgtorch.protocols import SingleEvaluation, evaluations_per_replication
from dgtorch.protocols.base import protocol_requests
from dgtorch.requests import Requests, drive, evaluator_answer, immediate_answer
from dgtorch.selection import default_selector

SEED_MIX = 0x9E3779B97F4A7C15  # decorrelates the metrics stream from the search stream
_OWN_STEP = ("running a generation of step() (this call comes from inside it: its evaluator, mutation, "
             "selector or protocol): let step() return")


def make_generator(seed: int, device: torch.device | str) -> torch.Generator:
    generator = torch.Generator(device=torch.device(device))
    generator.manual_seed(int(seed) % (2**63))
    return generator


class MapElitesLoop:
    """One QD algorithm run (or ``R`` of them): container + selector + mutation + evaluator.

    - ``container``: a grid container (``DeepGrid``, ``MapElitesGrid``, ...), possibly
      with ``replications=R``.
    - ``evaluator``: ``NoisyEvaluator`` (or any ``(B, G) -> Evaluation`` callable taking a
      generator).
    - ``mutation``: ``(B, G) -> (B, G)`` callable taking a generator.
    - ``selector``: parent selector (default: the paper's for the container's kind,
      ``dgtorch.selection.default_selector``).
    - ``protocol``: how offspring are evaluated and inserted (default one evaluation each).
    - ``batch_size``: offspring per generation per replication (reference: 100).
    - ``init_size``: uniform random genotypes evaluated first (reference: 200).
    - ``inference_mode``: generations run under ``torch.inference_mode`` (default), which
      skips autograd's bookkeeping (docs/performance.md measures the gain). An evaluator that
      needs autograd inside (gradient steps, say) needs ``inference_mode=False``.

    ``evaluations`` ``(R,)`` counts every evaluation of the search, re-evaluations made by
    a protocol included (metric re-evaluations are not counted).

    A generation is one generator of evaluation requests (``generation_requests``, built
    on the protocol's, ``dgtorch.requests``): ``step()`` answers each request with the
    evaluator, ``AskTell`` hands them out. While a generation runs (``in_flight`` is not
    None), ``step``, ``run``, ``initialise``, ``state_dict`` and ``load_state_dict`` raise a
    RuntimeError at once: a call made from inside the generation (its evaluator, say) or,
    for a loop driven by ``AskTell``, while a request is pending would otherwise re-enter
    the loop or capture a half-applied state.
    """

    _in_flight: str | None = None  # who runs the generation in flight (see ``in_flight``)

    def __init__(self, container: ContainerView, evaluator: Evaluator, mutation: Mutation,
                 selector: Selector | None = None, protocol: EvaluationProtocol | None = None, batch_size: int = 100,
                 init_size: int = 200, seed: int = 0, inference_mode: bool = True):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if init_size < 1:
            raise ValueError(f"init_size must be >= 1, got {init_size}")
        _check_parts(container, evaluator, mutation)
        rows = container.num_replications * max(int(batch_size), int(init_size))
        check_fits(evaluation_rows_bytes(rows, container.genotype_dim, getattr(container, "descriptor_dim", 1),
                                         getattr(container, "dtype", torch.float32)),
                   container.device, f"a generation of {max(int(batch_size), int(init_size)):,} genotypes x "
                   f"{container.num_replications} replication(s)", "use a smaller batch_size / init_size or fewer "
                   "replications")
        self.container = container
        self.evaluator = evaluator
        self.mutation = mutation
        self.selector = selector if selector is not None else default_selector(container)
        self.protocol = protocol if protocol is not None else SingleEvaluation()
        self.batch_size = int(batch_size)
        self.init_size = int(init_size)
        self.seed = int(seed)
        self.inference_mode = bool(inference_mode)
        device = container.device
        self.generator = make_generator(seed, device)
        self.metrics_generator = make_generator(seed ^ SEED_MIX, device)
        self.evaluations = torch.zeros(container.num_replications, dtype=torch.long, device=device)
        self.generation = 0  # 0: not initialised; 1: initial population done

    @property
    def in_flight(self) -> str | None:
        """Who runs the generation in flight, as ``step(driver=...)`` named it (None between
        generations)."""
        return self._in_flight

    def _refuse_in_flight(self, action: str) -> None:
        """Raise when a generation is in flight: ``action`` (e.g. ``"state_dict()"``) must wait."""
        if self._in_flight is not None:
            raise RuntimeError(f"this loop is {self._in_flight} before calling {action}")

    @property
    def num_replications(self) -> int:
        return self.container.num_replications

    @property
    def device(self) -> torch.device:
        return self.container.device

    def _replication_ids(self, per_replication: int) -> torch.Tensor:
        return torch.arange(self.num_replications, device=self.device).repeat_interleave(per_replication)

    def _random_genotypes(self, n: int) -> torch.Tensor:
        """``(n, G)`` uniform genotypes in the container's ``genotype_bounds`` (``[0, 1]^G``
        for a container without)."""
        uniform = torch.rand(n, self.container.genotype_dim, generator=self.generator,
                             device=self.device, dtype=self.container.dtype)
        bounds = getattr(self.container, "genotype_bounds", None)
        return uniform if bounds is None else bounds.from_unit(uniform)

    def initialise(self) -> None:
        """Evaluate ``init_size`` uniform genotypes per replication and insert them (the
        first ``step()``)."""
        self._refuse_in_flight("initialise()")
        if self.generation != 0:
            raise RuntimeError("the loop is already initialised")
        self.step()

    def step(self, active: torch.Tensor | None = None, *, driver: str | None = None) -> None:
        """One generation: ``batch_size`` offspring per replication (the first one evaluates
        the initial population), each evaluation request answered by the evaluator.

        ``active (R,)`` bool restricts the generation to some replications (the others
        draw nothing and spend nothing); by default all take part. A replication whose
        container is empty draws uniform random genotypes instead of parents.

        ``driver`` names who runs the generation, for ``in_flight`` and the error a call
        made meanwhile raises (``"this loop is {driver} before calling state_dict()"``).
        Default: this ``step()`` itself.

        Raises:
            RuntimeError: a generation is already in flight.
        """
        self._refuse_in_flight("step()")
        requests = self.generation_requests(active, driver=driver)
        with torch.inference_mode(self.inference_mode):
            drive(requests, evaluator_answer(self.evaluator, self.generator, self.container))

    def generation_requests(self, active: torch.Tensor | None = None, *,
                            driver: str | None = None) -> Requests[torch.Tensor]:
        """The generation ``step(active)`` runs, as a generator of its evaluation requests
        (``dgtorch.requests``: yields each ``Request``, is sent its ``Evaluation``) that
        returns the ``(R,)`` evaluations it spent; the container, ``evaluations`` and
        ``generation`` are updated as it goes and when it ends. From its start to its end
        (or until it is closed) the loop is in flight (``driver`` names who runs it).
        Whoever drives it runs each resumption under
        ``torch.inference_mode(loop.inference_mode)``, as ``step()`` does (a generator
        cannot hold that mode across its yields without leaking it to its driver), and
        inside ``dgtorch.requests.answering`` (its answer, or None).

        A protocol without a ``requests`` generator (one of your own with only a
        ``__call__``) is called with the loop's evaluator: only a driver that answers at
        once (``step()``) can run it.

        Raises:
            RuntimeError: a generation is already in flight (when it starts).
        """
        self._refuse_in_flight("generation_requests()")
        self._in_flight = _OWN_STEP if driver is None else driver
        try:
            if self.generation == 0:
                genotypes = self._random_genotypes(self.num_replications * self.init_size)
                replication = self._replication_ids(self.init_size)
            else:
                genotypes, replication = self._offspring(active)
            spent = yield from self._protocol_requests(genotypes, replication)
            self.evaluations += spent
            self.generation += 1
            return spent
        finally:
            self._in_flight = None

    def _offspring(self, active: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """A generation's offspring ``(B, G)`` and their replications ``(B,)``."""
        selection = self.selector(self.container, self.batch_size, self.generator)
        offspring = self.mutation(selection.genotypes, self.generator)
        if not bool(selection.valid.all()):  # rare: some replication has an empty container
            fresh = self._random_genotypes(offspring.shape[0])
            offspring = torch.where(selection.valid[:, None], offspring, fresh)
        replication = selection.replication
        if active is not None and not bool(active.all()):
            keep = active[replication]
            offspring, replication = offspring[keep], replication[keep]
        return offspring, replication

    def _protocol_requests(self, genotypes: torch.Tensor, replication: torch.Tensor) -> Requests[torch.Tensor]:
        """The protocol on ``genotypes (B, G)``: its requests, or a call of it (``(R,)``
        evaluations spent)."""
        requests = protocol_requests(self.protocol)
        if requests is not None:
            return (yield from requests(self.container, genotypes, replication, self.generator))
        if immediate_answer() is None:
            raise RuntimeError(f"the loop's protocol ({type(self.protocol).__name__}) has no requests() generator, "
                               f"so only step() can run it, not a driver that answers its requests later (AskTell)")
        return self.protocol(self.container, genotypes, replication, self.evaluator, self.generator)

    def run(self, budget: int, callback: Callable[[MapElitesLoop], object] | None = None) -> bool:
        """Step until every replication has spent ``budget`` evaluations.

        Replications that reach the budget sit out the following generations. This is the
        one budget loop: ``Experiment.run`` drives its metrics, checkpoints and stop
        requests through ``callback``.

        Args:
            budget: evaluations per replication.
            callback: ``callback(loop)`` runs after each step; a true return value stops
                the run there.

        Returns:
            True when every replication reached ``budget``, False when ``callback``
            stopped the run first.

        Raises:
            RuntimeError: a generation is in flight.
        """
        self._refuse_in_flight("run()")
        while True:
            active = self.evaluations < budget
            if not bool(active.any()):
                return True
            self.step(active if self.generation > 0 else None)
            if callback is not None and callback(self):
                return False

    # --------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """The loop's state between generations (RuntimeError while one is in flight)."""
        self._refuse_in_flight("state_dict()")
        return {
            "container": self.container.state_dict(),
            "generator": self.generator.get_state(),
            "metrics_generator": self.metrics_generator.get_state(),
            "evaluations": self.evaluations.clone(),
            "generation": self.generation,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore ``state_dict()`` (RuntimeError while a generation is in flight)."""
        self._refuse_in_flight("load_state_dict()")
        for key in ("container", "generator", "metrics_generator", "evaluations", "generation"):
            if key not in state:
                raise ValueError(f"loop state lacks {key!r}")
        evaluations = state["evaluations"]
        if not isinstance(evaluations, torch.Tensor) or evaluations.shape != self.evaluations.shape:
            raise ValueError("loop state has evaluation counters of the wrong shape")
        self.container.load_state_dict(state["container"])
        self.generator.set_state(state["generator"])
        self.metrics_generator.set_state(state["metrics_generator"])
        self.evaluations.copy_(evaluations)
        self.generation = int(state["generation"])


def _check_parts(container: object, evaluator: object, mutation: object) -> None:
    """Catch the common mix-ups of the loop's parts with an error that says what to do."""
    for name in ("num_replications", "genotype_dim", "device", "store"):
        if not hasattr(container, name):
            raise TypeError(f"container must be a grid container (DeepGrid, MapElitesGrid, ...), got "
                            f"{type(container).__name__} without {name!r}")
    if not callable(evaluator):
        kind = type(evaluator).__name__
        if hasattr(evaluator, "evaluate") and hasattr(evaluator, "grid"):
            raise TypeError(f"evaluator must be callable; {kind} looks like a task: wrap it as "
                            f"NoisyEvaluator(task) (or build the loop with build_loop(name, task))")
        raise TypeError(f"evaluator must be a callable (genotypes, generator) -> Evaluation, got {kind}")
    if not callable(mutation):
        raise TypeError(f"mutation must be a callable (genotypes, generator) -> genotypes, got "
                        f"{type(mutation).__name__} (e.g. PolynomialMutation(rate=0.1))")


__all__ = ["MapElitesLoop", "make_generator", "evaluations_per_replication"]
