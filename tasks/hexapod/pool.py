"""A persistent pool of worker processes, each holding one hexapod simulator.

Both backends use it: DART simulates controllers one by one, so a pool is how it uses
several cores; the torch simulator's step is made of small kernels that one intra-op thread
runs best, so on a CPU two single-threaded processes on two halves of a batch beat one
process with two threads (measured: 1.9-2.2x against 1.0-1.3x).

Workers start with the ``forkserver`` method where available (``spawn`` otherwise), so they
never inherit a half-initialised torch or DART; each builds its simulator once, with one
torch thread. Parameters travel as numpy arrays.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os

import numpy as np
import torch

_WORKER_SIM = None


def _init_worker(factory, options: dict) -> None:
    # A failing initializer would make the pool respawn workers forever: keep the error
    # and raise it from the first task instead.
    global _WORKER_SIM
    torch.set_num_threads(1)
    try:
        _WORKER_SIM = factory(**options)
    except Exception as error:  # noqa: BLE001
        _WORKER_SIM = error


def _run_chunk(params: np.ndarray) -> np.ndarray:
    if isinstance(_WORKER_SIM, Exception):
        raise RuntimeError(f"hexapod simulator worker failed to start: {_WORKER_SIM!r}")
    return _WORKER_SIM.run(params)


class SimulatorPool:
    """``workers`` processes, each with ``factory(**options)`` (an object whose
    ``run((n, 36) array) -> (n, 7) array`` simulates a chunk).

    ``run(params)`` splits ``(N, 36)`` parameters into ``chunks_per_worker`` contiguous
    chunks per worker (fewer when ``N`` is small), of at most ``max_chunk`` rows, and
    returns the ``(N, 7)`` poses in order. ``workers=0`` simulates in this process.
    """

    def __init__(self, factory, workers: int | None = None, max_chunk: int | None = None,
                 chunks_per_worker: int = 1, dtype=np.float64, **options):
        self.workers = (os.cpu_count() or 1) if workers is None else int(workers)
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        self.factory, self.options = factory, options
        self.max_chunk, self.chunks_per_worker, self.dtype = max_chunk, int(chunks_per_worker), dtype
        self._pool = None
        self._local = None

    def _ensure(self) -> None:
        if self.workers == 0:
            if self._local is None:
                self._local = self.factory(**self.options)
        elif self._pool is None:
            method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
            self._pool = mp.get_context(method).Pool(self.workers, initializer=_init_worker,
                                                     initargs=(self.factory, self.options))

    def chunks(self, n: int) -> list[slice]:
        size = max(1, math.ceil(n / (max(self.workers, 1) * self.chunks_per_worker)))
        if self.max_chunk is not None:
            size = min(size, self.max_chunk)
        return [slice(i, min(i + size, n)) for i in range(0, n, size)]

    def run(self, params: np.ndarray) -> np.ndarray:
        params = np.ascontiguousarray(np.asarray(params, dtype=self.dtype).reshape(-1, 36))
        if not np.issubdtype(params.dtype, np.floating):
            params = params.astype(np.float32)
        if params.shape[0] == 0:
            return np.zeros((0, 7), dtype=params.dtype)
        self._ensure()
        if self.workers == 0:
            return self._local.run(params)
        parts = [params[s] for s in self.chunks(params.shape[0])]
        return np.concatenate(self._pool.map(_run_chunk, parts), axis=0)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None

    def __del__(self):
        try:
            if self._pool is not None:
                self._pool.terminate()
        except Exception:  # noqa: BLE001 (interpreter shutdown)
            pass
