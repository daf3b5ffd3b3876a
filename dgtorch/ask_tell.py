"""Ask/tell: drive any variant's loop from outside, one evaluation request at a time.

Every evaluation protocol is a generator of evaluation requests (``dgtorch.requests``),
and so is a generation of the loop (``MapElitesLoop.generation_requests``). ``step()``
answers each request with the loop's evaluator; ``AskTell`` runs the same generator, on
the caller's thread, up to its next request, hands that request out through ``ask()``
and resumes the generator with what ``tell()`` is given. It is the same program with the
same random draws: an ask/tell loop whose answers are the task's outputs gives the
container and evaluation counts ``step()`` gives, bit for bit. No thread is involved.

Two modes, chosen from the loop's evaluator:

- a ``NoisyEvaluator`` (what ``build_loop`` makes): ``tell`` takes the task's raw outputs;
  the evaluator still does everything after the task (``NoisyEvaluator.finish``: output
  checks, descriptor policy, counters and warnings, fitness normalisation, and synthetic
  noise if the loop adds any (the paper's tasks declare theirs; a task of your own gets
  none unless asked), from the loop's generator or from the request's keys);
- any other evaluator: ``tell`` takes the evaluation itself (normalised, noisy as the
  protocol expects); a keyed protocol's keys are in ``pending.keys``.

Protocols of your own: one written as a generator (``requests``, see
``dgtorch.protocols.base.RequestProtocol``) runs under ``AskTell`` as under ``step()``;
one that has only a ``__call__`` runs in ``step()`` only, and ``ask()`` refuses it with a
``RuntimeError``. The native drift kernel's exact run fetches samples from inside C, where
nothing can be handed out: under ``AskTell`` it takes its optimistic passes to the end
instead (``dgtorch.native.adaptive.adaptive_drift_run``), so its requests differ from
``step()``'s while its container and counts do not.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from dgtorch.interfaces import ContainerView
from dgtorch.loop import MapElitesLoop
from dgtorch.noise import NoisyEvaluator
from dgtorch.protocols.base import protocol_requests
from dgtorch.requests import Request, Requests, answering
from dgtorch.task import Evaluation, check_task_output

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["AskTell", "Request"]

# how a driven loop refuses step(), run(), state_dict() and load_state_dict() meanwhile
_DRIVER = ("driven by an AskTell with a generation in flight (a request is pending): answer it with tell() "
           "or close() the AskTell")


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
            descriptor_dim, fitness_range, grid) but neither ``phenotype`` nor ``evaluate``.
        budget: evaluations per replication; replications that spent it sit out later
            generations as in ``loop.run`` and ``done`` turns True. None: no limit.
    """

    def __init__(self, loop: MapElitesLoop, budget: int | None = None):
        if not isinstance(loop, MapElitesLoop):
            raise TypeError(f"AskTell drives a MapElitesLoop, got {type(loop).__name__}")
        self.loop = loop
        self.budget = None if budget is None else int(budget)
        self._generation: Requests[torch.Tensor] | None = None  # the generation in flight
        self._request: Request | None = None  # its request asked and not yet told

    # ------------------------------------------------------------- state
    @property
    def raw(self) -> bool:
        """Raw mode: the loop's evaluator is a ``NoisyEvaluator``, ``tell`` takes the task's
        raw outputs (else the evaluation itself)."""
        return isinstance(self.loop.evaluator, NoisyEvaluator)

    @property
    def container(self) -> ContainerView:
        return self.loop.container

    @property
    def evaluations(self) -> torch.Tensor:
        """``(R,)`` evaluations spent per replication (updated when a generation ends)."""
        return self.loop.evaluations

    @property
    def in_generation(self) -> bool:
        return self._generation is not None

    @property
    def done(self) -> bool:
        """Every replication spent ``budget`` (never, without a budget)."""
        return self.budget is not None and not self.in_generation and \
            not bool((self.loop.evaluations < self.budget).any())

    @property
    def pending(self) -> Request | None:
        """The request asked and not yet told, if any."""
        return self._request

    # --------------------------------------------------------- ask / tell
    def ask(self) -> torch.Tensor:
        """The genotypes ``(B, G)`` to evaluate next (``pending.keys`` has their keys).

        A request stays pending until told: asking again returns it again.

        Raises:
            RuntimeError: the budget is spent; the loop is in flight elsewhere (its own
                ``step()``, another ``AskTell``); its protocol has no ``requests``
                generator.
        """
        while self._request is None:
            if self.done:
                raise RuntimeError(f"the budget of {self.budget} evaluations per replication is spent: "
                                   f"ask() has nothing more to hand out (a new AskTell with a larger budget "
                                   f"can go on from here)")
            spent = self._start_generation()
            if spent is not None and not bool(spent.any()):
                # a generation that asked for nothing and spent nothing: asking again would loop forever
                raise RuntimeError("the loop's generation asked for no evaluation and spent none: nothing to "
                                   "hand out")
        return self._request.genotypes

    def tell(self, fitness: torch.Tensor | ArrayLike, descriptors: torch.Tensor | ArrayLike,
             valid: torch.Tensor | ArrayLike | None = None) -> None:
        """Answer the pending request; the generation runs on to its next request or its end.

        Args:
            fitness: ``(B,)`` float, the task's raw fitness (raw mode) or the evaluation's.
            descriptors: ``(B, d)`` float.
            valid: ``(B,)`` bool, False for rows that could not be evaluated (default: all
                valid; non-finite values count as invalid either way).

        Raises:
            RuntimeError: no request is pending.
            ValueError, TypeError: values of the wrong shape or dtype (the request stays
                pending); what the generation raises (it is then over).
        """
        request, generation = self._request, self._generation
        if request is None or generation is None:
            raise RuntimeError("tell() without a pending request: call ask() first")
        told = self._told(request, fitness, descriptors, valid)
        loop = self.loop
        evaluator = loop.evaluator
        with torch.inference_mode(loop.inference_mode), answering(None):  # as step() runs the generation
            if isinstance(evaluator, NoisyEvaluator):  # raw mode; an error here leaves the request pending
                told = evaluator.finish(request.genotypes, told, loop.generator, request.keys)
            self._resume(generation, told)

    def close(self) -> None:
        """Abandon the generation in flight, if any, at its pending request. The loop is
        then between generations again (``step()``, ``state_dict()``, ``ask()`` work) with
        the generation neither counted in ``evaluations`` nor in ``generation``; the
        container keeps what the generation changed before that request (nothing for the
        protocols that insert once their single request is answered; the members and
        offspring already inserted for the sampling protocols): a valid container, which
        a checkpoint taken between generations restores exactly."""
        generation, self._generation, self._request = self._generation, None, None
        if generation is not None:
            generation.close()  # raises GeneratorExit at its request: the loop's in_flight is cleared

    # ---------------------------------------------------------- internals
    def _told(self, request: Request, fitness: torch.Tensor | ArrayLike, descriptors: torch.Tensor | ArrayLike,
              valid: torch.Tensor | ArrayLike | None) -> Evaluation:
        """The told values as an ``Evaluation`` on the request's device, checked as a
        task's output would be."""
        genotypes = request.genotypes
        rows, device = genotypes.shape[0], genotypes.device
        if valid is None:
            valid = torch.ones(rows, dtype=torch.bool, device=device)
        told = Evaluation(torch.as_tensor(fitness, device=device), torch.as_tensor(descriptors, device=device),
                          torch.as_tensor(valid, device=device))
        check_task_output(told, rows, self.loop.container.descriptor_dim, source="tell()")
        return told

    def _start_generation(self) -> torch.Tensor | None:
        """Start a generation and run it to its first request; returns what it spent if
        it ended without one (else None)."""
        loop = self.loop
        if loop.in_flight is not None:
            raise RuntimeError(f"this loop is {loop.in_flight} before calling ask()")
        if protocol_requests(loop.protocol) is None:
            raise RuntimeError(f"AskTell drives protocols written as request generators; the loop's protocol "
                               f"({type(loop.protocol).__name__}) has only a __call__: give it a requests() "
                               f"generator (docs/api/protocols.md) or run the loop with step()")
        active = None
        if self.budget is not None and loop.generation > 0:
            active = loop.evaluations < self.budget
        with torch.inference_mode(loop.inference_mode), answering(None):
            return self._resume(loop.generation_requests(active, driver=_DRIVER), None)

    def _resume(self, generation: Requests[torch.Tensor], answer: Evaluation | None) -> torch.Tensor | None:
        """Run ``generation`` (sent ``answer``, or started) up to its next request, or to
        its end (returns what it spent then). The caller runs it as ``step()`` does: under
        the loop's inference mode, and with code that cannot yield told that nothing
        answers at once (``dgtorch.requests.answering``)."""
        self._generation, self._request = None, None  # until it asks again: nothing pending
        try:
            request = next(generation) if answer is None else generation.send(answer)
        except StopIteration as ended:  # the loop is between generations
            return ended.value
        self._generation, self._request = generation, request
        return None
