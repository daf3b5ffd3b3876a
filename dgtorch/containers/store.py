"""A container's storage: cells of fixed depth as flat tensors, and the writes into them.

Every container stores, for ``R`` replications of ``C`` cells of depth ``D``, flat buffers
(``CellStore``) that its public tensors (``genotypes (C, D, G)``, ``fitness (C, D)``,
``descriptors (C, D, d)``, ``counts (C,)``, with a leading ``R`` axis when built with
``replications=R``) are views of. Each buffer carries one extra "scratch" row at the
end. Batched inserts write every row of a batch in one indexed store: rows that must not
land (invalid, or overwritten later in the same batch) are aimed at the scratch row,
which nothing ever reads. That keeps inserts free of data-dependent shapes: they cost the
same whatever the batch holds, and need no round trip to a GPU to size their outputs.

The row helpers here (``valid_rows_of``, ``write_rows``) are the insert rules' shared
steps; ``device_memory_bytes`` and ``free_memory_below`` size a store against the memory
of its device before it is allocated.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dgtorch.checks import finite, finite_rows
from dgtorch.memory import available_memory_bytes


@dataclass(frozen=True)
class CellStore:
    """A container's flat storage: the one documented view that kernels, protocols and
    exporters read (they never reach into a container's private attributes).

    ``S = R*C*D`` slots and ``R*C`` cells, each buffer with one scratch row at the end
    (the last slot / cell) that batched writes aim discarded rows at and nothing reads:

    - ``genotypes (S + 1, G)``, ``fitness (S + 1,)`` (NaN in empty slots),
      ``descriptors (S + 1, d)``, all in the container's dtype;
    - ``counts (R*C + 1,)`` long: members of each cell, in slots ``0 .. counts-1``;
    - ``rejected (R,)`` long: invalid rows refused so far, per replication.

    The tensors are the container's own (writing to them writes the container).
    """

    genotypes: torch.Tensor
    fitness: torch.Tensor
    descriptors: torch.Tensor
    counts: torch.Tensor
    rejected: torch.Tensor
    depth: int
    num_cells: int  # C, cells of one replication

    @property
    def scratch_slot(self) -> int:
        """The slot that discarded rows are written to."""
        return self.fitness.shape[0] - 1

    @property
    def scratch_cell(self) -> int:
        """The cell that invalid rows are aimed at (its count stays 0)."""
        return self.counts.shape[0] - 1


def valid_rows_of(store: CellStore, cells: torch.Tensor, replication: torch.Tensor | None,
                  genotypes: torch.Tensor, fitness: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: the row has a cell (``cells >= 0``) and finite fitness and genotype;
    the others are counted in ``store.rejected`` (per ``replication``, or all in one)."""
    dtype = store.fitness.dtype
    # Checked in the container's dtype: a float64 value beyond float32's range is not stored as inf.
    valid = (cells >= 0) & finite(_as(fitness, dtype)) & finite_rows(_as(genotypes, dtype))
    invalid = ~valid
    if replication is None:
        store.rejected.add_(invalid.sum())
    else:
        store.rejected.index_add_(0, replication, invalid.long())
    return valid


def write_rows(store: CellStore, targets: torch.Tensor, genotypes: torch.Tensor, fitness: torch.Tensor,
               descriptors: torch.Tensor) -> None:
    """Store each row at flat slot ``targets (B,)``; losers point at the scratch slot."""
    dtype = store.fitness.dtype
    store.genotypes.index_copy_(0, targets, _as(genotypes, dtype))
    store.fitness.index_copy_(0, targets, _as(fitness, dtype))
    store.descriptors.index_copy_(0, targets, _as(descriptors, dtype))


def _as(values: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return values if values.dtype == dtype else values.to(dtype)


def device_memory_bytes(device: torch.device) -> int | None:
    """Memory that ``device`` can still allocate, in bytes (``dgtorch.memory``: what the
    kernel and the cgroup leave free on the CPU, the GPU's free memory on CUDA); None where
    it is not known."""
    return available_memory_bytes(device)


def free_memory_below(needed: int, device: torch.device) -> int | None:
    """The bytes ``device`` can still allocate (``device_memory_bytes``) when they are fewer
    than ``needed``; None when ``needed`` fits or the free memory is not known."""
    limit = device_memory_bytes(device)
    if limit is None or needed <= limit:
        return None
    return limit
