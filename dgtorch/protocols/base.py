"""What every evaluation protocol shares: the registry of protocols by name, the check of
the container it is handed, the count of evaluations per replication, and the plain insert
of evaluated rows.

A protocol declares the containers it accepts as a class attribute, ``accepts``: a tuple
of classes or runtime-checkable ``typing.Protocol``s (``dgtorch.interfaces.Container`` for
"any container with an ``add``"). ``check_container`` is the one place that enforces it.
"""

from __future__ import annotations

from typing import Any, Callable

import torch

from dgtorch.interfaces import Container
from dgtorch.registry import Registry
from dgtorch.types import Evaluation

# Protocols by the name a variant gives (``dgtorch.variants.VariantSpec.protocol``): each
# entry builds one from the variant's spec (its ``samples``, ...) and the loop's sampling
# size (evaluations per generation per replication, or None). Each protocol module
# registers its own.
PROTOCOLS: Registry[Callable[[Any, "int | None"], Any]] = Registry("evaluation protocol")

_ACCEPTED: set[tuple[tuple[type, ...], type]] = set()  # (accepts, container class) pairs that passed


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
    fitness = evaluation.fitness.masked_fill(~evaluation.valid, float("nan"))
    rep = replication if container.replications is not None else None
    container.add(genotypes, fitness, evaluation.descriptors, rep, generator=generator)

