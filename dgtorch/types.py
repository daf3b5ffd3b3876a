"""Records shared across the library's layers, at its very bottom: this module imports
nothing from dgtorch, so the contracts (``dgtorch.interfaces``) and the native seam
(``dgtorch/native/``) can name them without pointing an import, even a type-only one, at a
module above them.

- ``Evaluation``: the record a task or an evaluator returns (the library checks that it
  is one, so the contracts name the record itself).
- ``SelectionLike``, ``CellStoreLike``, ``AddResultLike``: the fields of the records the
  contracts hand out and only read, as read-only ``typing.Protocol``s. The records are
  ``dgtorch.selection.Selection``, ``dgtorch.containers.CellStore`` and
  ``dgtorch.containers.AddResult`` (frozen dataclasses that satisfy them), which live
  with the code that makes them.
- ``Offspring``, ``AdaptiveStats``, ``OptimisticPass``: what adaptive sampling's torch rule
  (``dgtorch.protocols.adaptive``) and its native forms (``dgtorch/native/adaptive.py``)
  exchange: the offspring after their first sample, and the diagnostics of one call.

Shapes: ``B`` rows, ``N`` drawn parents, ``n`` offspring, ``G`` genes, ``d`` descriptor
dimensions, ``R`` replications, ``C`` cells of a replication, ``S = R*C*D`` slots.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Protocol

import torch

__all__ = ["AdaptiveStats", "AddResultLike", "CellStoreLike", "Evaluation", "Offspring", "OptimisticPass",
           "SelectionLike"]


@dataclass(frozen=True)
class Evaluation:
    """One evaluation of a batch: fitness ``(B,)``, descriptors ``(B, d)``, valid ``(B,)`` bool.

    What a task's ``evaluate`` and an evaluator return (``dgtorch.task`` checks it is one);
    importable as ``dgtorch.Evaluation`` and ``dgtorch.task.Evaluation``."""

    fitness: torch.Tensor
    descriptors: torch.Tensor
    valid: torch.Tensor

    def __len__(self) -> int:
        return self.fitness.shape[0]


class SelectionLike(Protocol):
    """Parents drawn from a container (``dgtorch.selection.Selection``): ``genotypes (N, G)``,
    flat ``cells (N,)``, ``slots (N,)``, ``replication (N,)``, ``valid (N,)`` bool."""

    @property
    def genotypes(self) -> torch.Tensor: ...

    @property
    def cells(self) -> torch.Tensor: ...

    @property
    def slots(self) -> torch.Tensor: ...

    @property
    def replication(self) -> torch.Tensor: ...

    @property
    def valid(self) -> torch.Tensor: ...


class CellStoreLike(Protocol):
    """A container's flat storage (``dgtorch.containers.CellStore``): ``genotypes (S + 1, G)``,
    ``fitness (S + 1,)``, ``descriptors (S + 1, d)``, ``counts (R*C + 1,)``, ``rejected (R,)``
    (the last slot and cell are scratch rows nothing reads), the depth ``D``, the cells
    ``C`` of one replication, and the scratch slot and cell."""

    @property
    def genotypes(self) -> torch.Tensor: ...

    @property
    def fitness(self) -> torch.Tensor: ...

    @property
    def descriptors(self) -> torch.Tensor: ...

    @property
    def counts(self) -> torch.Tensor: ...

    @property
    def rejected(self) -> torch.Tensor: ...

    @property
    def depth(self) -> int: ...

    @property
    def num_cells(self) -> int: ...

    @property
    def scratch_slot(self) -> int: ...

    @property
    def scratch_cell(self) -> int: ...


class AddResultLike(Protocol):
    """What an ``add`` did with each row (``dgtorch.containers.AddResult``), all ``(B,)``
    bool: ``inserted``, ``survived`` (still stored after the whole batch), ``rejected``."""

    @property
    def inserted(self) -> torch.Tensor: ...

    @property
    def survived(self) -> torch.Tensor: ...

    @property
    def rejected(self) -> torch.Tensor: ...


@dataclass(frozen=True)
class Offspring:
    """Offspring after their first sample, all ``(n,)`` but ``genotypes (n, G)`` (the
    container's dtype) and ``sum_descriptors (n, d)``: ids, sample counts, float64 sums of
    their sampled fitness and descriptors, whether a sample was invalid, and the flat cell
    ``replication * C + cell`` of the first descriptor (-1 off the grid)."""

    genotypes: torch.Tensor
    uids: torch.Tensor
    samples: torch.Tensor
    sum_fitness: torch.Tensor
    sum_descriptors: torch.Tensor
    dead: torch.Tensor
    first_cell: torch.Tensor

    def rows(self, index: torch.Tensor) -> Offspring:
        """The offspring at ``index (k,)`` (long or bool), as a new record."""
        return Offspring(*(getattr(self, f.name)[index] for f in fields(self)))


@dataclass(frozen=True)
class OptimisticPass:
    """One optimistic pass of the native drift kernel (``dgtorch/native/adaptive.py``):
    samples it missed, requests it made, cells it backed up, whether its backup overflowed
    (``cut_short``), and the (lane, queue position) up to which it was exact and kept."""

    misses: int
    requests: int
    touched: int
    cut_short: bool
    kept_until: tuple[int, int]


@dataclass
class AdaptiveStats:
    """Diagnostics of one ``AdaptiveSampling`` call, filled by the call it is passed to
    (``protocol(..., stats=record)``; every field replaced): ``rounds``, the evaluator calls
    after the offspring's first samples (rounds of the torch protocol, fetches of the
    native kernels); ``passes``, the native drift kernel's optimistic passes (empty
    otherwise). Nothing in a run reads them; they change nothing."""

    rounds: int = 0
    passes: list[OptimisticPass] = field(default_factory=list)
