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
                       request_capacity: int) -> None:
    """Adaptive sampling with drift, one replication's offspring after another, in place.

    ``lanes``: (start, end, queue, replication) long tensors (each replication's offspring
    in arrival order); ``offspring``: the offspring arrays after their first sample;
    ``fetch(uid, sample, genotypes)`` evaluates requested samples into ``table``. Raises
    what ``fetch`` raised, at once: the container is then a valid container, but the
    offspring in progress and the drifted members waiting for their re-add are lost (a run
    that stops there resumes from its last checkpoint)."""
    c, dtype = container, container.dtype
    grid = c.grid
    scale, last, strides = grid._tables(torch.device("cpu"), torch.float64)
    start, end, queue, lane_rep = lanes
    o = offspring
    g, d, depth = c.genotype_dim, c.descriptor_dim, c.depth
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

    def on_fetch(n):
        try:
            slots = table.key.numel()
            fetch(req_uid[:n], req_k[:n], req_geno[:n])  # views: consumed before the next fetch
            if table.key.numel() != slots:  # the table grew: new storage
                refresh()
            return 0
        except BaseException as error:  # reported after the kernel returns
            errors.append(error)
            return 1

    refresh()
    callback = FETCH(on_fetch)
    work = cell_workspace(c)
    failed = getattr(library(), f"adaptive_drift_run_{SUFFIX[dtype]}")(
        start.shape[0], depth, g, d, c.num_cells, max_burst, first_burst, lookahead, member_extra,
        int(speculate),
        ptr(scale), ptr(last), ptr(strides), int(grid.binning == "round"),
        ptr(start), ptr(end), ptr(queue), ptr(lane_rep),
        ptr(o["geno"]), ptr(o["uid"]), ptr(o["n"]), ptr(o["sumf"]), ptr(o["sumbd"]), ptr(o["dead"]),
        ptr(o["evals"]), ptr(o["rejected"]),
        ptr(c._counts), ptr(c._genotypes), ptr(c._fitness), ptr(c._descriptors), ptr(c._uids), ptr(c._samples),
        ptr(c._sum_fitness), ptr(c._sum_descriptors),
        ptr(state), request_capacity, ptr(req_uid), ptr(req_k), ptr(req_geno),
        ptr(seen), seen.numel() - 1, ptr(seen_slot), callback,
        *(ptr(w) for w in work))
    if errors:
        raise errors[0]
    if failed == 2:
        raise RuntimeError("adaptive sampling kernel: re-adds of drifted members nested deeper than "
                           "2000 levels; set DGTORCH_NATIVE=0 to use the batched torch protocol")
    if failed:
        raise RuntimeError("adaptive sampling kernel: a requested sample never arrived")


