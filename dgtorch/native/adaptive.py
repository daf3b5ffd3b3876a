"""Wrappers of the adaptive-sampling kernels (adaptive.c, drift.c) and the table of keyed
samples they read."""

from __future__ import annotations

import threading

import torch

from dgtorch.native.loader import FETCH, SUFFIX, library, ptr
from dgtorch.noise import SAMPLE_BITS


TABLE_BLOCK = 8  # as in adaptive.h: sample k of an individual sits at offset k % 8 of a block


class SampleTable:
    """Samples keyed by (uid, sample number): fitness, descriptor (float64) and validity,
    in an open-addressing table the adaptive kernels read (adaptive.h: consecutive samples
    of an individual share a block of slots). Grows by rehashing, keeping the load of every
    offset in a block under 1/2."""

    def __init__(self, descriptor_dim: int, capacity: int = 1024):
        self.d = int(descriptor_dim)
        self._allocate(max(8 * TABLE_BLOCK, 1 << (4 * max(capacity, 1) - 1).bit_length()))

    def _allocate(self, slots: int) -> None:
        self.key = torch.full((slots,), -1, dtype=torch.long)
        self.fitness = torch.empty(slots, dtype=torch.float64)
        self.descriptors = torch.empty(slots, self.d, dtype=torch.float64)
        self.valid = torch.empty(slots, dtype=torch.bool)
        self.offset_load = torch.zeros(TABLE_BLOCK, dtype=torch.long)  # samples at each offset of a block

    @property
    def mask(self) -> int:
        return self.key.numel() - 1

    @property
    def size(self) -> int:
        """Samples stored."""
        return int(self.offset_load.sum())

    def clear(self) -> None:
        """Empty the table, keeping its storage."""
        self.key.fill_(-1)
        self.offset_load.zero_()

    def add(self, uid, sample, fitness, descriptors, valid) -> None:
        """Store rows ``(n,)`` (``descriptors (n, d)``); keys must be new to the table. A
        row whose fitness or descriptor is not finite is stored as invalid."""
        n = uid.shape[0]
        if not (sample.shape == fitness.shape == valid.shape == (n,) and descriptors.shape == (n, self.d)
                and fitness.is_floating_point() and descriptors.is_floating_point()):
            raise ValueError(f"sample table: need uid, sample, fitness, valid of shape ({n},) and float "
                             f"descriptors ({n}, {self.d}); got {tuple(sample.shape)}, {tuple(fitness.shape)}, "
                             f"{tuple(valid.shape)}, {tuple(descriptors.shape)}")
        load = max(self.offset_load.tolist()) + n  # at most: every new row on one offset
        if 2 * load * TABLE_BLOCK > self.key.numel():  # may pass 1/2: count exactly
            load = int((self.offset_load + torch.bincount(sample % TABLE_BLOCK, minlength=TABLE_BLOCK)).max())
        if 2 * load * TABLE_BLOCK > self.key.numel():
            used = self.key >= 0
            old = (self.key[used], self.fitness[used], self.descriptors[used], self.valid[used])
            self._allocate(TABLE_BLOCK << (4 * load - 1).bit_length())  # every offset's load then <= 1/4
            keys = old[0]
            self._insert(keys >> SAMPLE_BITS, keys & ((1 << SAMPLE_BITS) - 1), *old[1:])
        self._insert(uid, sample, fitness, descriptors, valid)

    def _insert(self, uid, sample, fitness, descriptors, valid) -> None:
        if fitness.dtype != descriptors.dtype or fitness.dtype not in SUFFIX:
            fitness, descriptors = fitness.to(torch.float64), descriptors.to(torch.float64)
        uid, sample, valid = uid.contiguous(), sample.contiguous(), valid.to(torch.bool).contiguous()
        fitness, descriptors = fitness.contiguous(), descriptors.contiguous()
        full = getattr(library(), f"sample_table_insert_{SUFFIX[fitness.dtype]}")(
            uid.shape[0], self.d, self.mask, ptr(uid), ptr(sample), ptr(fitness), ptr(descriptors), ptr(valid),
            ptr(self.key), ptr(self.fitness), ptr(self.descriptors), ptr(self.valid), ptr(self.offset_load))
        if full:  # the growth rule keeps every offset at most half full: a bug if reached
            raise RuntimeError(f"sample table: no free slot at one offset ({self.offset_load.tolist()} "
                               f"of {self.key.numel() // TABLE_BLOCK} each)")


HEDGE = 2  # samples asked per miss after the first pass
_scratch = threading.local()  # per thread: the drift kernel's large buffers, reused between calls


def _reused(name: str, shape: tuple, dtype: torch.dtype, fill=None) -> torch.Tensor:
    """A scratch tensor kept between calls (fresh pages for megabytes each generation cost
    more than the kernel's work on them). ``fill``: its value when first made; the kernel
    leaves such a tensor as it found it (the request hash set empty, no cell flagged)."""
    cache = _scratch.__dict__.setdefault("tensors", {})
    tensor = cache.get(name)
    if tensor is None or tuple(tensor.shape) != tuple(shape) or tensor.dtype != dtype:
        tensor = torch.empty(shape, dtype=dtype) if fill is None else torch.full(shape, fill, dtype=dtype)
        cache[name] = tensor
    return tensor


def reused_table(descriptor_dim: int, capacity: int) -> SampleTable:
    """An empty ``SampleTable`` for at least ``capacity`` samples: this thread's previous
    one emptied when it is large enough (emptying costs less than fresh pages), else new."""
    table = _scratch.__dict__.get("table")
    if table is None or table.d != descriptor_dim or table.key.numel() < 4 * capacity:
        table = SampleTable(descriptor_dim, capacity)
        _scratch.table = table
    else:
        table.clear()
    return table


def _forget_scratch() -> None:
    """After a failed call: the kept tensors may not be as the kernel expects them."""
    _scratch.__dict__.pop("tensors", None)
    _scratch.__dict__.pop("table", None)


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

    First up to ``optimistic_passes`` optimistic passes: the program runs with every missing
    sample replaced by a guess (the individual's running means) and requested (after the
    first pass with the individual's next sample); all its requests are then fetched
    in one call. Until its first miss a pass is the exact run: what it did up to the last
    offspring boundary before that miss is kept (the next pass starts there), the rest is
    undone from a backup of every cell it edited. A pass that meets no missing sample is
    kept whole. The passes stop once they miss few samples (at most ``max(4, n / 16)``
    for ``n`` offspring); the exact run then goes on from where the last pass stopped being
    exact, fetching each missing sample when it needs it (with those it will likely ask
    for next). ``backup_cells``: how many cells a pass may edit after its first miss
    (default ``2 n + 64``; a pass that needs more is cut short). Returns one dict per
    optimistic pass (misses, requests, cells backed up, whether it was cut short, the
    (lane, queue position) it was kept until: its first miss was in that offspring).

    Raises what ``fetch`` raised, at once: the container is then a valid container, but
    the offspring in progress and the drifted members waiting for their re-add are lost
    (a run that stops there resumes from its last checkpoint)."""
    c, dtype = container, container.dtype
    grid = c.grid
    scale, last, strides = grid._tables(torch.device("cpu"), torch.float64)
    queue = lanes[2]
    o = offspring
    n = queue.shape[0]
    g, d, depth = c.genotype_dim, c.descriptor_dim, c.depth
    if optimistic_passes:
        request_capacity = max(request_capacity, 16 * n + 1024)
    req_uid = _reused("req_uid", (request_capacity,), torch.long)
    req_k = _reused("req_k", (request_capacity,), torch.long)
    req_geno = _reused("req_geno", (request_capacity, g), dtype)
    seen = _reused("seen", (1 << (2 * request_capacity - 1).bit_length(),), torch.long, fill=-1)
    seen_slot = _reused("seen_slot", (request_capacity,), torch.long)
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

    def run(lanes, evals, rejected, optimistic, undo, stats):
        start, end, queue, lane_rep = lanes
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

    try:
        return _drift_passes(run, on_fetch, errors, c, lanes, o, n, optimistic_passes, backup_cells)
    except BaseException:
        _forget_scratch()
        raise


def _drift_passes(run, on_fetch, errors, container, lanes, o, n, optimistic_passes, backup_cells) -> list[dict]:
    """The optimistic passes, then (unless one was exact) the exact run; see
    ``adaptive_drift_run``. ``run(lanes, evals, rejected, optimistic, undo, stats)`` calls
    the kernel."""
    passes = []
    if optimistic_passes:
        kept_evals, kept_rejected = torch.zeros_like(o["evals"]), torch.zeros_like(o["rejected"])
        undo, _buffers = undo_buffers(container, 2 * n + 64 if backup_cells is None else backup_cells,
                                  kept_evals, kept_rejected)
        stats = torch.zeros(5, dtype=torch.long)
        for attempt in range(optimistic_passes):
            # The pass counts into scratch; the kernel copies the counts of the part it keeps.
            evals, rejected = torch.zeros_like(o["evals"]), torch.zeros_like(o["rejected"])
            kept_evals.zero_()
            kept_rejected.zero_()
            # Misses after the first pass are mostly paths a wrong guess hid: the individual
            # on such a path will likely want more of its samples, so ask for 2 at a time.
            hedge = 1 if attempt == 0 else HEDGE
            full = run(lanes, evals, rejected, hedge, undo, stats) == 3  # backup overflowed: cut short
            misses, requests, touched, lane, position = stats.tolist()
            passes.append({"misses": misses, "requests": requests, "touched": touched, "cut_short": full,
                           "kept_until": (lane, position)})
            # What the pass did before its first miss is exact and stays; the rest is undone.
            o["evals"] += kept_evals
            o["rejected"] += kept_rejected
            if not full and misses == 0:  # met no missing sample: it was the exact run
                return passes
            start, end, queue, lane_rep = lanes
            start = start[lane:].clone()
            start[0] = position
            lanes = (start, end[lane:], queue, lane_rep[lane:])
            if requests and on_fetch(requests):
                raise errors[0]
            if full or requests == 0 or misses <= max(4, n // 16):
                break
    run(lanes, o["evals"], o["rejected"], False, None, None)
    return passes


def undo_buffers(container, capacity: int, kept_evals, kept_rejected) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Backup of the cells an optimistic pass edits: a flag per cell, the list of edited
    cells, and each one's count and members (room for ``capacity`` cells); then where the
    kernel writes the evaluations and rejections ``(R,)`` of the part of the pass it kept.
    Returns the pointer table the kernel reads and the tensors."""
    c = container
    depth, g, d = c.depth, c.genotype_dim, c.descriptor_dim
    cells = c._counts.numel()
    cap = max(1, min(cells, int(capacity)))
    shapes = {"touched": ((cells,), torch.uint8), "touched_list": ((cap,), torch.long),
              "b_count": ((cap,), torch.long), "b_geno": ((cap * depth * g,), c.dtype),
              "b_fit": ((cap * depth,), c.dtype), "b_desc": ((cap * depth * d,), c.dtype),
              "b_uid": ((cap * depth,), torch.long), "b_n": ((cap * depth,), torch.long),
              "b_sumf": ((cap * depth,), torch.float64), "b_sumbd": ((cap * depth * d,), torch.float64)}
    tensors = [_reused(name, shape, dtype, fill=0 if name == "touched" else None)
               for name, (shape, dtype) in shapes.items()]
    tensors += [kept_evals, kept_rejected]
    pointers = [t.data_ptr() for t in tensors[:2]] + [cap] + [t.data_ptr() for t in tensors[2:]]
    return torch.tensor(pointers, dtype=torch.long), tensors
