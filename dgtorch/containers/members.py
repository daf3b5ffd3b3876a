"""A container's members as flat tables: every member, the elite of each cell, one record
per member and a pandas DataFrame.

A table is a dict of tensors with one row per member, ordered by (replication, cell,
slot); ``N`` rows, ``G`` genes, ``d`` descriptor dimensions:

- ``genotypes (N, G)``, ``fitness (N,)``, ``descriptors (N, d)`` in the container's dtype;
- ``cell (N,)`` the cell in its replication (``0 .. C-1``), ``slot (N,)``,
  ``replication (N,)`` (zeros for a container without replications), all long;
- per-member extras of a container kind (``AdaptiveGrid``: ``samples``, ``uid``,
  ``sum_fitness``, ``sum_descriptors``).

The functions here work on a container's flat storage (``CellStore``) and flat slot ids
``cell * D + slot`` (``cell`` counted over all replications), with no Python loop over
members.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from dgtorch.interfaces import ContainerView

if TYPE_CHECKING:  # optional (to_dataframe imports it when called)
    import pandas

FIRST_COLUMNS = ("replication", "cell", "slot", "fitness", "genotypes", "descriptors")


@dataclass(frozen=True, eq=False)
class Member:
    """One stored member, with the fields of ``container.data()``: ``genotypes (G,)`` and
    ``descriptors (d,)`` tensors; the others Python numbers."""

    genotypes: torch.Tensor
    fitness: float
    descriptors: torch.Tensor
    cell: int
    slot: int
    replication: int


@dataclass(frozen=True, eq=False)
class SampledMember(Member):
    """A member of an ``AdaptiveGrid``: ``fitness``/``descriptors`` are the means of its
    ``samples`` evaluations, whose float64 sums are ``sum_fitness`` and ``sum_descriptors
    (d,)``; ``uid`` keys its noise."""

    samples: int
    uid: int
    sum_fitness: float
    sum_descriptors: torch.Tensor


def member_slots(flat_counts: torch.Tensor, depth: int) -> torch.Tensor:
    """Flat slot ids ``(N,)`` of every member, ascending, given ``flat_counts (R*C,)``
    (members sit in slots ``0 .. count-1`` of their cell)."""
    occupied = torch.arange(depth, device=flat_counts.device) < flat_counts[:, None]  # (R*C, D)
    return torch.nonzero(occupied.reshape(-1)).squeeze(1)


def elite_slots(flat_fitness: torch.Tensor, flat_counts: torch.Tensor) -> torch.Tensor:
    """Flat slot id ``(F,)`` of the best member of each filled cell, by ascending cell;
    ties go to the lowest slot (as ``CellContainer.best_members``).

    Args:
        flat_fitness: ``(R*C, D)``, NaN in empty slots.
        flat_counts: ``(R*C,)``.
    """
    depth = flat_fitness.shape[1]
    cells = torch.nonzero(flat_counts > 0).squeeze(1)
    occupied = torch.arange(depth, device=cells.device) < flat_counts.index_select(0, cells)[:, None]
    fitness = flat_fitness.index_select(0, cells).masked_fill(~occupied, float("-inf"))
    return cells * depth + fitness.argmax(dim=1)


def member_columns(container: ContainerView, slots: torch.Tensor) -> dict[str, torch.Tensor]:
    """The table columns of the members at flat ``slots (N,)`` of ``container``: genotypes,
    fitness, descriptors, cell, slot and replication (see the module docstring)."""
    store = container.store
    depth, cells = container.depth, container.num_cells
    flat_cell = torch.div(slots, depth, rounding_mode="floor")
    return {"genotypes": store.genotypes.index_select(0, slots),
            "fitness": store.fitness.index_select(0, slots),
            "descriptors": store.descriptors.index_select(0, slots),
            "cell": flat_cell % cells,
            "slot": slots - flat_cell * depth,
            "replication": torch.div(flat_cell, cells, rounding_mode="floor")}


def records(table: dict[str, torch.Tensor], member_type: type) -> list:
    """One ``member_type`` per row of ``table`` (its fields are the table's keys): rows
    ``(G,)`` of 2-D columns, Python numbers of 1-D ones."""
    fields = [f.name for f in dataclasses.fields(member_type)]
    if sorted(fields) != sorted(table):
        raise ValueError(f"{member_type.__name__} has fields {sorted(fields)}, the table has {sorted(table)}")
    columns = {name: table[name].cpu() for name in fields}
    rows = {name: list(value.unbind(0)) if value.ndim == 2 else value.tolist() for name, value in columns.items()}
    return [member_type(**dict(zip(fields, values))) for values in zip(*(rows[name] for name in fields))]


def to_dataframe(table: dict[str, torch.Tensor], owner: str) -> pandas.DataFrame:
    """A pandas DataFrame of ``table``: one column per 1-D column, ``name_0 .. name_k`` for
    each 2-D one (``genotypes`` -> ``genotype_0 ..``), in the order replication, cell,
    slot, fitness, genotypes, descriptors, then the rest.

    Raises:
        ImportError: pandas is not installed (``owner`` names the caller in the message).
    """
    try:
        import pandas
    except ImportError:
        raise ImportError(f"{owner} needs pandas: pip install pandas") from None
    names = [n for n in FIRST_COLUMNS if n in table] + [n for n in table if n not in FIRST_COLUMNS]
    columns = {}
    for name in names:
        values = table[name].detach().cpu()
        if values.dtype in (torch.bfloat16, torch.float16):
            values = values.float()  # numpy has no bfloat16; pandas handles float16 poorly
        if values.ndim == 1:
            columns[name] = values.numpy()
        else:
            stem = name.removesuffix("s")
            columns.update({f"{stem}_{j}": values[:, j].numpy() for j in range(values.shape[1])})
    return pandas.DataFrame(columns)
