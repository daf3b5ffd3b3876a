"""What every evaluation protocol shares: the registry of protocols by name, the base of
the protocols written as request generators, the check of the container it is handed, the
count of evaluations per replication, and the plain insert of evaluated rows.

A protocol is written once, as a generator (``dgtorch.requests``):
``requests(container, genotypes, replication, generator)`` yields each evaluation it needs
as a ``Request`` and is sent the ``Evaluation`` back; it returns the ``(R,)`` evaluations
it spent. ``RequestProtocol`` gives it the callable form every protocol has,
``protocol(container, genotypes, replication, evaluator, generator)``, which drives that
generator with the evaluator. The loop's ``step()`` and ``AskTell`` drive ``requests``
themselves (``protocol_requests`` finds it); a protocol of your own that has only a
``__call__`` still runs in ``step()``, which calls it, but ``AskTell`` refuses it.

A protocol declares the containers it accepts as a class attribute, ``accepts``: a tuple
of classes or runtime-checkable ``typing.Protocol``s (``dgtorch.interfaces.Container`` for
"any container with an ``add``"). ``check_container`` is the one place that enforces it.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import torch

from dgtorch.interfaces import Container, ContainerView, Evaluator
from dgtorch.registry import Registry
from dgtorch.requests import Requests, drive, evaluator_answer
from dgtorch.scalars import scalar
from dgtorch.types import Evaluation

# Protocols by the name a variant gives (``dgtorch.variants.VariantSpec.protocol``): each
# entry builds one from the variant's spec (its ``samples``, ...) and the loop's sampling
# size (evaluations per generation per replication, or None). Each protocol module
# registers its own.
PROTOCOLS: Registry[Callable[[Any, "int | None"], Any]] = Registry("evaluation protocol")

_ACCEPTED: set[tuple[tuple[type, ...], type]] = set()  # (accepts, container class) pairs that passed
_DRIVEN: dict[type, bool] = {}  # protocol class -> whether its requests() is the protocol


class RequestProtocol:
    """Base of the protocols written as request generators: ``requests`` is the protocol,
    ``__call__`` drives it with an evaluator."""

    def requests(self, container: ContainerView, genotypes: torch.Tensor, replication: torch.Tensor,
                 generator: torch.Generator | None = None) -> Requests[torch.Tensor]:
        """Evaluate and insert ``genotypes (B, G)`` (``replication (B,)``), yielding each
        evaluation request; returns the ``(R,)`` evaluations spent."""
        raise NotImplementedError

    def __call__(self, container: ContainerView, genotypes: torch.Tensor, replication: torch.Tensor,
                 evaluator: Evaluator, generator: torch.Generator | None = None, **options: Any) -> torch.Tensor:
        """``requests(...)`` run to its end, each request answered by ``evaluator`` (called
        with ``generator``, or with the request's keys) -> ``(R,)`` evaluations spent.
        ``options``: the protocol's own keyword arguments of ``requests`` (``stats=``)."""
        return drive(self.requests(container, genotypes, replication, generator, **options),
                     evaluator_answer(evaluator, generator, container))


def protocol_requests(protocol: object) -> Callable[..., Requests[torch.Tensor]] | None:
    """``protocol.requests``, the generator form of the protocol, or None when it has none
    or its class overrides ``__call__`` below the class that defines ``requests`` (then
    ``__call__`` is what the protocol does: it is called, not driven)."""
    kind = type(protocol)
    driven = _DRIVEN.get(kind)
    if driven is None:
        mro = kind.__mro__

        def definer(name: str) -> int:  # how far up the class hierarchy ``name`` is defined
            return next((depth for depth, cls in enumerate(mro) if name in vars(cls)), len(mro))

        driven = callable(getattr(kind, "requests", None)) and definer("requests") <= definer("__call__")
        _DRIVEN[kind] = driven
    return getattr(protocol, "requests") if driven else None


def check_container(protocol: Any, container: object) -> None:
    """Raise a ``TypeError`` naming the protocol, the container given and the containers
    it accepts, unless ``container`` is an instance of one of ``protocol.accepts``.

    A container class that passed once is remembered: ``isinstance`` with a
    runtime-checkable ``Protocol`` reads every member of the instance (about 0.1 ms, a
    sizeable share of a small generation)."""
    accepts: tuple[type, ...] = protocol.accepts
    key = (accepts, type(container))
    if key in _ACCEPTED:
        return
    if not isinstance(container, accepts):
        names = " or ".join(f"{kind.__name__} ({kind.__module__})" for kind in accepts)
        raise TypeError(f"{type(protocol).__name__} accepts {names}; got {type(container).__name__}")
    _ACCEPTED.add(key)


def evaluations_per_replication(replication: torch.Tensor, per_row: int | torch.Tensor,
                                num_replications: int) -> torch.Tensor:
    """``(B,)`` replication ids -> ``(R,)`` evaluations, ``per_row`` each (int or ``(B,)``)."""
    if isinstance(per_row, int):
        if num_replications == 1:  # a lone run: no need to count rows per replication
            return torch.full((1,), replication.shape[0] * per_row, dtype=torch.long, device=replication.device)
        return torch.bincount(replication, minlength=num_replications) * per_row
    counts = torch.zeros(num_replications, dtype=torch.long, device=replication.device)
    return counts.index_add_(0, replication, per_row.long())


def insert_evaluated(container: Container, genotypes: torch.Tensor, evaluation: Evaluation,
                     replication: torch.Tensor, generator: torch.Generator | None) -> None:
    """``container.add`` of ``genotypes (B, G)`` with their evaluation (invalid rows get NaN
    fitness, which the container rejects and counts); ``replication (B,)`` is passed on
    only to a container built with replications."""
    fitness = torch.where(evaluation.valid, evaluation.fitness, scalar(math.nan, evaluation.fitness))
    rep = replication if container.replications is not None else None
    container.add(genotypes, fitness, evaluation.descriptors, rep, generator=generator)

