"""Wrappers of the container kernels (containers.c): Deep-Grid and MAP-Elites inserts,
Deep-Grid's roulette, the Cartesian cell index. Each checks what the kernel assumes
(dtypes, contiguity, sizes) and allocates the outputs."""

from __future__ import annotations

import torch

from dgtorch.native.loader import SUFFIX, library, ptr, require

_LANES = 4  # LANES in containers.c


def _rows(values: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return values.to(dtype=dtype).contiguous()


def _check_store(store_genotypes, store_fitness, store_descriptors, counts):
    dtype = store_fitness.dtype
    require(dtype in SUFFIX, f"container dtype must be float32 or float64, got {dtype}")
    for t in (store_genotypes, store_fitness, store_descriptors, counts):
        require(t.is_contiguous() and t.device.type == "cpu", "container storage must be contiguous CPU tensors")
    require(store_genotypes.dtype == dtype and store_descriptors.dtype == dtype, "mixed container dtypes")
    require(counts.dtype == torch.long, "counts must be int64")


def _check_status(status: int, cells: torch.Tensor, num_cells: int) -> None:
    if status:  # the kernel refused the batch before writing anything
        raise ValueError(f"the grid returned cell id {int(cells[status - 1])} for row {status - 1}, "
                         f"outside [0, {num_cells}) and not -1")


def _insert_rows(cells, replication, genotypes, fitness, descriptors, store_genotypes, store_fitness,
                 store_descriptors, rejected):
    """An insert's rows checked against the storage, in its dtype and contiguous."""
    dtype = store_fitness.dtype
    slots = store_fitness.numel()
    require(genotypes.shape[1] * slots == store_genotypes.numel(), "genotype width mismatch")
    require(descriptors.shape[1] * slots == store_descriptors.numel(), "descriptor width mismatch")
    require(cells.dtype == torch.long, "cells must be int64")
    require(rejected.dtype == torch.long and rejected.is_contiguous(), "rejected counts must be contiguous int64")
    if replication is not None:
        require(replication.dtype == torch.long, "replication must be int64")
        replication = replication.contiguous()
    return (cells.contiguous(), replication, _rows(genotypes, dtype), _rows(fitness, dtype),
            _rows(descriptors, dtype))


def deep_grid_insert(cells, replication, random_slots, genotypes, fitness, descriptors, *, depth,
                     counts, writer, store_genotypes, store_fitness, store_descriptors, rejected):
    """Deep-Grid insert of ``B`` rows, in order, into the flat storage (in place).

    ``cells (B,)`` flat cell ids, -1 where the descriptor has no cell; ``replication (B,)``
    or None; ``random_slots (B,)`` the slot each row replaces if its cell is full; rows
    ``genotypes (B, G)``, ``fitness (B,)``, ``descriptors (B, d)``. Storage: ``counts``
    (cells,) long, ``writer`` (slots,) int32 at -1, ``store_*`` (slots, ...); invalid rows
    (no cell, non-finite fitness or genotype) are counted in ``rejected (R,)``.
    Returns ``valid``, ``survived`` and ``first_arrival`` (first arrival to a cell empty
    before the batch), each ``(B,)`` bool.
    """
    _check_store(store_genotypes, store_fitness, store_descriptors, counts)
    n = cells.shape[0]
    require(writer.dtype == torch.int32 and writer.is_contiguous() and writer.numel() == store_fitness.numel(),
             "writer must be a contiguous int32 table with one entry per slot")
    require(store_fitness.numel() == counts.numel() * depth - depth + 1, "storage and counts disagree")
    require(random_slots.dtype == torch.long, "random slots must be int64")
    cells, replication, genotypes, fitness, descriptors = _insert_rows(
        cells, replication, genotypes, fitness, descriptors, store_genotypes, store_fitness, store_descriptors,
        rejected)
    random_slots = random_slots.contiguous()
    target = torch.empty(n, dtype=torch.long)
    valid, survived, first_arrival = (torch.empty(n, dtype=torch.bool) for _ in range(3))
    status = getattr(library(), f"deep_grid_insert_{SUFFIX[store_fitness.dtype]}")(
        n, counts.numel() - 1, depth, genotypes.shape[1],
        descriptors.shape[1], ptr(cells), ptr(replication), ptr(random_slots),
        ptr(genotypes), ptr(fitness), ptr(descriptors), ptr(counts), ptr(writer), ptr(target),
        ptr(store_genotypes), ptr(store_fitness), ptr(store_descriptors),
        ptr(valid), ptr(rejected), ptr(survived), ptr(first_arrival))
    _check_status(status, cells, counts.numel() - 1)
    return valid, survived, first_arrival


def map_elites_insert(cells, replication, genotypes, fitness, descriptors, *, counts, writer,
                      store_genotypes, store_fitness, store_descriptors, rejected):
    """MAP-Elites insert (depth 1, strictly-better replacement) of ``B`` rows, in order.

    Arguments as ``deep_grid_insert`` with one slot per cell; ``writer`` (cells,) int32 at
    -1. Returns ``valid``, ``survived`` (the row is its cell's elite afterwards) and
    ``newly_filled`` (survived, and its cell was empty before), each ``(B,)`` bool.
    """
    _check_store(store_genotypes, store_fitness, store_descriptors, counts)
    n = cells.shape[0]
    require(writer.dtype == torch.int32 and writer.is_contiguous() and writer.numel() == counts.numel(),
             "writer must be a contiguous int32 table with one entry per cell")
    require(store_fitness.numel() == counts.numel(), "depth-1 storage must have one slot per cell")
    cells, replication, genotypes, fitness, descriptors = _insert_rows(
        cells, replication, genotypes, fitness, descriptors, store_genotypes, store_fitness, store_descriptors,
        rejected)
    valid, survived, newly_filled = (torch.empty(n, dtype=torch.bool) for _ in range(3))
    status = getattr(library(), f"map_elites_insert_{SUFFIX[store_fitness.dtype]}")(
        n, counts.numel() - 1, genotypes.shape[1], descriptors.shape[1],
        ptr(cells), ptr(replication), ptr(genotypes), ptr(fitness), ptr(descriptors),
        ptr(counts), ptr(writer), ptr(store_genotypes), ptr(store_fitness), ptr(store_descriptors),
        ptr(valid), ptr(rejected), ptr(survived), ptr(newly_filled))
    _check_status(status, cells, counts.numel() - 1)
    return valid, survived, newly_filled


def roulette(cells, u, *, depth, counts, store_fitness):
    """Deep-Grid's in-cell roulette on cells ``(N,)`` read from flat ``store_fitness``
    ``(cells*depth + 1,)`` with ``counts``; ``u (N,)`` uniforms in the fitness dtype.
    Returns slots ``(N,)`` long, bit-identical to ``roulette_slots`` given the same ``u``.
    """
    dtype = store_fitness.dtype
    require(dtype in SUFFIX, f"container dtype must be float32 or float64, got {dtype}")
    require(store_fitness.is_contiguous() and counts.is_contiguous() and counts.dtype == torch.long,
             "storage must be contiguous, counts int64")
    require(u.dtype == dtype and cells.dtype == torch.long, "u must have the fitness dtype, cells int64")
    cells, u = cells.contiguous(), u.contiguous()
    slots = torch.empty(cells.shape[0], dtype=torch.long)
    work = torch.empty(_LANES * depth, dtype=dtype)
    getattr(library(), f"roulette_{SUFFIX[dtype]}")(
        cells.shape[0], depth, ptr(cells), ptr(store_fitness),
        ptr(counts), ptr(u), ptr(slots), ptr(work))
    return slots


def cartesian_index(descriptors, scale, last, strides, round_binning: bool):
    """``CartesianGrid.index`` of ``descriptors (B, d)`` (float32/float64) with the grid's
    tables ``scale (d,)`` and ``last (d,)`` in their dtype and ``strides (d,)`` long.
    Returns cells ``(B,)`` long, -1 outside ``[0, 1]^d`` or NaN, bit-identical to torch's."""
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


