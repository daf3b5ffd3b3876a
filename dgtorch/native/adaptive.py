"""Native forms of adaptive sampling (adaptive.c without drift, drift.c with drift) and the
table of keyed samples they read.

``adaptive_advance`` and ``adaptive_drift_run`` take the arguments of the torch rounds they
stand in for (``dgtorch.adaptive``: the protocol, the container, the offspring after their
first sample, their replications, the evaluator and the call's noise seed) and give the
same container, counts and random streams, bit for bit, for any grid: the kernels hold no
grid arithmetic. When a kernel asks for sample k of an individual it hands over the
individual's descriptor sums before it (or links the request to the one of the sample
before, made in the same fetch); the fetch (``SampleTable.fill``) evaluates the samples,
forms the running sums in the kernels' order, divides by k + 1 as they do and asks the
container's grid for the cell of each mean, which it stores with the sample. The kernels
read the cell (or -1: off the grid) from the table.
"""

from __future__ import annotations

import threading

import torch

from dgtorch.grouping import first_of_runs
from dgtorch.keys import SAMPLE_BITS, key_of
from dgtorch.native.loader import FETCH, SUFFIX, TABLE_BLOCK, library, ptr
from dgtorch.task import check_evaluator_output

DEAD = -2  # a slot's code for an invalid sample (adaptive.h: A_DEAD); else its cell, or -1


class SampleTable:
    """Samples keyed by (uid, sample number), in an open-addressing table the adaptive
    kernels read (adaptive.h: consecutive samples of an individual share a block of
    slots). A slot holds the sample's fitness (float64), the individual's descriptor sums
    after it (``sums``, float64) and a code: the grid's cell of the mean those sums give,
    -1 when it is off the grid, ``DEAD`` when the sample is invalid. Grows by rehashing,
    keeping the load of every offset in a block under 1/2."""

    def __init__(self, descriptor_dim: int, capacity: int = 1024):
        self.d = int(descriptor_dim)
        self._allocate(max(8 * TABLE_BLOCK, 1 << (4 * max(capacity, 1) - 1).bit_length()))

    def _allocate(self, slots: int) -> None:
        self.key = torch.full((slots,), -1, dtype=torch.long)
        self.fitness = torch.empty(slots, dtype=torch.float64)
        self.sums = torch.empty(slots, self.d, dtype=torch.float64)
        self.code = torch.empty(slots, dtype=torch.int32)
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

    def fill(self, evaluator, seed: int, grid, num_cells: int, uid, sample, genotypes, pred, base) -> None:
        """Evaluate the keyed samples ``(uid, sample)`` of ``genotypes`` and store them.

        The sums before row i's sample are ``base[i]`` (``pred[i] == -1``) or the sums
        row ``pred[i]`` (an earlier row: the individual's previous sample) leads to; each
        row's sums after its sample are formed in that order, in float64, as the kernels
        add, and ``grid.index`` gives the cell of each mean ``sums / (sample + 1)``
        (ids in ``[0, num_cells)``, or -1)."""
        n = uid.shape[0]
        samples = check_evaluator_output(evaluator(genotypes, keys=key_of(seed, uid, sample)), evaluator, n, self.d)
        fitness, descriptors = _floats(samples.fitness, samples.descriptors)
        _check_rows(n, self.d, sample, fitness, descriptors, samples.valid)
        pred, base = pred.contiguous(), base.contiguous()
        sums = torch.empty(n, self.d, dtype=torch.float64)
        means = torch.empty(n, self.d, dtype=torch.float64)
        status = getattr(library(), f"running_sums_{SUFFIX[fitness.dtype]}")(
            n, self.d, ptr(sample), ptr(pred), ptr(base), ptr(descriptors), ptr(sums), ptr(means))
        if status:
            raise RuntimeError(f"sample table: request {status - 1} links to request "
                               f"{int(pred[status - 1])}, not an earlier one")
        cells = grid.index(means)
        self._add(uid, sample, fitness, descriptors, samples.valid, sums, cells, num_cells, means)

    def add(self, uid, sample, fitness, descriptors, valid, sums, cells, num_cells: int) -> None:
        """Store rows ``(n,)``: keys new to the table, the samples' fitness and
        ``descriptors (n, d)`` (a row with a non-finite value is stored as invalid), the
        descriptor ``sums (n, d)`` after each and the cell ``cells (n,)`` of their mean
        (in ``[0, num_cells)`` or -1)."""
        fitness, descriptors = _floats(fitness, descriptors)
        _check_rows(uid.shape[0], self.d, sample, fitness, descriptors, valid)
        self._add(uid, sample, fitness, descriptors, valid, sums, cells, num_cells, None)

    def _add(self, uid, sample, fitness, descriptors, valid, sums, cells, num_cells, means) -> None:
        n = uid.shape[0]
        load = max(self.offset_load.tolist()) + n  # at most: every new row on one offset
        if 2 * load * TABLE_BLOCK > self.key.numel():  # may pass 1/2: count exactly
            load = int((self.offset_load + torch.bincount(sample % TABLE_BLOCK, minlength=TABLE_BLOCK)).max())
        if 2 * load * TABLE_BLOCK > self.key.numel():
            used = self.key >= 0
            keys, old_fitness, old_sums, code = self.key[used], self.fitness[used], self.sums[used], self.code[used]
            self._allocate(TABLE_BLOCK << (4 * load - 1).bit_length())  # every offset's load then <= 1/4
            self._insert(keys >> SAMPLE_BITS, keys & ((1 << SAMPLE_BITS) - 1), old_fitness, None, code != DEAD,
                         old_sums, code.clamp(min=-1).long(), 1 << 62)
        status = self._insert(uid, sample, fitness, descriptors, valid, sums, cells, num_cells)
        if status:
            where = "" if means is None else f" (mean descriptor {means[status - 1].tolist()})"
            raise ValueError(f"the grid returned cell id {int(cells[status - 1])} for row {status - 1}{where}, "
                             f"outside [0, {num_cells}) and not -1")

    def _insert(self, uid, sample, fitness, descriptors, valid, sums, cells, num_cells) -> int:
        uid, sample, valid = uid.contiguous(), sample.contiguous(), valid.to(torch.bool).contiguous()
        sums, cells = sums.to(torch.float64).contiguous(), cells.to(torch.long).contiguous()
        status = getattr(library(), f"sample_table_insert_{SUFFIX[fitness.dtype]}")(
            uid.shape[0], self.d, self.mask, num_cells, ptr(uid), ptr(sample), ptr(fitness), ptr(descriptors),
            ptr(valid), ptr(sums), ptr(cells), ptr(self.key), ptr(self.fitness), ptr(self.sums), ptr(self.code),
            ptr(self.offset_load))
        if status < 0:  # the growth rule keeps every offset at most half full: a bug if reached
            raise RuntimeError(f"sample table: no free slot at one offset ({self.offset_load.tolist()} "
                               f"of {self.key.numel() // TABLE_BLOCK} each)")
        return status


def _floats(fitness, descriptors):
    """Fitness and descriptors in one kernel dtype (float64 unless both are float32),
    contiguous."""
    if fitness.dtype != descriptors.dtype or fitness.dtype not in SUFFIX:
        fitness, descriptors = fitness.to(torch.float64), descriptors.to(torch.float64)
    return fitness.contiguous(), descriptors.contiguous()


def _check_rows(n, d, sample, fitness, descriptors, valid) -> None:
    """Raise a ``ValueError`` naming the first of a batch's arrays of the wrong shape or
    dtype, with the expected and the given shape (as ``dgtorch.task.check_evaluator_output``
    does for an evaluator's output)."""
    if (sample.shape == fitness.shape == valid.shape == (n,) and descriptors.shape == (n, d)
            and fitness.is_floating_point() and descriptors.is_floating_point()):
        return
    for name, array, shape, floating in (("sample", sample, (n,), False), ("fitness", fitness, (n,), True),
                                         ("valid", valid, (n,), False), ("descriptors", descriptors, (n, d), True)):
        if array.shape != shape or (floating and not array.is_floating_point()):
            kind = "a float tensor" if floating else "a tensor"
            raise ValueError(f"sample table: {name} must be {kind} of shape {shape}, got {array.dtype} "
                             f"tensor of shape {tuple(array.shape)}")


HEDGE = 2  # samples asked per miss after the first pass
_scratch = threading.local()  # per thread: the drift kernel's large buffers, reused between calls


def _reused(name: str, shape: tuple, dtype: torch.dtype, fill=None) -> torch.Tensor:
    """A scratch tensor kept between calls (fresh pages for megabytes each generation cost
    more than the kernel's work on them). ``fill``: its value when first made; the kernel
    leaves such a tensor as it found it (the request hash set empty, no cell flagged)."""
    cache = _scratch.__dict__.setdefault("tensors", {})
    tensor = cache.get(name)
    if tensor is None or tuple(tensor.shape) != tuple(shape) or tensor.dtype != dtype or _stale(tensor):
        tensor = torch.empty(shape, dtype=dtype) if fill is None else torch.full(shape, fill, dtype=dtype)
        cache[name] = tensor
    return tensor


def _stale(tensor: torch.Tensor) -> bool:
    """A tensor made under ``torch.inference_mode`` cannot be written outside it: a loop
    run with ``inference_mode=False`` after one run with it needs fresh scratch."""
    return tensor.is_inference() and not torch.is_inference_mode_enabled()


def reused_table(descriptor_dim: int, capacity: int) -> SampleTable:
    """An empty ``SampleTable`` for at least ``capacity`` samples: this thread's previous
    one emptied when it is large enough (emptying costs less than fresh pages), else new."""
    table = _scratch.__dict__.get("table")
    if table is None or table.d != descriptor_dim or table.key.numel() < 4 * capacity or _stale(table.key):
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


def _lanes(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rows grouped by non-negative ``keys (n,)``, arrival order kept inside a group:
    ``order (n,)`` and each group's ``start``/``end`` positions in it."""
    n = keys.shape[0]
    order = torch.argsort(keys * n + torch.arange(n))
    start = torch.nonzero(first_of_runs(keys[order])).squeeze(1)
    end = torch.cat([start[1:], torch.tensor([n])])
    return start, end, order


def _store_pointers(store) -> list[int | None]:
    """The container storage the kernels edit: counts, genotypes, fitness, descriptors,
    uids, sample counts, fitness and descriptor sums."""
    return [ptr(t) for t in (store.counts, store.genotypes, store.fitness, store.descriptors, store.uids,
                             store.samples, store.sum_fitness, store.sum_descriptors)]


def adaptive_advance(protocol, container, offspring, replication, evaluator, seed: int) -> torch.Tensor:
    """Adaptive sampling without drift (adaptive.c): lanes of one cell's offspring in
    arrival order, run as far as the table's samples go; the lanes' requests are then
    evaluated in one call, and the lanes go on, until every lane has finished. Returns
    the evaluations ``(R,)`` after the first ones (``protocol.last_rounds``: the calls)."""
    store = container.store
    n, depth, dtype = replication.shape[0], container.depth, container.dtype
    g, d = container.genotype_dim, container.descriptor_dim
    cells = offspring.first_cell.contiguous()
    start, end, order = _lanes(cells + 1)  # by cell (no cell: one lane of rejects), then arrival
    position = start.clone()
    genotypes = offspring.genotypes.contiguous()
    uid = offspring.uids.contiguous()
    x_n, x_sumf = offspring.samples.clone(), offspring.sum_fitness.clone()
    x_sumbd, x_dead = offspring.sum_descriptors.clone().contiguous(), offspring.dead.clone()
    rep = replication.contiguous()
    burst = torch.full((n,), protocol.first_burst, dtype=torch.long)
    phase = torch.zeros(n, dtype=torch.long)
    evals = torch.zeros(container.num_replications, dtype=torch.long)
    rejected = torch.zeros(container.num_replications, dtype=torch.long)
    table = reused_table(d, capacity=8 * n)
    cap = n * (protocol.max_burst + depth)
    req_uid, req_k, req_src, req_pred = (torch.empty(cap, dtype=torch.long) for _ in range(4))
    req_base = torch.empty(cap, d, dtype=torch.float64)
    work = cell_workspace(container)
    kernel = getattr(library(), f"adaptive_advance_{SUFFIX[dtype]}")
    # The arguments, made once (a call per round): only the table's storage can change.
    before = (start.shape[0], depth, g, d, protocol.max_burst, int(protocol.speculate_challenges),
              *(ptr(t) for t in (start, end, position, order, genotypes, uid, x_n, x_sumf, x_sumbd, x_dead,
                                 cells, rep, burst, phase, evals, rejected)), *_store_pointers(store))
    after = (cap, *(ptr(t) for t in (req_uid, req_k, req_src, req_pred, req_base, *work)))
    arguments: tuple = ()  # set in the first round (table_storage is None there)
    table_storage = None
    rounds = 0
    while True:
        rounds += 1
        if table_storage != table.key.data_ptr():
            table_storage = table.key.data_ptr()
            arguments = (*before, table.mask, *(ptr(t) for t in (table.key, table.fitness, table.sums, table.code)),
                         *after)
        wanted = kernel(*arguments)
        if wanted == 0:
            break
        source = req_src[:wanted]
        own = source >= 0
        rows = torch.empty(wanted, g, dtype=dtype)
        rows[own] = genotypes[source[own]]
        rows[~own] = store.genotypes[-source[~own] - 1]
        table.fill(evaluator, seed, container.grid, container.num_cells, req_uid[:wanted], req_k[:wanted], rows,
                   req_pred[:wanted], req_base[:wanted])
    store.rejected.add_(rejected)
    protocol.last_rounds = rounds
    return evals


def adaptive_drift_run(protocol, container, offspring, replication, evaluator, seed: int) -> torch.Tensor:
    """Adaptive sampling with drift (drift.c): the sequential program, one replication's
    offspring after another in arrival order, in place.

    First up to ``protocol.optimistic_passes`` optimistic passes: the program runs with
    every missing sample replaced by a guess (the individual's running means) and
    requested (after the first pass with the individual's next sample); all its requests
    are then fetched in one call. Until its first miss a pass is the exact run: what it
    did up to the last offspring boundary before that miss is kept (the next pass starts
    there), the rest is undone from a backup of every cell it edited. A pass that meets no
    missing sample is kept whole. The passes stop once they miss few samples (at most
    ``max(4, n / 16)`` for ``n`` offspring); the exact run then goes on from where the
    last pass stopped being exact, fetching each missing sample when it needs it (with
    those it will likely ask for next: ``protocol.lookahead`` offspring ahead).
    ``protocol.backup_cells``: how many cells a pass may edit after its first miss
    (None: ``2 n + 64``; a pass that needs more is cut short). Sets
    ``protocol.last_passes`` (one dict per pass: misses, requests, cells backed up,
    whether it was cut short, the (lane, queue position) it was kept until) and
    ``protocol.last_rounds`` (evaluator calls). Returns the evaluations ``(R,)`` after
    the first ones.

    Raises what the evaluator raised, at once: the container is then a valid container,
    but the offspring in progress and the drifted members waiting for their re-add are
    lost (a run that stops there resumes from its last checkpoint)."""
    store, dtype = container.store, container.dtype
    g, d, depth = container.genotype_dim, container.descriptor_dim, container.depth
    n = replication.shape[0]
    start, end, queue = _lanes(replication)  # by replication, then arrival
    lanes = (start, end, queue, replication[queue][start].contiguous())
    # The offspring arrays the kernel reads and edits in place, in its argument order.
    arrays = [getattr(offspring, name).contiguous()
              for name in ("genotypes", "uids", "samples", "sum_fitness", "sum_descriptors", "dead", "first_cell")]
    totals = tuple(torch.zeros(container.num_replications, dtype=torch.long) for _ in range(2))  # evals, rejected
    table = reused_table(d, capacity=8 * n)
    request_capacity = (protocol.lookahead + 1) * (protocol.max_burst + 2 * depth)
    if protocol.optimistic_passes:
        request_capacity = max(request_capacity, 16 * n + 1024)
    req_uid = _reused("req_uid", (request_capacity,), torch.long)
    req_k = _reused("req_k", (request_capacity,), torch.long)
    req_geno = _reused("req_geno", (request_capacity, g), dtype)
    req_pred = _reused("req_pred", (request_capacity,), torch.long)
    req_base = _reused("req_base", (request_capacity, d), torch.float64)
    seen = _reused("seen", (1 << (2 * request_capacity - 1).bit_length(),), torch.long, fill=-1)
    seen_row = _reused("seen_row", seen.shape, torch.long)
    seen_slot = _reused("seen_slot", (request_capacity,), torch.long)
    table_state = torch.zeros(5, dtype=torch.long)
    errors, fetches = [], [0]

    def refresh():
        table_state.copy_(torch.tensor([table.key.data_ptr(), table.fitness.data_ptr(), table.sums.data_ptr(),
                                        table.code.data_ptr(), table.mask]))

    def on_fetch(count):
        try:
            fetches[0] += 1
            slots = table.key.numel()
            # views: consumed before the next fetch
            table.fill(evaluator, seed, container.grid, container.num_cells, req_uid[:count], req_k[:count],
                       req_geno[:count], req_pred[:count], req_base[:count])
            if table.key.numel() != slots:  # the table grew: new storage
                refresh()
            return 0
        except BaseException as error:  # reported after the kernel returns
            errors.append(error)
            return 1

    refresh()
    callback = FETCH(on_fetch)
    work = cell_workspace(container)
    kernel = getattr(library(), f"adaptive_drift_run_{SUFFIX[dtype]}")

    def run(lanes, evals, rejected, optimistic, undo, stats):
        start, end, queue, lane_rep = lanes
        failed = kernel(
            start.shape[0], depth, g, d, container.num_cells, protocol.max_burst, protocol.first_burst,
            protocol.lookahead, 1, int(protocol.speculate_challenges),
            ptr(start), ptr(end), ptr(queue), ptr(lane_rep),
            *(ptr(a) for a in arrays), ptr(evals), ptr(rejected), *_store_pointers(store),
            ptr(table_state), request_capacity, ptr(req_uid), ptr(req_k), ptr(req_geno), ptr(req_pred),
            ptr(req_base), ptr(seen), seen.numel() - 1, ptr(seen_slot), ptr(seen_row), callback,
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
        protocol.last_passes = _drift_passes(run, on_fetch, errors, container, lanes, totals, n,
                                             protocol.optimistic_passes, protocol.backup_cells)
    except BaseException:
        _forget_scratch()
        raise
    store.rejected.add_(totals[1])
    protocol.last_rounds = fetches[0]
    return totals[0]


def _drift_passes(run, on_fetch, errors, container, lanes, totals, n, optimistic_passes,
                  backup_cells) -> list[dict]:
    """The optimistic passes, then (unless one was exact) the exact run; see
    ``adaptive_drift_run``. ``run(lanes, evals, rejected, optimistic, undo, stats)`` calls
    the kernel; ``totals``: the evaluations and rejections ``(R,)`` counted so far."""
    total_evals, total_rejected = totals
    passes = []
    if optimistic_passes:
        kept_evals, kept_rejected = torch.zeros_like(total_evals), torch.zeros_like(total_rejected)
        undo, _buffers = undo_buffers(container, 2 * n + 64 if backup_cells is None else backup_cells,
                                  kept_evals, kept_rejected)
        stats = torch.zeros(5, dtype=torch.long)
        for attempt in range(optimistic_passes):
            # The pass counts into scratch; the kernel copies the counts of the part it keeps.
            evals, rejected = torch.zeros_like(total_evals), torch.zeros_like(total_rejected)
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
            total_evals += kept_evals
            total_rejected += kept_rejected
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
    run(lanes, total_evals, total_rejected, False, None, None)
    return passes


def undo_buffers(container, capacity: int, kept_evals, kept_rejected) -> tuple[torch.Tensor, list[torch.Tensor]]:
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
    tensors = [_reused(name, shape, dtype, fill=0 if name == "touched" else None)
               for name, (shape, dtype) in shapes.items()]
    tensors += [kept_evals, kept_rejected]
    pointers = [t.data_ptr() for t in tensors[:2]] + [cap] + [t.data_ptr() for t in tensors[2:]]
    return torch.tensor(pointers, dtype=torch.long), tensors
