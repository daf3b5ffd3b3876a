"""The Deep-Grid container (Flageat & Cully 2020): cells of depth D, no fitness test."""

from __future__ import annotations

import torch

from dgtorch.containers.base import AddResult, CellContainer, CellStore, valid_rows_of, write_rows
from dgtorch.grouping import first_of_runs, rank_in_runs
from dgtorch.kernels import native_form


class DeepGrid(CellContainer):
    """A grid whose cells each hold up to ``depth`` individuals.

    ``add`` follows the Deep-Grid rule with no fitness test: a cell with a free slot
    appends the newcomer; a full cell replaces a uniformly random member. A batch is
    processed exactly as if its rows arrived one by one in order (see ``add``).
    Parents are drawn with the paper's selector (``dgtorch.selection.RouletteSelector``:
    uniform filled cell, then roulette on ``f - min f`` inside it).

    Tensors (``C = grid.num_cells``; a leading ``R`` with ``replications=R``):
    genotypes ``(C, D, G)``, fitness ``(C, D)``, descriptors ``(C, D, d)``, counts ``(C,)``.
    """

    kind = "deep-grid"
    paper_selector = "roulette"  # the paper's in-cell rule: fitness-proportional

    def _extra_allocate(self, device: torch.device) -> None:
        # "Latest writer per slot" table, at -1 between calls (each add resets what it set).
        self._writer = torch.full((self._fitness.shape[0],), -1, dtype=torch.int32, device=device)

    def _extra_bytes(self, slots: int, cells: int) -> int:
        return slots * 4  # the int32 writer table

    def add(self, genotypes: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor,
            replication: torch.Tensor | None = None,
            generator: torch.Generator | None = None) -> AddResult:
        """Insert a batch: genotypes ``(B, G)``, fitness ``(B,)``, descriptors ``(B, d)``.

        Equivalent to adding the rows one at a time in order: the arrivals to a cell first
        fill its free slots in order, each later arrival replaces a uniformly random slot
        (drawn with ``torch.randint`` from ``generator``, one draw per row of the batch
        whether it is used or not), and when several arrivals hit the same slot the
        latest one is what remains. Rows whose descriptor maps to no cell, or with
        non-finite values, are rejected and counted in ``num_rejected``.

        ``replication (B,)`` gives each row's replication for a container built with
        ``replications=R``. Array-likes (numpy arrays, lists) are taken too, as tensors of
        the container's dtype on its device (``batch_tensors``).
        """
        genotypes, fitness, descriptors, replication = self.batch_tensors(genotypes, fitness, descriptors,
                                                                          replication)
        replication = self._check_batch(genotypes, fitness, descriptors, replication)
        random_slots = torch.randint(0, self.depth, (fitness.shape[0],), generator=generator, device=self.device)
        genotypes, cells = self.insert_cells(genotypes, fitness, descriptors, replication)
        valid, survived, opened, opened_flags = deep_grid_insert(
            self.store, self._writer, cells, replication, random_slots, genotypes, fitness, descriptors)
        if opened.numel():  # once a grid has filled, most batches open no cell
            self._register_filled(opened, opened_flags, grouped=True)
        return AddResult(inserted=valid, survived=survived, rejected=~valid)


@native_form("deep_grid_insert", reads=lambda store, *rest: (store.fitness,))
def deep_grid_insert(store: CellStore, writer: torch.Tensor, cells: torch.Tensor, replication: torch.Tensor | None,
                     random_slots: torch.Tensor, genotypes: torch.Tensor, fitness: torch.Tensor,
                     descriptors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The Deep-Grid insert of ``B`` rows, batched, into ``store`` (in place).

    Args:
        store: the container's flat storage (``CellStore``); invalid rows are counted in
            ``store.rejected``.
        writer: ``(S + 1,)`` int32 scratch at -1 (left at -1).
        cells: ``(B,)`` flat cell ids (replication offset included), -1 for no cell.
        replication: ``(B,)`` or None; random_slots: ``(B,)`` the slot each row replaces
            if its cell is full; genotypes ``(B, G)``, fitness ``(B,)``, descriptors ``(B, d)``.

    Returns:
        ``valid (B,)``, ``survived (B,)`` (still in the container after the batch), and the
        cells the batch filled first, ``(cells (K,), flags (K,))``: flagged ones are newly
        filled, in ascending flat id order.
    """
    depth, n = store.depth, cells.shape[0]
    scratch_slot = store.scratch_slot
    valid = valid_rows_of(store, cells, replication, genotypes, fitness)
    cells = cells.masked_fill(~valid, store.scratch_cell)
    position = torch.arange(n, device=cells.device)
    before = store.counts.index_select(0, cells)

    # Rows whose cell still has free slots append in arrival order: only they need their
    # rank among the batch's arrivals to their cell (once a run has filled its grid,
    # few do). Sort them by (cell, arrival): an unstable sort of unique keys.
    opening = torch.nonzero(valid & (before < depth)).squeeze(1)
    slot = random_slots
    opened = cells[:0], valid[:0]
    if opening.numel():
        opening_cells = cells.index_select(0, opening)
        order = torch.argsort(opening_cells * n + opening)
        rows, opening_cells = opening.index_select(0, order), opening_cells.index_select(0, order)
        first = first_of_runs(opening_cells)
        opening_before = before.index_select(0, rows)
        opening_slot = opening_before + rank_in_runs(opening_cells, first)
        slot = random_slots.clone().index_copy_(
            0, rows, torch.where(opening_slot < depth, opening_slot, random_slots.index_select(0, rows)))
        opened = opening_cells, first & (opening_before == 0)  # first arrivals to empty cells

    # Among arrivals aimed at one slot, the latest wins: a scatter-max of arrival
    # positions on a slot-sized table finds it without sorting.
    target = torch.where(valid, cells * depth + slot, scratch_slot)
    stamp = position.to(torch.int32)
    writer.scatter_reduce_(0, target, stamp, reduce="amax")
    survived = (writer.index_select(0, target) == stamp) & valid
    writer.index_fill_(0, target, -1)

    write_rows(store, torch.where(survived, target, scratch_slot), genotypes, fitness, descriptors)
    store.counts.index_add_(0, cells, valid.long())
    store.counts.index_copy_(0, cells, store.counts.index_select(0, cells).clamp_(max=depth))  # scratch stays 0
    return valid, survived, *opened
