"""The table of keyed samples the native adaptive-sampling kernels read
(``dgtorch/native/adaptive.py``), and the scratch the kernels keep between calls.

A sample is keyed by (uid, sample number). When a kernel asks for sample k of an
individual it hands over the individual's descriptor sums before it (or links the request
to the one of the sample before, made in the same fetch); the fetch
(``SampleTable.fill_requests``, one keyed evaluation request: ``dgtorch.requests``) has the
samples evaluated, forms the running sums in the kernels' order, divides by k + 1 as they
do and asks the container's grid for the cell of each mean, which it stores with the
sample. The kernels read the cell (or -1: off the grid) from the table.

Large buffers (the sample table, the drift kernel's request and backup arrays) are kept
per thread between calls (``Scratch``): fresh pages for megabytes each generation cost more
than the kernels' work on them. A call holds them while it runs, so that one suspended at a
request (an ask/tell generation waiting for ``tell()``) keeps its own.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Protocol

import torch

from dgtorch.keys import SAMPLE_BITS, key_of
from dgtorch.native.loader import SUFFIX, TABLE_BLOCK, library, ptr
from dgtorch.requests import Request, Requests, drive, evaluator_answer

if TYPE_CHECKING:
    from dgtorch.types import Evaluation

DEAD = -2  # a slot's code for an invalid sample (adaptive.h: A_DEAD); else its cell, or -1


class GridLike(Protocol):
    """What the fetch reads of a container's grid (``dgtorch.interfaces.Grid`` has it):
    ``index``, descriptors ``(n, d)`` -> cell ids ``(n,)`` long, -1 off the grid."""

    def index(self, descriptors: torch.Tensor) -> torch.Tensor: ...


class KeyedEvaluatorLike(Protocol):
    """How the fetch calls the evaluator (``dgtorch.interfaces.KeyedEvaluator`` takes it):
    genotypes ``(n, G)`` and int64 ``keys (n,)`` -> an ``Evaluation`` of ``n`` rows."""

    def __call__(self, genotypes: torch.Tensor, /, *, keys: torch.Tensor) -> Evaluation: ...


class SampleTable:
    """Samples keyed by (uid, sample number), in an open-addressing table the adaptive
    kernels read (adaptive.h: consecutive samples of an individual share a block of
    slots). A slot holds the sample's fitness (float64), the individual's descriptor sums
    after it (``sums``, float64) and a code: the grid's cell of the mean those sums give,
    -1 when it is off the grid, ``DEAD`` when the sample is invalid. Grows by rehashing,
    keeping the load of every offset in a block under 1/2."""

    def __init__(self, descriptor_dim: int, capacity: int = 1024) -> None:
        self.d = int(descriptor_dim)
        self._allocate(max(8 * TABLE_BLOCK, 1 << (4 * max(capacity, 1) - 1).bit_length()))

    def _allocate(self, slots: int) -> None:
        self.key = torch.full((slots,), -1, dtype=torch.long)
        self.fitness = torch.empty(slots, dtype=torch.float64)
        self.sums = torch.empty(slots, self.d, dtype=torch.float64)
        self.code = torch.empty(slots, dtype=torch.int32)
        self.offset_load = torch.zeros(TABLE_BLOCK, dtype=torch.long)  # samples at each offset of a block

    @property
    def descriptor_dim(self) -> int:
        """``d``, what an answer's descriptors are checked against."""
        return self.d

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

    def fill(self, evaluator: KeyedEvaluatorLike, seed: int, grid: GridLike, num_cells: int, uid: torch.Tensor,
             sample: torch.Tensor, genotypes: torch.Tensor, pred: torch.Tensor, base: torch.Tensor) -> None:
        """``fill_requests`` with its request answered by ``evaluator`` (its output checked)."""
        drive(self.fill_requests(seed, grid, num_cells, uid, sample, genotypes, pred, base),
              evaluator_answer(evaluator, None, self))

    def fill_requests(self, seed: int, grid: GridLike, num_cells: int, uid: torch.Tensor, sample: torch.Tensor,
                      genotypes: torch.Tensor, pred: torch.Tensor, base: torch.Tensor) -> Requests[None]:
        """Have the keyed samples ``(uid, sample)`` (``(n,)`` each) of ``genotypes (n, G)``
        evaluated (one request) and store them.

        The sums before row i's sample are ``base[i]`` (``pred[i] == -1``) or the sums
        row ``pred[i]`` (an earlier row: the individual's previous sample) leads to; each
        row's sums after its sample are formed in that order, in float64, as the kernels
        add, and ``grid.index`` gives the cell of each mean ``sums / (sample + 1)``
        (ids in ``[0, num_cells)``, or -1)."""
        n = uid.shape[0]
        samples = yield Request(genotypes, key_of(seed, uid, sample))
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

    def add(self, uid: torch.Tensor, sample: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor,
            valid: torch.Tensor, sums: torch.Tensor, cells: torch.Tensor, num_cells: int) -> None:
        """Store rows ``(n,)``: keys new to the table, the samples' fitness and
        ``descriptors (n, d)`` (a row with a non-finite value is stored as invalid), the
        descriptor ``sums (n, d)`` after each and the cell ``cells (n,)`` of their mean
        (in ``[0, num_cells)`` or -1)."""
        fitness, descriptors = _floats(fitness, descriptors)
        _check_rows(uid.shape[0], self.d, sample, fitness, descriptors, valid)
        self._add(uid, sample, fitness, descriptors, valid, sums, cells, num_cells, None)

    def _add(self, uid: torch.Tensor, sample: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor,
             valid: torch.Tensor, sums: torch.Tensor, cells: torch.Tensor, num_cells: int,
             means: torch.Tensor | None) -> None:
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

    def _insert(self, uid: torch.Tensor, sample: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor | None,
                valid: torch.Tensor, sums: torch.Tensor, cells: torch.Tensor, num_cells: int) -> int:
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


def _floats(fitness: torch.Tensor, descriptors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Fitness and descriptors in one kernel dtype (float64 unless both are float32),
    contiguous."""
    if fitness.dtype != descriptors.dtype or fitness.dtype not in SUFFIX:
        fitness, descriptors = fitness.to(torch.float64), descriptors.to(torch.float64)
    return fitness.contiguous(), descriptors.contiguous()


def _check_rows(n: int, d: int, sample: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor,
                valid: torch.Tensor) -> None:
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


_scratch = threading.local()  # per thread: the kernels' large buffers, kept between calls


class Scratch:
    """This thread's kept buffers (the sample table, the kernels' large scratch tensors),
    held by one call for as long as it runs: taken out of the thread's keeping when it
    starts, handed back by ``give_back`` when it ends. A call suspended at a request (an
    ask/tell generation waiting for ``tell()``) so keeps its buffers while another call on
    the thread makes its own; a call that fails or is abandoned does not hand them back
    (they may not be as the kernels expect them)."""

    def __init__(self) -> None:
        kept = _scratch.__dict__
        self.tensors: dict[str, torch.Tensor] = kept.pop("tensors", {})
        self.table: SampleTable | None = kept.pop("table", None)

    def give_back(self) -> None:
        """Hand the buffers back to the thread, for its next call."""
        _scratch.tensors, _scratch.table = self.tensors, self.table

    def tensor(self, name: str, shape: tuple, dtype: torch.dtype, fill: float | None = None) -> torch.Tensor:
        """A scratch tensor kept between calls (fresh pages for megabytes each generation
        cost more than the kernel's work on them). ``fill``: its value when first made; the
        kernel leaves such a tensor as it found it (the request hash set empty, no cell
        flagged)."""
        tensor = self.tensors.get(name)
        if tensor is None or tuple(tensor.shape) != tuple(shape) or tensor.dtype != dtype or _stale(tensor):
            tensor = torch.empty(shape, dtype=dtype) if fill is None else torch.full(shape, fill, dtype=dtype)
            self.tensors[name] = tensor
        return tensor

    def sample_table(self, descriptor_dim: int, capacity: int) -> SampleTable:
        """An empty ``SampleTable`` for at least ``capacity`` samples: the kept one emptied
        when it is large enough (emptying costs less than fresh pages), else a new one."""
        table = self.table
        if table is None or table.d != descriptor_dim or table.key.numel() < 4 * capacity or _stale(table.key):
            table = SampleTable(descriptor_dim, capacity)
            self.table = table
        else:
            table.clear()
        return table


def _stale(tensor: torch.Tensor) -> bool:
    """A tensor made under ``torch.inference_mode`` cannot be written outside it: a loop
    run with ``inference_mode=False`` after one run with it needs fresh scratch."""
    return tensor.is_inference() and not torch.is_inference_mode_enabled()
