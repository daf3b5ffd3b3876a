"""Native forms of adaptive sampling (adaptive.c without drift, drift.c with drift).

``adaptive_advance`` and ``adaptive_drift_run`` take the arguments of the torch rounds they
stand in for (``dgtorch.protocols.adaptive``: the protocol, the container, the offspring
after their first sample, their replications, the call's noise seed and the
``AdaptiveStats`` record the call fills), are generators of evaluation requests as those
are (``dgtorch.requests``) and give the same container, counts and random streams, bit for
bit, for any grid: the kernels hold no grid arithmetic. They read their samples from a
``SampleTable`` (``dgtorch/native/sample_table.py``), which the grid's cell of each running
mean is stored in. Each kernel's arguments are one record
(``dgtorch/native/kernel_arguments.py``), built here.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Protocol

import torch

from dgtorch.grouping import first_of_runs
from dgtorch.native.kernel_arguments import (
    AdvanceArguments,
    CellScratch,
    DriftArguments,
    DriftRequests,
    Lanes,
    OffspringArrays,
    StoreArrays,
    TableArrays,
    call_kernel,
    kernel_values,
)
from dgtorch.native.loader import FETCH, SUFFIX, library
from dgtorch.native.sample_table import SampleTable, Scratch
from dgtorch.requests import Answer, Requests, drive, immediate_answer
from dgtorch.types import AdaptiveStats, Offspring, OptimisticPass

if TYPE_CHECKING:
    import _ctypes

    from dgtorch.native.kernel_arguments import AdaptiveContainerLike

HEDGE = 2  # samples asked per miss after the first pass


class Settings(Protocol):
    """What the kernels read of the protocol (``AdaptiveSampling`` has these)."""

    max_burst: int
    first_burst: int
    speculate_challenges: bool
    lookahead: int
    optimistic_passes: int
    backup_cells: int | None


def _lanes(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rows grouped by non-negative ``keys (n,)``, arrival order kept inside a group:
    ``order (n,)`` and each group's ``start``/``end`` positions in it."""
    n = keys.shape[0]
    order = torch.argsort(keys * n + torch.arange(n))
    start = torch.nonzero(first_of_runs(keys[order])).squeeze(1)
    end = torch.cat([start[1:], torch.tensor([n])])
    return start, end, order


def advance_arguments(protocol: Settings, container: AdaptiveContainerLike, offspring: Offspring,
                      replication: torch.Tensor, table: SampleTable) -> AdvanceArguments:
    """The arguments of ``adaptive_advance``: lanes of one cell's offspring (no cell: one
    lane of rejects) in arrival order, copies of the offspring's state for the kernel to
    edit, zero tallies, request buffers for every lane's largest fetch."""
    n, depth, d = replication.shape[0], container.depth, container.descriptor_dim
    cells = offspring.first_cell.contiguous()
    start, end, order = _lanes(cells + 1)  # by cell (no cell: one lane of rejects), then arrival
    cap = n * (protocol.max_burst + depth)
    req_uid, req_k, req_src, req_pred = (torch.empty(cap, dtype=torch.long) for _ in range(4))
    return AdvanceArguments(
        start.shape[0], depth, container.genotype_dim, d, protocol.max_burst, int(protocol.speculate_challenges),
        start, end, start.clone(), order, offspring.genotypes.contiguous(), offspring.uids.contiguous(),
        offspring.samples.clone(), offspring.sum_fitness.clone(), offspring.sum_descriptors.clone().contiguous(),
        offspring.dead.clone(), cells, replication.contiguous(),
        torch.full((n,), protocol.first_burst, dtype=torch.long), torch.zeros(n, dtype=torch.long),
        torch.zeros(container.num_replications, dtype=torch.long),
        torch.zeros(container.num_replications, dtype=torch.long), StoreArrays.of(container.store),
        TableArrays.of(table), cap, req_uid, req_k, req_src, req_pred, torch.empty(cap, d, dtype=torch.float64),
        CellScratch.new(container))


def adaptive_advance(protocol: Settings, container: AdaptiveContainerLike, offspring: Offspring,
                     replication: torch.Tensor, seed: int, stats: AdaptiveStats) -> Requests[torch.Tensor]:
    """Adaptive sampling without drift (adaptive.c): lanes of one cell's offspring in
    arrival order, run as far as the table's samples go; the lanes' samples are then asked
    for in one request, and the lanes go on, until every lane has finished. Returns the
    evaluations ``(R,)`` after the first ones (``stats.rounds``: the kernel calls)."""
    store, dtype = container.store, container.dtype
    scratch = Scratch()
    table = scratch.sample_table(container.descriptor_dim, capacity=8 * replication.shape[0])
    arguments = advance_arguments(protocol, container, offspring, replication, table)
    kernel = getattr(library(), f"adaptive_advance_{SUFFIX[dtype]}")
    values = kernel_values(arguments)  # made once (a call per round): only the table's storage can change
    rounds = 0
    while True:
        rounds += 1
        if arguments.table.key.data_ptr() != table.key.data_ptr():
            arguments = replace(arguments, table=TableArrays.of(table))
            values = kernel_values(arguments)
        wanted = call_kernel(kernel, values)
        if wanted == 0:
            break
        source = arguments.req_src[:wanted]
        own = source >= 0
        rows = torch.empty(wanted, container.genotype_dim, dtype=dtype)
        rows[own] = arguments.x_geno[source[own]]
        rows[~own] = store.genotypes[-source[~own] - 1]
        yield from table.fill_requests(seed, container.grid, container.num_cells, arguments.req_uid[:wanted],
                                       arguments.req_k[:wanted], rows, arguments.req_pred[:wanted],
                                       arguments.req_base[:wanted])
    scratch.give_back()
    store.rejected.add_(arguments.rejected)
    stats.rounds = rounds
    return arguments.evals


class Fetcher:
    """The drift kernel's fetches: ``fetch(count)`` asks for the kernel's first ``count``
    requested samples (one request) into the table and refreshes ``state (5,)``, the
    table's pointers and mask the kernel re-reads, when the table grew; ``calls`` counts
    the fetches. ``callback`` (a ctypes ``FETCH``) is the exact run's: it runs a fetch
    inside the kernel, so it cannot yield, and has it answered at once by ``answer`` (the
    driver's, ``dgtorch.requests.immediate_answer``). An error is kept in ``errors`` (the
    kernel stops; it is raised once the kernel returns)."""

    def __init__(self, table: SampleTable, seed: int, container: AdaptiveContainerLike,
                 requests: DriftRequests) -> None:
        self.table, self.seed, self.container = table, seed, container
        self.requests = requests
        self.state = torch.zeros(5, dtype=torch.long)
        self.errors: list[BaseException] = []
        self.calls = 0
        self.answer: Answer | None = None  # the exact run's
        self.refresh()
        self.callback = FETCH(self)

    def refresh(self) -> None:
        table = self.table
        self.state.copy_(torch.tensor([table.key.data_ptr(), table.fitness.data_ptr(), table.sums.data_ptr(),
                                       table.code.data_ptr(), table.mask]))

    def fetch(self, count: int) -> Requests[None]:
        """The kernel's first ``count`` requested samples asked for (one request) and stored."""
        self.calls += 1
        slots = self.table.key.numel()
        r = self.requests  # views: consumed before the next fetch
        yield from self.table.fill_requests(self.seed, self.container.grid, self.container.num_cells,
                                            r.uid[:count], r.k[:count], r.genotypes[:count], r.pred[:count],
                                            r.base[:count])
        if self.table.key.numel() != slots:  # the table grew: new storage
            self.refresh()

    def __call__(self, count: int) -> int:
        try:
            if self.answer is None:
                raise RuntimeError("adaptive sampling kernel: a fetch inside the exact run without an answer")
            drive(self.fetch(count), self.answer)
            return 0
        except BaseException as error:  # reported after the kernel returns
            self.errors.append(error)
            return 1


def drift_requests(protocol: Settings, container: AdaptiveContainerLike, n: int, scratch: Scratch,
                   passes: bool) -> DriftRequests:
    """Request buffers for ``n`` offspring: room for the samples of ``lookahead + 1``
    offspring (or, with optimistic ``passes``, ``16 n + 1024``), kept between calls."""
    g, d, depth = container.genotype_dim, container.descriptor_dim, container.depth
    capacity = (protocol.lookahead + 1) * (protocol.max_burst + 2 * depth)
    if passes:
        capacity = max(capacity, 16 * n + 1024)
    kept = scratch.tensor
    seen = kept("seen", (1 << (2 * capacity - 1).bit_length(),), torch.long, fill=-1)
    return DriftRequests(capacity, kept("req_uid", (capacity,), torch.long), kept("req_k", (capacity,), torch.long),
                         kept("req_geno", (capacity, g), container.dtype), kept("req_pred", (capacity,), torch.long),
                         kept("req_base", (capacity, d), torch.float64), seen, seen.numel() - 1,
                         kept("seen_slot", (capacity,), torch.long), kept("seen_row", seen.shape, torch.long))


def adaptive_drift_run(protocol: Settings, container: AdaptiveContainerLike, offspring: Offspring,
                       replication: torch.Tensor, seed: int, stats: AdaptiveStats) -> Requests[torch.Tensor]:
    """Adaptive sampling with drift (drift.c): the sequential program, one replication's
    offspring after another in arrival order, in place.

    First up to ``protocol.optimistic_passes`` optimistic passes: the program runs with
    every missing sample replaced by a guess (the individual's running means) and
    requested (after the first pass with the individual's next sample); all its requests
    are then fetched in one request. Until its first miss a pass is the exact run: what it
    did up to the last offspring boundary before that miss is kept (the next pass starts
    there), the rest is undone from a backup of every cell it edited. A pass that meets no
    missing sample is kept whole. The passes stop once they miss few samples (at most
    ``max(4, n / 16)`` for ``n`` offspring); the exact run then goes on from where the
    last pass stopped being exact, fetching each missing sample when it needs it (with
    those it will likely ask for next: ``protocol.lookahead`` offspring ahead). Those
    fetches happen inside the kernel, which cannot yield: they are answered at once by the
    driver's answer (``dgtorch.requests.immediate_answer``: ``step()``, the protocol's
    ``__call__``). Under a driver that answers later (``AskTell``) there is no exact run:
    the passes go on, without the stopping rule, until one meets no missing sample (each
    pass gets further, its first miss being fetched), which gives the same container and
    counts through other requests.

    ``protocol.backup_cells``: how many cells a pass may edit after its first miss
    (None: ``2 n + 64``; a pass that needs more is cut short). Fills ``stats.passes``
    (one ``OptimisticPass`` per pass) and ``stats.rounds`` (fetches). Returns the
    evaluations ``(R,)`` after the first ones.

    Raises what the evaluator raised, at once: the container is then a valid container,
    but the offspring in progress and the drifted members waiting for their re-add are
    lost (a run that stops there resumes from its last checkpoint)."""
    n = replication.shape[0]
    answer = immediate_answer()
    start, end, queue = _lanes(replication)  # by replication, then arrival
    lanes = Lanes(start, end, queue, replication[queue][start].contiguous())
    totals = tuple(torch.zeros(container.num_replications, dtype=torch.long) for _ in range(2))  # evals, rejected
    scratch = Scratch()
    table = scratch.sample_table(container.descriptor_dim, capacity=8 * n)
    passes = protocol.optimistic_passes > 0 or answer is None
    fetcher = Fetcher(table, seed, container, drift_requests(protocol, container, n, scratch, passes))
    fetcher.answer = answer
    arguments = DriftArguments(
        start.shape[0], container.depth, container.genotype_dim, container.descriptor_dim, container.num_cells,
        protocol.max_burst, protocol.first_burst, protocol.lookahead, 1, int(protocol.speculate_challenges), lanes,
        OffspringArrays.of(offspring), totals[0], totals[1], StoreArrays.of(container.store), fetcher.state,
        fetcher.requests, fetcher.callback, CellScratch.new(container))
    kernel = getattr(library(), f"adaptive_drift_run_{SUFFIX[container.dtype]}")
    stats.passes = yield from _drift_passes(kernel, arguments, fetcher, container, n, protocol, scratch)
    scratch.give_back()  # not after an error: the kept tensors may not be as the kernel expects them
    container.store.rejected.add_(totals[1])
    stats.rounds = fetcher.calls
    return totals[0]


def _run_drift(kernel: _ctypes.CFuncPtr, arguments: DriftArguments, fetcher: Fetcher) -> int:
    """One call of the drift kernel; raises what a fetch raised, or a ``RuntimeError`` for
    a failed run. Returns the kernel's status (3: an optimistic pass's backup overflowed)."""
    failed = call_kernel(kernel, kernel_values(arguments))
    if fetcher.errors:
        raise fetcher.errors[0]
    if failed == 2:
        raise RuntimeError("adaptive sampling kernel: re-adds of drifted members nested deeper than "
                           "2000 levels; set DGTORCH_NATIVE=0 to use the batched torch protocol")
    if failed == 1:
        raise RuntimeError("adaptive sampling kernel: a requested sample never arrived")
    return failed


def _drift_passes(kernel: _ctypes.CFuncPtr, arguments: DriftArguments, fetcher: Fetcher,
                  container: AdaptiveContainerLike, n: int, protocol: Settings,
                  scratch: Scratch) -> Requests[list[OptimisticPass]]:
    """The optimistic passes, then (unless one was exact) the exact run, or without an
    answer at once (``fetcher.answer``) passes until one is exact; see
    ``adaptive_drift_run``. ``arguments``: the exact run's, counting into the call's
    evaluations and rejections ``(R,)``."""
    total_evals, total_rejected, lanes = arguments.evals, arguments.rejected, arguments.lanes
    passes: list[OptimisticPass] = []
    exact_run = fetcher.answer is not None  # the kernel can fetch from inside: an exact run may end the passes
    if protocol.optimistic_passes or not exact_run:
        kept_evals, kept_rejected = torch.zeros_like(total_evals), torch.zeros_like(total_rejected)
        backup = 2 * n + 64 if protocol.backup_cells is None else protocol.backup_cells
        undo, _buffers = undo_buffers(container, backup, kept_evals, kept_rejected, scratch)
        pass_stats = torch.zeros(5, dtype=torch.long)
        attempt = 0
        while attempt < protocol.optimistic_passes or not exact_run:
            # The pass counts into scratch; the kernel copies the counts of the part it keeps.
            evals, rejected = torch.zeros_like(total_evals), torch.zeros_like(total_rejected)
            kept_evals.zero_()
            kept_rejected.zero_()
            # Misses after the first pass are mostly paths a wrong guess hid: the individual
            # on such a path will likely want more of its samples, so ask for 2 at a time.
            hedge = 1 if attempt == 0 else HEDGE
            status = _run_drift(kernel, arguments.for_pass(lanes, evals, rejected, hedge, undo, pass_stats), fetcher)
            full = status == 3  # backup overflowed: cut short
            misses, requests, touched, lane, position = pass_stats.tolist()
            passes.append(OptimisticPass(misses, requests, touched, full, (lane, position)))
            # What the pass did before its first miss is exact and stays; the rest is undone.
            total_evals += kept_evals
            total_rejected += kept_rejected
            if not full and misses == 0:  # met no missing sample: it was the exact run
                return passes
            lanes = lanes.after(lane, position)
            if requests:
                yield from fetcher.fetch(requests)
            elif not exact_run:  # the first miss is always requested: a bug if reached (rather than loop)
                raise RuntimeError("adaptive sampling kernel: an optimistic pass missed samples but asked for none")
            if exact_run and (full or requests == 0 or misses <= max(4, n // 16)):
                break
            attempt += 1
    _run_drift(kernel, arguments.for_pass(lanes, total_evals, total_rejected), fetcher)
    return passes


def undo_buffers(container: AdaptiveContainerLike, capacity: int, kept_evals: torch.Tensor,
                 kept_rejected: torch.Tensor, scratch: Scratch) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Backup of the cells an optimistic pass edits: a flag per cell, the list of edited
    cells, and each one's count and members (room for ``capacity`` cells); then where the
    kernel writes the evaluations and rejections ``(R,)`` of the part of the pass it kept.
    Returns the pointer table the kernel reads and the tensors."""
    c = container
    depth, g, d = c.depth, c.genotype_dim, c.descriptor_dim
    cells = c.store.counts.numel()
    cap = max(1, min(cells, int(capacity)))
    shapes = {"touched": ((cells,), torch.uint8), "touched_list": ((cap,), torch.long),
              "b_count": ((cap,), torch.long), "b_geno": ((cap * depth * g,), c.dtype),
              "b_fit": ((cap * depth,), c.dtype), "b_desc": ((cap * depth * d,), c.dtype),
              "b_uid": ((cap * depth,), torch.long), "b_n": ((cap * depth,), torch.long),
              "b_sumf": ((cap * depth,), torch.float64), "b_sumbd": ((cap * depth * d,), torch.float64)}
    tensors = [scratch.tensor(name, shape, dtype, fill=0 if name == "touched" else None)
               for name, (shape, dtype) in shapes.items()]
    tensors += [kept_evals, kept_rejected]
    pointers = [t.data_ptr() for t in tensors[:2]] + [cap] + [t.data_ptr() for t in tensors[2:]]
    return torch.tensor(pointers, dtype=torch.long), tensors
