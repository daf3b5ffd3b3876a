"""Wrappers of the adaptive-sampling kernels (adaptive.c, drift.c) and the table of keyed
samples they read."""

from __future__ import annotations

import torch

from dgtorch.native.loader import FETCH, SUFFIX, library, ptr
from dgtorch.noise import SAMPLE_BITS


class SampleTable:
    """Samples keyed by (uid, sample number): fitness, descriptor (float64) and validity,
    in an open-addressing table the adaptive kernel reads. Grows by rehashing."""

    def __init__(self, descriptor_dim: int, capacity: int = 1024):
        self.d, self.size = int(descriptor_dim), 0
        self._allocate(max(64, 1 << (4 * max(capacity, 1) - 1).bit_length()))

    def _allocate(self, slots: int) -> None:
        self.key = torch.full((slots,), -1, dtype=torch.long)
        self.fitness = torch.empty(slots, dtype=torch.float64)
        self.descriptors = torch.empty(slots, self.d, dtype=torch.float64)
        self.valid = torch.empty(slots, dtype=torch.bool)

    @property
    def mask(self) -> int:
        return self.key.numel() - 1

    def add(self, uid, sample, fitness, descriptors, valid) -> None:
        """Store rows ``(n,)`` (``descriptors (n, d)``); keys must be new to the table."""
        n = uid.shape[0]
        if 2 * (self.size + n) > self.key.numel():  # keep the load under 1/2
            used = self.key >= 0
            old = (self.key[used], self.fitness[used], self.descriptors[used], self.valid[used])
            self._allocate(1 << (4 * (self.size + n) - 1).bit_length())
            keys = old[0]
            self._insert(keys >> SAMPLE_BITS, keys & ((1 << SAMPLE_BITS) - 1), *old[1:])
        self._insert(uid, sample, fitness, descriptors, valid)
        self.size += n

    def _insert(self, uid, sample, fitness, descriptors, valid) -> None:
        uid, sample = uid.contiguous(), sample.contiguous()
        fitness = fitness.to(torch.float64).contiguous()
        descriptors = descriptors.to(torch.float64).contiguous()
        valid = valid.contiguous()
        library().sample_table_insert(uid.shape[0], self.d, self.mask, ptr(uid), ptr(sample), ptr(fitness),
                                      ptr(descriptors), ptr(valid), ptr(self.key), ptr(self.fitness),
                                      ptr(self.descriptors), ptr(self.valid))


def cell_workspace(container) -> tuple[torch.Tensor, ...]:
    """Scratch for re-sorting one cell after a challenge: order, genotypes, uids, sample
    counts, fitness and descriptor sums of ``depth`` members (the kernels' w_* arrays)."""
    depth, g, d = container.depth, container.genotype_dim, container.descriptor_dim
    return (torch.empty(depth, dtype=torch.long), torch.empty(depth * g, dtype=container.dtype),
            torch.empty(depth, dtype=torch.long), torch.empty(depth, dtype=torch.long),
            torch.empty(depth, dtype=torch.float64), torch.empty(depth * d, dtype=torch.float64))


def adaptive_advance(lanes, offspring, container, table: SampleTable, requests, work, max_burst: int,
                     speculate: bool) -> int:
    """Run every lane of adaptive sampling (no drift) as far as the table's samples go.

    ``lanes``: (start, end, position, queue) long tensors; ``offspring``: dict of the
    offspring arrays (see dgtorch.adaptive); ``requests``: (uid, sample, source) long
    buffers the kernel fills; ``work``: ``cell_workspace(container)``. Updates everything in place and
    returns how many samples it requests (0: every lane has finished)."""
    c = container
    dtype = c._fitness.dtype
    start, end, position, queue = lanes
    o = offspring
    uid, sample, source = requests
    return getattr(library(), f"adaptive_advance_{SUFFIX[dtype]}")(
        start.shape[0], c.depth, c.genotype_dim, c.descriptor_dim, max_burst, int(speculate),
        ptr(start), ptr(end), ptr(position), ptr(queue),
        ptr(o["geno"]), ptr(o["uid"]), ptr(o["n"]), ptr(o["sumf"]), ptr(o["sumbd"]), ptr(o["dead"]),
        ptr(o["cell"]), ptr(o["rep"]), ptr(o["burst"]), ptr(o["phase"]), ptr(o["evals"]), ptr(o["rejected"]),
        ptr(c._counts), ptr(c._genotypes), ptr(c._fitness), ptr(c._descriptors), ptr(c._uids), ptr(c._samples),
        ptr(c._sum_fitness), ptr(c._sum_descriptors),
        table.mask, ptr(table.key), ptr(table.fitness), ptr(table.descriptors), ptr(table.valid),
        uid.shape[0], ptr(uid), ptr(sample), ptr(source),
        *(ptr(w) for w in work))


def adaptive_drift_run(container, lanes, offspring, table: SampleTable, fetch, *, max_burst: int,
                       first_burst: int, lookahead: int, member_extra: int, speculate: bool,
                       request_capacity: int, optimistic_passes: int = 0,
                       backup_cells: int | None = None) -> list[dict]:
    """Adaptive sampling with drift, one replication's offspring after another, in place.

    ``lanes``: (start, end, queue, replication) long tensors (each replication's offspring
    in arrival order); ``offspring``: the offspring arrays after their first sample;
    ``fetch(uid, sample, genotypes)`` evaluates requested samples into ``table``.

    First up to ``optimistic_passes`` optimistic passes: the whole program runs with every
    missing sample replaced by a guess (the individual's running means) and requested
    (after the first pass with the individual's next two samples), then is undone, and all its requests are fetched in one call. A pass that meets no
    missing sample was the exact run and is kept. The passes stop once they miss few
    samples (at most ``max(4, n / 256)`` for ``n`` offspring); the exact run then follows,
    which stops at each missing sample to fetch it (with those it will likely ask for
    next). ``backup_cells``: how many cells a pass may edit (default ``2 n + 64``; a pass
    that needs more is cut short). Returns one dict per optimistic pass (misses,
    requests, cells touched, whether it was cut short).

    Raises what ``fetch`` raised, at once: the container is then a valid container, but
    the offspring in progress and the drifted members waiting for their re-add are lost
    (a run that stops there resumes from its last checkpoint)."""
    c, dtype = container, container.dtype
    grid = c.grid
    scale, last, strides = grid._tables(torch.device("cpu"), torch.float64)
    start, end, queue, lane_rep = lanes
    o = offspring
    n = queue.shape[0]
    g, d, depth = c.genotype_dim, c.descriptor_dim, c.depth
    if optimistic_passes:
        request_capacity = max(request_capacity, 16 * n + 1024)
    req_uid = torch.empty(request_capacity, dtype=torch.long)
    req_k = torch.empty(request_capacity, dtype=torch.long)
    req_geno = torch.empty(request_capacity, g, dtype=dtype)
    seen = torch.full((1 << (2 * request_capacity - 1).bit_length(),), -1, dtype=torch.long)
    seen_slot = torch.empty(request_capacity, dtype=torch.long)
    state = torch.zeros(5, dtype=torch.long)
    errors = []

    def refresh():
        state.copy_(torch.tensor([table.key.data_ptr(), table.fitness.data_ptr(),
                                  table.descriptors.data_ptr(), table.valid.data_ptr(), table.mask]))

    def on_fetch(count):
        try:
            slots = table.key.numel()
            fetch(req_uid[:count], req_k[:count], req_geno[:count])  # views: consumed before the next fetch
            if table.key.numel() != slots:  # the table grew: new storage
                refresh()
            return 0
        except BaseException as error:  # reported after the kernel returns
            errors.append(error)
            return 1

    refresh()
    callback = FETCH(on_fetch)
    work = cell_workspace(c)
    kernel = getattr(library(), f"adaptive_drift_run_{SUFFIX[dtype]}")

    def run(evals, rejected, optimistic, undo, stats):
        failed = kernel(
            start.shape[0], depth, g, d, c.num_cells, max_burst, first_burst, lookahead, member_extra,
            int(speculate),
            ptr(scale), ptr(last), ptr(strides), int(grid.binning == "round"),
            ptr(start), ptr(end), ptr(queue), ptr(lane_rep),
            ptr(o["geno"]), ptr(o["uid"]), ptr(o["n"]), ptr(o["sumf"]), ptr(o["sumbd"]), ptr(o["dead"]),
            ptr(evals), ptr(rejected),
            ptr(c._counts), ptr(c._genotypes), ptr(c._fitness), ptr(c._descriptors), ptr(c._uids), ptr(c._samples),
            ptr(c._sum_fitness), ptr(c._sum_descriptors),
            ptr(state), request_capacity, ptr(req_uid), ptr(req_k), ptr(req_geno),
            ptr(seen), seen.numel() - 1, ptr(seen_slot), callback,
            *(ptr(w) for w in work), int(optimistic), ptr(undo), ptr(stats))
        if errors:
            raise errors[0]
        if failed == 2:
            raise RuntimeError("adaptive sampling kernel: re-adds of drifted members nested deeper than "
                               "2000 levels; set DGTORCH_NATIVE=0 to use the batched torch protocol")
        if failed == 1:
            raise RuntimeError("adaptive sampling kernel: a requested sample never arrived")
        return failed

    passes = []
    if optimistic_passes:
        undo, keep = undo_buffers(c, 2 * n + 64 if backup_cells is None else backup_cells)
        stats = torch.zeros(3, dtype=torch.long)
        for attempt in range(optimistic_passes):
            evals, rejected = torch.zeros_like(o["evals"]), torch.zeros_like(o["rejected"])
            # Misses after the first pass are mostly paths a wrong guess hid: the individual
            # on such a path will likely want more of its samples, so ask for 3 at a time.
            hedge = 1 if attempt == 0 else 3
            full = run(evals, rejected, hedge, undo, stats) == 3  # the backup overflowed: pass cut short
            misses, requests, touched = stats.tolist()
            passes.append({"misses": misses, "requests": requests, "touched": touched, "cut_short": full})
            if not full and misses == 0:  # met no missing sample: it was the exact run
                o["evals"] += evals
                o["rejected"] += rejected
                return passes
            if requests and on_fetch(requests):
                raise errors[0]
            if full or requests == 0 or misses <= max(4, n // 256):
                break
        del keep
    run(o["evals"], o["rejected"], False, None, None)
    return passes


def undo_buffers(container, capacity: int) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Backup of the cells an optimistic pass edits: a flag per cell, the list of edited
    cells, and each one's count and slots (room for ``capacity`` cells). Returns the
    pointer table the kernel reads and the tensors."""
    c = container
    depth, g, d = c.depth, c.genotype_dim, c.descriptor_dim
    cells = c._counts.numel()
    cap = max(1, min(cells, int(capacity)))
    tensors = [torch.zeros(cells, dtype=torch.uint8), torch.empty(cap, dtype=torch.long),
               torch.empty(cap, dtype=torch.long), torch.empty(cap * depth * g, dtype=c.dtype),
               torch.empty(cap * depth, dtype=c.dtype), torch.empty(cap * depth * d, dtype=c.dtype),
               torch.empty(cap * depth, dtype=torch.long), torch.empty(cap * depth, dtype=torch.long),
               torch.empty(cap * depth, dtype=torch.float64), torch.empty(cap * depth * d, dtype=torch.float64)]
    pointers = [t.data_ptr() for t in tensors[:2]] + [cap] + [t.data_ptr() for t in tensors[2:]]
    return torch.tensor(pointers, dtype=torch.long), tensors
