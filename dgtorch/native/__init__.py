"""Native CPU kernels for the hot paths: the inserts, Deep-Grid's roulette, Cartesian cell ids.

The containers' batched torch code is the reference; on a CPU it spends most of a large
batch's time in the fixed cost of ~20 tensor ops per call. ``kernels.c`` holds the same
rules as plain sequential loops over the rows, compiled on first use with the system's C
compiler (``$CC``, else ``cc``) into a cache folder and loaded with ``ctypes``. Given the
same random numbers the two paths give bit-identical containers and parents (tested), so
the choice never changes a run's results, only its speed.

- Used for CPU tensors when a compiler is found; GPU tensors always take the torch path.
- ``DGTORCH_NATIVE=0`` in the environment, or ``set_enabled(False)``, turns it off.
- The build goes to ``$DGTORCH_CACHE`` (default ``~/.cache/dgtorch``); when it fails
  (no compiler, read-only disk) a warning says why once and the torch path is used.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch

_SOURCE = Path(__file__).with_name("kernels.c")
_FLAGS = ["-O3", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-shared"]
_VERSION = 8

_library = None  # the loaded ctypes library, once built
_failure: str | None = None  # why it could not be built, once tried
_enabled = os.environ.get("DGTORCH_NATIVE", "1").strip().lower() not in ("0", "off", "false", "no")


def set_enabled(enabled: bool) -> None:
    """Turn the native kernels on or off for this process (tests compare both paths)."""
    global _enabled
    _enabled = bool(enabled)


@contextlib.contextmanager
def switched(enabled: bool):
    """``with switched(False): ...`` runs a block with the kernels off (or on), then
    restores the previous setting; benchmarks and tests time or compare both paths."""
    before = _enabled
    set_enabled(enabled)
    try:
        yield
    finally:
        set_enabled(before)


def enabled() -> bool:
    """True when the switch is on (it says nothing of whether the build works)."""
    return _enabled


def _cache_dir() -> Path:
    root = os.environ.get("DGTORCH_CACHE")
    if root:
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dgtorch"


def _build() -> ctypes.CDLL:
    compiler = os.environ.get("CC", "cc")
    if shutil.which(compiler) is None:
        raise RuntimeError(f"no C compiler ({compiler!r} is not on PATH)")
    source = _SOURCE.read_bytes()
    key = hashlib.sha256(source + " ".join([compiler, *_FLAGS, platform.machine()]).encode()).hexdigest()[:16]
    folder = _cache_dir()
    library = folder / f"kernels-{key}.so"
    if not library.exists():
        folder.mkdir(parents=True, exist_ok=True)
        # Build beside the target and rename: processes building at once never load a half file.
        fd, partial = tempfile.mkstemp(suffix=".so", dir=folder)
        os.close(fd)
        try:
            result = subprocess.run([compiler, *_FLAGS, str(_SOURCE), "-o", partial, "-lm"],
                                    capture_output=True, text=True, timeout=120)
            if result.returncode != 0:
                raise RuntimeError(f"{compiler} failed: {result.stderr.strip()[:500]}")
            os.replace(partial, library)
        finally:
            if os.path.exists(partial):
                os.unlink(partial)
    lib = ctypes.CDLL(str(library))
    if lib.dgtorch_kernels_version() != _VERSION:
        raise RuntimeError(f"{library} is a build of another version")
    kinds = {"i": ctypes.c_int64, "p": ctypes.c_void_p, "f": FETCH}
    for name, (returns, signature, typed) in _SIGNATURES.items():
        for function_name in [f"{name}_{suffix}" for suffix in _SUFFIX.values()] if typed else [name]:
            function = getattr(lib, function_name)
            function.restype = ctypes.c_int64 if returns else None
            # Declared argument types let calls pass plain ints (pointers included), which
            # ctypes converts faster than wrapper objects: calls come every generation.
            function.argtypes = [kinds[k] for k in signature]
    return lib


# Argument kinds of each kernel, as in kernels.c: i = int64, p = pointer, f = FETCH callback.
# (returns int64, argument kinds, one version per float dtype) of each kernel.
_SIGNATURES = {
    "deep_grid_insert": (True, "iiiii" + "p" * 16, True),
    "map_elites_insert": (True, "iiii" + "p" * 14, True),
    "roulette": (False, "ii" + "p" * 6, True),
    "cartesian_index": (False, "ii" + "p" * 4 + "i" + "p", True),
    "adaptive_advance": (True, "iiiiii" + "p" * 24 + "i" + "p" * 4 + "i" + "p" * 9, True),
    "sample_table_insert": (False, "iii" + "p" * 9, False),
    "adaptive_drift_run": (True, "i" * 11 + "ppp" + "i" + "p" * 20 + "pi" + "ppppipf" + "p" * 6, True),
}
FETCH = ctypes.CFUNCTYPE(ctypes.c_int64, ctypes.c_int64)  # the drift kernel's sample callback


def library() -> ctypes.CDLL | None:
    """The loaded kernels, building them on first call; None when disabled or unbuildable."""
    global _library, _failure
    if not _enabled:
        return None
    if _library is None and _failure is None:
        try:
            _library = _build()
        except (OSError, RuntimeError, subprocess.SubprocessError) as error:
            _failure = str(error)
            warnings.warn(f"dgtorch: native CPU kernels unavailable ({_failure}); using the torch "
                          f"path, which gives the same results more slowly", RuntimeWarning, stacklevel=3)
    return _library


def usable(*tensors: torch.Tensor) -> bool:
    """Whether the kernels can serve these tensors: on the CPU, float32/float64 where
    floating point, kernels built (other dtypes and devices take the torch path)."""
    return all(t.device.type == "cpu" and (not t.is_floating_point() or t.dtype in _SUFFIX)
               for t in tensors) and library() is not None


_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}
_LANES = 4  # LANES in kernels.c


def _ptr(tensor: torch.Tensor | None) -> int | None:
    return None if tensor is None else tensor.data_ptr()


def _rows(values: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return values.to(dtype=dtype).contiguous()


def _require(condition: bool, what: str) -> None:
    if not condition:
        raise ValueError(f"native kernel: {what}")


def _check_store(store_genotypes, store_fitness, store_descriptors, counts):
    dtype = store_fitness.dtype
    _require(dtype in _SUFFIX, f"container dtype must be float32 or float64, got {dtype}")
    for t in (store_genotypes, store_fitness, store_descriptors, counts):
        _require(t.is_contiguous() and t.device.type == "cpu", "container storage must be contiguous CPU tensors")
    _require(store_genotypes.dtype == dtype and store_descriptors.dtype == dtype, "mixed container dtypes")
    _require(counts.dtype == torch.long, "counts must be int64")


def _check_status(status: int, cells: torch.Tensor, num_cells: int) -> None:
    if status:  # the kernel refused the batch before writing anything
        raise ValueError(f"the grid returned cell id {int(cells[status - 1])} for row {status - 1}, "
                         f"outside [0, {num_cells}) and not -1")


def _insert_rows(cells, replication, genotypes, fitness, descriptors, store_fitness, rejected):
    dtype = store_fitness.dtype
    _require(cells.dtype == torch.long, "cells must be int64")
    _require(rejected.dtype == torch.long and rejected.is_contiguous(), "rejected counts must be contiguous int64")
    if replication is not None:
        _require(replication.dtype == torch.long, "replication must be int64")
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
    _require(writer.dtype == torch.int32 and writer.is_contiguous() and writer.numel() == store_fitness.numel(),
             "writer must be a contiguous int32 table with one entry per slot")
    _require(store_fitness.numel() == counts.numel() * depth - depth + 1, "storage and counts disagree")
    _require(random_slots.dtype == torch.long, "random slots must be int64")
    cells, replication, genotypes, fitness, descriptors = _insert_rows(
        cells, replication, genotypes, fitness, descriptors, store_fitness, rejected)
    random_slots = random_slots.contiguous()
    _require(genotypes.shape[1] * store_fitness.numel() == store_genotypes.numel(), "genotype width mismatch")
    _require(descriptors.shape[1] * store_fitness.numel() == store_descriptors.numel(), "descriptor width mismatch")
    target = torch.empty(n, dtype=torch.long)
    valid, survived, first_arrival = (torch.empty(n, dtype=torch.bool) for _ in range(3))
    status = getattr(library(), f"deep_grid_insert_{_SUFFIX[store_fitness.dtype]}")(
        n, counts.numel() - 1, depth, genotypes.shape[1],
        descriptors.shape[1], _ptr(cells), _ptr(replication), _ptr(random_slots),
        _ptr(genotypes), _ptr(fitness), _ptr(descriptors), _ptr(counts), _ptr(writer), _ptr(target),
        _ptr(store_genotypes), _ptr(store_fitness), _ptr(store_descriptors),
        _ptr(valid), _ptr(rejected), _ptr(survived), _ptr(first_arrival))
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
    _require(writer.dtype == torch.int32 and writer.is_contiguous() and writer.numel() == counts.numel(),
             "writer must be a contiguous int32 table with one entry per cell")
    _require(store_fitness.numel() == counts.numel(), "depth-1 storage must have one slot per cell")
    cells, replication, genotypes, fitness, descriptors = _insert_rows(
        cells, replication, genotypes, fitness, descriptors, store_fitness, rejected)
    _require(genotypes.shape[1] * store_fitness.numel() == store_genotypes.numel(), "genotype width mismatch")
    _require(descriptors.shape[1] * store_fitness.numel() == store_descriptors.numel(), "descriptor width mismatch")
    valid, survived, newly_filled = (torch.empty(n, dtype=torch.bool) for _ in range(3))
    status = getattr(library(), f"map_elites_insert_{_SUFFIX[store_fitness.dtype]}")(
        n, counts.numel() - 1, genotypes.shape[1], descriptors.shape[1],
        _ptr(cells), _ptr(replication), _ptr(genotypes), _ptr(fitness), _ptr(descriptors),
        _ptr(counts), _ptr(writer), _ptr(store_genotypes), _ptr(store_fitness), _ptr(store_descriptors),
        _ptr(valid), _ptr(rejected), _ptr(survived), _ptr(newly_filled))
    _check_status(status, cells, counts.numel() - 1)
    return valid, survived, newly_filled


def roulette(cells, u, *, depth, counts, store_fitness):
    """Deep-Grid's in-cell roulette on cells ``(N,)`` read from flat ``store_fitness``
    ``(cells*depth + 1,)`` with ``counts``; ``u (N,)`` uniforms in the fitness dtype.
    Returns slots ``(N,)`` long, bit-identical to ``roulette_slots`` given the same ``u``.
    """
    dtype = store_fitness.dtype
    _require(dtype in _SUFFIX, f"container dtype must be float32 or float64, got {dtype}")
    _require(store_fitness.is_contiguous() and counts.is_contiguous() and counts.dtype == torch.long,
             "storage must be contiguous, counts int64")
    _require(u.dtype == dtype and cells.dtype == torch.long, "u must have the fitness dtype, cells int64")
    cells, u = cells.contiguous(), u.contiguous()
    slots = torch.empty(cells.shape[0], dtype=torch.long)
    work = torch.empty(_LANES * depth, dtype=dtype)
    getattr(library(), f"roulette_{_SUFFIX[dtype]}")(
        cells.shape[0], depth, _ptr(cells), _ptr(store_fitness),
        _ptr(counts), _ptr(u), _ptr(slots), _ptr(work))
    return slots


def cartesian_index(descriptors, scale, last, strides, round_binning: bool):
    """``CartesianGrid.index`` of ``descriptors (B, d)`` (float32/float64) with the grid's
    tables ``scale (d,)`` and ``last (d,)`` in their dtype and ``strides (d,)`` long.
    Returns cells ``(B,)`` long, -1 outside ``[0, 1]^d`` or NaN, bit-identical to torch's."""
    dtype = descriptors.dtype
    _require(dtype in _SUFFIX, f"descriptors must be float32 or float64, got {dtype}")
    _require(scale.dtype == dtype and last.dtype == dtype and strides.dtype == torch.long, "grid tables")
    descriptors = descriptors.contiguous()
    cells = torch.empty(descriptors.shape[0], dtype=torch.long)
    getattr(library(), f"cartesian_index_{_SUFFIX[dtype]}")(
        descriptors.shape[0], descriptors.shape[1], _ptr(descriptors),
        _ptr(scale.contiguous()), _ptr(last.contiguous()), _ptr(strides.contiguous()),
        int(round_binning), _ptr(cells))
    return cells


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
            self._insert(keys >> 24, keys & ((1 << 24) - 1), *old[1:])
        self._insert(uid, sample, fitness, descriptors, valid)
        self.size += n

    def _insert(self, uid, sample, fitness, descriptors, valid) -> None:
        uid, sample = uid.contiguous(), sample.contiguous()
        fitness = fitness.to(torch.float64).contiguous()
        descriptors = descriptors.to(torch.float64).contiguous()
        valid = valid.contiguous()
        library().sample_table_insert(uid.shape[0], self.d, self.mask, _ptr(uid), _ptr(sample), _ptr(fitness),
                                      _ptr(descriptors), _ptr(valid), _ptr(self.key), _ptr(self.fitness),
                                      _ptr(self.descriptors), _ptr(self.valid))


def adaptive_advance(lanes, offspring, container, table: SampleTable, requests, work, max_burst: int,
                     speculate: bool) -> int:
    """Run every lane of adaptive sampling (no drift) as far as the table's samples go.

    ``lanes``: (start, end, position, queue) long tensors; ``offspring``: dict of the
    offspring arrays (see dgtorch.adaptive); ``requests``: (uid, sample, source) long
    buffers the kernel fills; ``work``: per-cell workspace. Updates everything in place and
    returns how many samples it requests (0: every lane has finished)."""
    c = container
    dtype = c._fitness.dtype
    start, end, position, queue = lanes
    o = offspring
    uid, sample, source = requests
    return getattr(library(), f"adaptive_advance_{_SUFFIX[dtype]}")(
        start.shape[0], c.depth, c.genotype_dim, c.descriptor_dim, max_burst, int(speculate),
        _ptr(start), _ptr(end), _ptr(position), _ptr(queue),
        _ptr(o["geno"]), _ptr(o["uid"]), _ptr(o["n"]), _ptr(o["sumf"]), _ptr(o["sumbd"]), _ptr(o["dead"]),
        _ptr(o["cell"]), _ptr(o["rep"]), _ptr(o["burst"]), _ptr(o["phase"]), _ptr(o["evals"]), _ptr(o["rejected"]),
        _ptr(c._counts), _ptr(c._genotypes), _ptr(c._fitness), _ptr(c._descriptors), _ptr(c._uids), _ptr(c._samples),
        _ptr(c._sum_fitness), _ptr(c._sum_descriptors),
        table.mask, _ptr(table.key), _ptr(table.fitness), _ptr(table.descriptors), _ptr(table.valid),
        uid.shape[0], _ptr(uid), _ptr(sample), _ptr(source),
        *(_ptr(w) for w in work))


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
    work = (torch.empty(depth, dtype=torch.long), torch.empty(depth * g, dtype=dtype),
            torch.empty(depth, dtype=torch.long), torch.empty(depth, dtype=torch.long),
            torch.empty(depth, dtype=torch.float64), torch.empty(depth * d, dtype=torch.float64))
    failed = getattr(library(), f"adaptive_drift_run_{_SUFFIX[dtype]}")(
        start.shape[0], depth, g, d, c.num_cells, max_burst, first_burst, lookahead, member_extra, 1,
        int(speculate),
        _ptr(scale), _ptr(last), _ptr(strides), int(grid.binning == "round"),
        _ptr(start), _ptr(end), _ptr(queue), _ptr(lane_rep),
        _ptr(o["geno"]), _ptr(o["uid"]), _ptr(o["n"]), _ptr(o["sumf"]), _ptr(o["sumbd"]), _ptr(o["dead"]),
        _ptr(o["evals"]), _ptr(o["rejected"]),
        _ptr(c._counts), _ptr(c._genotypes), _ptr(c._fitness), _ptr(c._descriptors), _ptr(c._uids), _ptr(c._samples),
        _ptr(c._sum_fitness), _ptr(c._sum_descriptors),
        _ptr(state), request_capacity, _ptr(req_uid), _ptr(req_k), _ptr(req_geno),
        _ptr(seen), seen.numel() - 1, _ptr(seen_slot), callback,
        *(_ptr(w) for w in work))
    if errors:
        raise errors[0]
    if failed == 2:
        raise RuntimeError("adaptive sampling kernel: re-adds of drifted members nested deeper than "
                           "2000 levels; set DGTORCH_NATIVE=0 to use the batched torch protocol")
    if failed:
        raise RuntimeError("adaptive sampling kernel: a requested sample never arrived")


__all__ = ["SampleTable", "adaptive_drift_run", "adaptive_advance", "cartesian_index", "enabled", "set_enabled", "switched", "library", "usable", "deep_grid_insert", "map_elites_insert", "roulette"]
