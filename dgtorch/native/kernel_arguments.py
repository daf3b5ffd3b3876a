"""The arguments of the adaptive-sampling kernels (adaptive.c's ``adaptive_advance_*``,
drift.c's ``adaptive_drift_run_*``) as records, and the one function that passes them.

Why records of the flat argument list, not a ``ctypes.Structure``: the C entry points keep
their flat signatures (``dgtorch.native.loader`` declares every kernel's argument kinds,
which ctypes converts and checks, and the C side builds its own context struct from
them). A record here lists the arguments of one kernel, field by field, in the kernel's
parameter order and under its parameter names where they are not spelled out; a field
that is itself a record (the container's storage, the sample table, the cell scratch...)
stands for its own fields, in order. ``kernel_values`` flattens a record into the values
ctypes takes (a tensor: its data address; None: a NULL pointer; an int or a callback:
itself) and ``call_kernel`` checks their number against the kernel's declared argument
list, then calls it. The records are built in one place per kernel
(``dgtorch/native/adaptive.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, is_dataclass, replace
from typing import TYPE_CHECKING, Any, Protocol

import torch

from dgtorch.types import CellStoreLike, Offspring

if TYPE_CHECKING:
    from dgtorch.native.sample_table import GridLike, SampleTable


class SampledStoreLike(CellStoreLike, Protocol):
    """The storage of an adaptive-sampling container (``dgtorch.containers.adaptive.SampledStore``):
    ``CellStoreLike``'s buffers plus, flat over slots ``(S + 1,)``, each member's ``samples`` and
    ``uids`` (long) and float64 ``sum_fitness`` and ``sum_descriptors (S + 1, d)``."""

    @property
    def samples(self) -> torch.Tensor: ...

    @property
    def uids(self) -> torch.Tensor: ...

    @property
    def sum_fitness(self) -> torch.Tensor: ...

    @property
    def sum_descriptors(self) -> torch.Tensor: ...


class AdaptiveContainerLike(Protocol):
    """What the kernels read of an adaptive-sampling container (``dgtorch.containers.AdaptiveGrid``):
    its sizes, dtype, grid and storage."""

    @property
    def depth(self) -> int: ...

    @property
    def genotype_dim(self) -> int: ...

    @property
    def descriptor_dim(self) -> int: ...

    @property
    def num_cells(self) -> int: ...

    @property
    def num_replications(self) -> int: ...

    @property
    def dtype(self) -> torch.dtype: ...

    @property
    def grid(self) -> GridLike: ...

    @property
    def store(self) -> SampledStoreLike: ...


@dataclass(frozen=True)
class StoreArrays:
    """The container storage the kernels edit (``SampledStore``): ``counts``, genotypes,
    fitness, descriptors, uids, sample counts, fitness and descriptor sums (C:
    ``counts, s_geno, s_fit, s_desc, s_uid, s_n, s_sumf, s_sumbd``)."""

    counts: torch.Tensor
    genotypes: torch.Tensor
    fitness: torch.Tensor
    descriptors: torch.Tensor
    uids: torch.Tensor
    samples: torch.Tensor
    sum_fitness: torch.Tensor
    sum_descriptors: torch.Tensor

    @classmethod
    def of(cls, store: SampledStoreLike) -> StoreArrays:
        """The arrays of a ``SampledStore``."""
        return cls(store.counts, store.genotypes, store.fitness, store.descriptors, store.uids, store.samples,
                   store.sum_fitness, store.sum_descriptors)


@dataclass(frozen=True)
class TableArrays:
    """A ``SampleTable``'s storage as adaptive.c reads it: ``mask`` (slots - 1) and the
    slots' keys, fitness, sums and codes (C: ``h_mask, h_key, h_f, h_sums, h_code``)."""

    mask: int
    key: torch.Tensor
    fitness: torch.Tensor
    sums: torch.Tensor
    code: torch.Tensor

    @classmethod
    def of(cls, table: SampleTable) -> TableArrays:
        return cls(table.mask, table.key, table.fitness, table.sums, table.code)


@dataclass(frozen=True)
class CellScratch:
    """Scratch for re-sorting one cell after a challenge: order, genotypes, uids, sample
    counts, fitness and descriptor sums of ``depth`` members (C: the ``w_*`` arrays)."""

    order: torch.Tensor
    genotypes: torch.Tensor
    uids: torch.Tensor
    samples: torch.Tensor
    sum_fitness: torch.Tensor
    sum_descriptors: torch.Tensor

    @classmethod
    def new(cls, container: AdaptiveContainerLike) -> CellScratch:
        depth, g, d = container.depth, container.genotype_dim, container.descriptor_dim
        return cls(torch.empty(depth, dtype=torch.long), torch.empty(depth * g, dtype=container.dtype),
                   torch.empty(depth, dtype=torch.long), torch.empty(depth, dtype=torch.long),
                   torch.empty(depth, dtype=torch.float64), torch.empty(depth * d, dtype=torch.float64))


@dataclass(frozen=True)
class AdvanceArguments:
    """adaptive.c's ``adaptive_advance``: sizes and settings; the lanes (``lane_start``,
    ``lane_end``, ``lane_pos`` (edited), ``queue``); the offspring's state ``x_*`` (edited:
    sample counts, sums, dead flags, bursts, phases); the evaluations and rejections
    ``(R,)``; the container's storage; the sample table; the request buffers (room for
    ``req_cap``); the cell scratch."""

    n_lanes: int
    depth: int
    genotype_dim: int
    descriptor_dim: int
    max_burst: int
    speculate: int
    lane_start: torch.Tensor
    lane_end: torch.Tensor
    lane_pos: torch.Tensor
    queue: torch.Tensor
    x_geno: torch.Tensor
    x_uid: torch.Tensor
    x_n: torch.Tensor
    x_sumf: torch.Tensor
    x_sumbd: torch.Tensor
    x_dead: torch.Tensor
    x_cell: torch.Tensor
    x_rep: torch.Tensor
    x_burst: torch.Tensor
    x_phase: torch.Tensor
    evals: torch.Tensor
    rejected: torch.Tensor
    store: StoreArrays
    table: TableArrays
    req_cap: int
    req_uid: torch.Tensor
    req_k: torch.Tensor
    req_src: torch.Tensor
    req_pred: torch.Tensor
    req_base: torch.Tensor
    work: CellScratch


@dataclass(frozen=True)
class Lanes:
    """The drift kernel's lanes: one per replication, ``start``/``end (L,)`` positions in
    ``queue (n,)`` (offspring by replication, then arrival) and each lane's replication
    ``rep (L,)``."""

    start: torch.Tensor
    end: torch.Tensor
    queue: torch.Tensor
    rep: torch.Tensor

    def after(self, lane: int, position: int) -> Lanes:
        """The lanes left from queue ``position`` of ``lane`` on."""
        start = self.start[lane:].clone()
        start[0] = position
        return Lanes(start, self.end[lane:], self.queue, self.rep[lane:])


@dataclass(frozen=True)
class OffspringArrays:
    """The offspring as the drift kernel reads them (C: ``x_geno, x_uid, x_n, x_sumf,
    x_sumbd, x_dead, x_cell``), contiguous."""

    genotypes: torch.Tensor
    uids: torch.Tensor
    samples: torch.Tensor
    sum_fitness: torch.Tensor
    sum_descriptors: torch.Tensor
    dead: torch.Tensor
    first_cell: torch.Tensor

    @classmethod
    def of(cls, offspring: Offspring) -> OffspringArrays:
        return cls(*(getattr(offspring, f.name).contiguous() for f in fields(offspring)))


@dataclass(frozen=True)
class DriftRequests:
    """The drift kernel's request buffers (room for ``capacity``: uid, sample number,
    genotype, the request it chains to and the sums before it) and its hash set of the
    fetch's requests (``seen``, ``seen_mask``, ``seen_slot``, ``seen_row``)."""

    capacity: int
    uid: torch.Tensor
    k: torch.Tensor
    genotypes: torch.Tensor
    pred: torch.Tensor
    base: torch.Tensor
    seen: torch.Tensor
    seen_mask: int
    seen_slot: torch.Tensor
    seen_row: torch.Tensor


@dataclass(frozen=True)
class DriftArguments:
    """drift.c's ``adaptive_drift_run``: sizes and settings; the lanes; the offspring; the
    evaluations and rejections ``(R,)`` it counts into; the container's storage; the
    sample table's pointers (``table_state``, re-read after each fetch); the requests; the
    fetch callback; the cell scratch; then ``optimistic`` (0: the exact run, else the
    samples asked per miss), the backup's pointer table ``undo`` and ``pass_stats (5,)``
    (both None in the exact run). ``for_pass`` gives the arguments of one kernel call."""

    n_lanes: int
    depth: int
    genotype_dim: int
    descriptor_dim: int
    cells_per_rep: int
    max_burst: int
    first_burst: int
    lookahead: int
    member_extra: int
    speculate: int
    lanes: Lanes
    offspring: OffspringArrays
    evals: torch.Tensor
    rejected: torch.Tensor
    store: StoreArrays
    table_state: torch.Tensor
    requests: DriftRequests
    fetch: Any
    work: CellScratch
    optimistic: int = 0
    undo: torch.Tensor | None = None
    pass_stats: torch.Tensor | None = None

    def for_pass(self, lanes: Lanes, evals: torch.Tensor, rejected: torch.Tensor, optimistic: int = 0,
                 undo: torch.Tensor | None = None, pass_stats: torch.Tensor | None = None) -> DriftArguments:
        """These arguments over ``lanes``, counting into ``evals``/``rejected``; an
        optimistic pass with ``optimistic``, ``undo`` and ``pass_stats``, else the exact run."""
        return replace(self, n_lanes=lanes.start.shape[0], lanes=lanes, evals=evals, rejected=rejected,
                       optimistic=int(optimistic), undo=undo, pass_stats=pass_stats)


_FIELDS: dict[type, tuple[str, ...]] = {}  # field names of each record class, in order


def kernel_values(arguments: Any) -> list:
    """A record's fields in order, as the values ctypes passes: a tensor's data address,
    None (a NULL pointer), an int or a callback as itself; a record's own fields in its place."""
    names = _FIELDS.get(type(arguments))
    if names is None:
        names = _FIELDS[type(arguments)] = tuple(f.name for f in fields(arguments))
    values: list = []
    for name in names:
        value = getattr(arguments, name)
        kind = type(value)  # the common kinds first: this runs before every kernel call
        if kind is torch.Tensor:
            values.append(value.data_ptr())
        elif kind is int or value is None:
            values.append(value)
        elif is_dataclass(value):
            values.extend(kernel_values(value))
        elif isinstance(value, torch.Tensor):
            values.append(value.data_ptr())
        else:
            values.append(value)
    return values


def call_kernel(kernel: Any, values: list) -> int:
    """Call ``kernel`` (a ctypes function of the loaded library) with the flattened
    arguments ``values`` (``kernel_values``), after checking that there are as many as the
    kernel declares (ctypes would pass extra ones on)."""
    if len(values) != len(kernel.argtypes):
        raise TypeError(f"{kernel.__name__} takes {len(kernel.argtypes)} arguments, its record gives {len(values)}")
    return kernel(*values)
