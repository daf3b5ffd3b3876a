"""Native forms of the container rules (containers.c): the Deep-Grid and MAP-Elites
inserts, Deep-Grid's in-cell roulette, the uniform draw of filled cells and the Cartesian
cell index.

Each function takes the arguments of the torch rule it stands in for (named below) and
returns the same values; it checks what its loop assumes (dtypes, contiguity, sizes) and
allocates the outputs. ``store`` is a container's ``CellStore`` (public flat buffers).
"""

from __future__ import annotations

import ctypes
from typing import TYPE_CHECKING, cast

import torch

from dgtorch.native.loader import SUFFIX, library, ptr, require

if TYPE_CHECKING:  # type-only: the containers import this module (through dgtorch.kernels)
    from dgtorch.containers.base import CellStore
    from dgtorch.containers.map_elites import EliteScratch


def _check_store(store: CellStore) -> None:
    dtype = store.fitness.dtype
    require(dtype in SUFFIX, f"container dtype must be float32 or float64, got {dtype}")
    for tensor in (store.genotypes, store.fitness, store.descriptors, store.counts, store.rejected):
        require(tensor.is_contiguous() and tensor.is_cpu,
                "container storage must be contiguous CPU tensors")
    require(store.genotypes.dtype == dtype and store.descriptors.dtype == dtype, "mixed container dtypes")
    require(store.counts.dtype == torch.long and store.rejected.dtype == torch.long, "counts must be int64")


def _check_status(status: int, cells: torch.Tensor, num_cells: int) -> None:
    if status:  # the kernel refused the batch before writing anything
        raise ValueError(f"the grid returned cell id {int(cells[status - 1])} for row {status - 1}, "
                         f"outside [0, {num_cells}) and not -1")


def _insert_rows(store: CellStore, cells: torch.Tensor, replication: torch.Tensor | None, genotypes: torch.Tensor,
                 fitness: torch.Tensor, descriptors: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor, torch.Tensor]:
    """An insert's rows checked against the storage, in its dtype and contiguous."""
    _check_store(store)
    dtype = store.fitness.dtype
    slots = store.fitness.numel()
    require(genotypes.shape[1] * slots == store.genotypes.numel(), "genotype width mismatch")
    require(descriptors.shape[1] * slots == store.descriptors.numel(), "descriptor width mismatch")
    require(cells.dtype == torch.long, "cells must be int64")
    if replication is not None:
        require(replication.dtype == torch.long, "replication must be int64")
        replication = replication.contiguous()
    rows = (_in_dtype(genotypes, dtype), _in_dtype(fitness, dtype), _in_dtype(descriptors, dtype))
    return cells.contiguous(), replication, *rows


def _in_dtype(rows: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``rows`` contiguous in ``dtype`` (a conversion only where needed: ``.to`` costs a
    dispatch even when it has nothing to do)."""
    return (rows if rows.dtype == dtype else rows.to(dtype=dtype)).contiguous()


def deep_grid_insert(store: CellStore, writer: torch.Tensor, cells: torch.Tensor, replication: torch.Tensor | None,
                     random_slots: torch.Tensor, genotypes: torch.Tensor, fitness: torch.Tensor,
                     descriptors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``dgtorch.containers.deep_grid.deep_grid_insert`` as one loop over the rows in order.

    Returns ``valid``, ``survived`` ``(B,)`` bool and the newly filled cells (flat ids in
    ascending order, all flagged): ``(cells (K,), flags (K,))``."""
    depth = store.depth
    require(writer.dtype == torch.int32 and writer.is_contiguous() and writer.numel() == store.fitness.numel(),
            "writer must be a contiguous int32 table with one entry per slot")
    require(store.fitness.numel() == store.counts.numel() * depth - depth + 1, "storage and counts disagree")
    require(random_slots.dtype == torch.long, "random slots must be int64")
    cells, replication, genotypes, fitness, descriptors = _insert_rows(
        store, cells, replication, genotypes, fitness, descriptors)
    random_slots = random_slots.contiguous()
    n = cells.shape[0]
    target = torch.empty(n, dtype=torch.long)
    valid, survived, first_arrival = (torch.empty(n, dtype=torch.bool) for _ in range(3))
    status = getattr(library(), f"deep_grid_insert_{SUFFIX[store.fitness.dtype]}")(
        n, store.counts.numel() - 1, depth, genotypes.shape[1],
        descriptors.shape[1], ptr(cells), ptr(replication), ptr(random_slots),
        ptr(genotypes), ptr(fitness), ptr(descriptors), ptr(store.counts), ptr(writer), ptr(target),
        ptr(store.genotypes), ptr(store.fitness), ptr(store.descriptors),
        ptr(valid), ptr(store.rejected), ptr(survived), ptr(first_arrival))
    _check_status(status, cells, store.counts.numel() - 1)
    # The torch rule lists newly filled cells in ascending order (and most batches have none).
    if not bool(first_arrival.any()):
        return valid, survived, cells[:0], first_arrival[:0]
    opened = cells[first_arrival].sort().values
    return valid, survived, opened, torch.ones_like(opened, dtype=torch.bool)


def map_elites_insert(store: CellStore, scratch: EliteScratch, cells: torch.Tensor, replication: torch.Tensor | None,
                      genotypes: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``dgtorch.containers.map_elites.map_elites_insert`` as one loop over the rows in
    order (``scratch.writer`` is its table). Returns ``valid``, ``survived`` ``(B,)`` and
    ``(cells (B,), newly_filled (B,))``."""
    writer = scratch.writer
    require(writer.dtype == torch.int32 and writer.is_contiguous() and writer.numel() == store.counts.numel(),
            "writer must be a contiguous int32 table with one entry per cell")
    require(store.fitness.numel() == store.counts.numel(), "depth-1 storage must have one slot per cell")
    cells, replication, genotypes, fitness, descriptors = _insert_rows(
        store, cells, replication, genotypes, fitness, descriptors)
    n = cells.shape[0]
    valid, survived, newly_filled = (torch.empty(n, dtype=torch.bool) for _ in range(3))
    status = getattr(library(), f"map_elites_insert_{SUFFIX[store.fitness.dtype]}")(
        n, store.counts.numel() - 1, genotypes.shape[1], descriptors.shape[1],
        ptr(cells), ptr(replication), ptr(genotypes), ptr(fitness), ptr(descriptors),
        ptr(store.counts), ptr(writer), ptr(store.genotypes), ptr(store.fitness), ptr(store.descriptors),
        ptr(valid), ptr(store.rejected), ptr(survived), ptr(newly_filled))
    _check_status(status, cells, store.counts.numel() - 1)
    return valid, survived, cells, newly_filled  # cells of the rows not flagged may be -1


def roulette(cells: torch.Tensor, uniforms: torch.Tensor, fitness: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """``dgtorch.selection.roulette_in_cells`` read in place from ``fitness (R*C, D)`` (a
    contiguous view of the container's storage) and ``counts (R*C,)``. Returns slots
    ``(N,)`` long."""
    dtype = fitness.dtype
    require(dtype in SUFFIX, f"container dtype must be float32 or float64, got {dtype}")
    require(fitness.is_contiguous() and counts.is_contiguous() and counts.dtype == torch.long,
            "storage must be contiguous, counts int64")
    require(uniforms.dtype == dtype and cells.dtype == torch.long, "uniforms must have the fitness dtype, cells int64")
    cells, uniforms = cells.contiguous(), uniforms.contiguous()
    depth = fitness.shape[1]
    slots = torch.empty(cells.shape[0], dtype=torch.long)
    lib = cast(ctypes.CDLL, library())  # built: called where native.usable() holds (dgtorch.kernels)
    work = torch.empty(lib.roulette_lanes() * depth, dtype=dtype)
    getattr(lib, f"roulette_{SUFFIX[dtype]}")(
        cells.shape[0], depth, ptr(cells), ptr(fitness), ptr(counts), ptr(uniforms), ptr(slots), ptr(work))
    return slots


def draw_filled(filled_rows: torch.Tensor, filled_column: torch.Tensor, n: int,
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``dgtorch.containers.filled.draw_filled`` in one loop, from the same float64
    uniforms (drawn here with torch, from ``generator``). Returns cells ``(R*n,)`` long and
    valid ``(R*n,)`` bool."""
    r, c = filled_rows.shape
    u = torch.rand(r, n, generator=generator, device=filled_rows.device, dtype=torch.float64)
    require(filled_rows.dtype == torch.long and filled_column.dtype == torch.long, "filled lists must be int64")
    require(filled_rows.is_contiguous() and filled_column.is_contiguous() and filled_column.numel() == r,
            "filled lists must be contiguous, one count per replication")
    cells, valid = torch.empty(r * n, dtype=torch.long), torch.empty(r * n, dtype=torch.bool)
    status = cast(ctypes.CDLL, library()).draw_filled(
        r, c, n, ptr(filled_rows), ptr(filled_column), ptr(u), ptr(cells), ptr(valid))
    if status:  # as torch's gather would: a negative count draws a negative index
        replication = (status - 1) // n
        raise RuntimeError(f"draw_filled: replication {replication} has a negative count of filled cells "
                           f"({int(filled_column.view(-1)[replication])})")
    return cells, valid


def cartesian_index(descriptors: torch.Tensor, scale: torch.Tensor, last: torch.Tensor, strides: torch.Tensor,
                    round_binning: bool) -> torch.Tensor:
    """``dgtorch.grids.cartesian_index`` in one loop (float32/float64 descriptors, tables
    in their dtype, strides long). Returns cells ``(B,)`` long."""
    dtype = descriptors.dtype
    require(dtype in SUFFIX, f"descriptors must be float32 or float64, got {dtype}")
    require(scale.dtype == dtype and last.dtype == dtype and strides.dtype == torch.long, "grid tables")
    descriptors = descriptors.contiguous()
    cells = torch.empty(descriptors.shape[0], dtype=torch.long)
    getattr(library(), f"cartesian_index_{SUFFIX[dtype]}")(
        descriptors.shape[0], descriptors.shape[1], ptr(descriptors),
        ptr(scale.contiguous()), ptr(last.contiguous()), ptr(strides.contiguous()),
        int(round_binning), ptr(cells))
    return cells
