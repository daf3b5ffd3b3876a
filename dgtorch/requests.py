"""Evaluation requests: how a protocol asks for evaluations without calling an evaluator.

Every evaluation protocol is written once, as a generator that yields its requests and
receives each one's ``Evaluation`` back, and returns its result when it ends (a protocol:
the ``(R,)`` evaluations it spent)::

    def requests(self, container, genotypes, replication, generator=None):
        evaluation = yield Request(genotypes)          # keyed: Request(genotypes, keys)
        ...                                            # insert, ask again, ...
        return spent

Two kinds of driver run such a generator:

- ``drive(requests, answer)`` answers each request at once: ``MapElitesLoop.step()`` and a
  protocol's ``__call__`` with ``evaluator_answer``, which calls the evaluator exactly as
  the protocols always have (``evaluator(genotypes, generator)``, or
  ``evaluator(genotypes, keys=keys)`` for a keyed request) and checks its output
  (``dgtorch.task.check_evaluator_output``);
- ``dgtorch.ask_tell.AskTell`` hands each request out through ``ask()`` and resumes the
  generator with what ``tell()`` is given.

Both run the same program with the same random draws, one side at a time, on one thread.

**Answers at once.** Code that cannot yield, because it runs inside a C kernel's callback
(the native drift kernel's exact run, ``dgtorch/native/adaptive.py``), asks
``immediate_answer()`` for the answer of the driver running it: ``drive`` makes its
``answer`` known there while it runs the generator, ``AskTell`` makes None known. Given
None, such code takes a form that yields instead (same container, same counts).
"""

from __future__ import annotations

import contextvars
from dataclasses import dataclass
from typing import Callable, Generator, TypeVar

import torch

from dgtorch.task import check_evaluator_output
from dgtorch.types import Evaluation

__all__ = ["Answer", "Request", "Requests", "answering", "drive", "evaluator_answer", "immediate_answer"]

T = TypeVar("T")


@dataclass(frozen=True)
class Request:
    """One evaluation request: ``genotypes (B, G)`` in the genotype bounds, and the int64 ``keys
    (B,)`` of a keyed request (adaptive sampling: each row's noise is a fixed function of
    its key) or None (the noise comes from the loop's generator)."""

    genotypes: torch.Tensor
    keys: torch.Tensor | None = None


# A protocol's generator: yields Requests, is sent each one's Evaluation, returns a T.
Requests = Generator[Request, Evaluation, T]
Answer = Callable[[Request], Evaluation]  # a driver's answer to one request

_IMMEDIATE: contextvars.ContextVar[Answer | None] = contextvars.ContextVar("dgtorch_immediate_answer", default=None)


def immediate_answer() -> Answer | None:
    """The answer of the driver running the current generator, if it answers at once
    (``drive``); None under ``AskTell`` or outside any driver."""
    return _IMMEDIATE.get()


class answering:  # lower case: used as a function, ``with answering(answer):``
    """Make ``answer`` (or None: "requests are answered later") what ``immediate_answer()``
    returns inside the block. A driver wraps each resumption of its generator in it, so a
    generation resumed inside another driver's never sees that driver's answer. (A class
    rather than a ``contextlib`` generator: it wraps every request, so its cost counts.)"""

    __slots__ = ("answer", "token")

    def __init__(self, answer: Answer | None) -> None:
        self.answer = answer

    def __enter__(self) -> None:
        self.token = _IMMEDIATE.set(self.answer)

    def __exit__(self, *exc: object) -> None:
        _IMMEDIATE.reset(self.token)


def evaluator_answer(evaluator: Callable[..., object], generator: torch.Generator | None,
                     container: object) -> Answer:
    """The answer of an evaluator: ``evaluator(genotypes, generator)``, or
    ``evaluator(genotypes, keys=keys)`` for a keyed request, its output checked against
    the rows asked for and ``container.descriptor_dim`` (read at each call: a protocol
    checks its container before it asks anything)."""
    def answer(request: Request) -> Evaluation:
        genotypes = request.genotypes
        if request.keys is None:
            evaluation = evaluator(genotypes, generator)
        else:
            evaluation = evaluator(genotypes, keys=request.keys)
        return check_evaluator_output(evaluation, evaluator, genotypes.shape[0],
                                      getattr(container, "descriptor_dim"))
    return answer


def drive(requests: Requests[T], answer: Answer) -> T:
    """Run ``requests`` to its end, each request answered by ``answer``; returns the
    generator's return value. An error ``answer`` raises is raised inside the generator,
    at the request, as if its evaluator call had raised there (its clean-up runs)."""
    with answering(answer):
        try:
            request = next(requests)
            while True:
                try:
                    evaluation = answer(request)
                except BaseException as error:  # raised inside the generator, at its request
                    request = requests.throw(error)
                else:
                    request = requests.send(evaluation)
        except StopIteration as done:
            return done.value
