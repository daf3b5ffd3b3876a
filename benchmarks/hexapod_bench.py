"""Evaluations per second of the hexapod backends, measured in one run.

    python -m benchmarks.hexapod_bench [--batch-sizes 100 1024] [--dart-n 64] [--workers 2]   # torch, native, DART
    python -m benchmarks.hexapod_bench --backend torch --compile both --batch-sizes 100 1024 4096
    python -m benchmarks.hexapod_bench --backend torch --compile yes --batch-sizes 2048 --threads 1 --torch-workers 2
    python -m benchmarks.hexapod_bench --backend torch native --compile both --batch-sizes 100 1024 4096
    python -m benchmarks.hexapod_bench --models coulomb dart-6 dart-15 --batch-sizes 100 1024   # contact models
    python -m benchmarks.hexapod_bench --models coulomb dart-20-sor --backend native --native-threads 2
    python -m benchmarks.hexapod_bench --models coulomb dart-20-sor --backend torch --compile yes   # compiled torch

Each figure is a full evaluation (controller signals, 150 steps of 0.02 s, final pose) of
uniform random controllers. The torch backend is timed per batch size (after a small
warm-up call), eager and/or compiled (``--compile``; the first compiled call, which
compiles or loads inductor's cache, is timed and reported on its own); DART on
``--dart-n`` controllers spread over a process pool of ``--workers`` (started before the
timing). The native backend (``NativeHexapodSimulator``, C on ``--native-threads`` threads,
default all cores) is timed per batch size after a warm-up call (which builds the library
the first time), calls repeated for at least 1 s, and printed with its ratio to the torch
figures of the same batch size measured in the same run.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

BATCH_SIZES = (100, 1024)  # the paper's batch, and a large one
BACKENDS = ("torch", "native", "dart")


def benchmark(batch_sizes=BATCH_SIZES, backend=BACKENDS, dart_n: int = 64,
              workers: int = 2, device: str = "cpu", threads: int | None = None,
              seed: int = 0, verbose: bool = True, compile: str = "no", torch_workers: int = 0,
              native_threads: int | None = None) -> list[dict]:
    """Returns one row per measurement: ``{"backend", "batch", "evals_per_s", "seconds", ...}``.
    ``compile``: ``"no"`` (eager), ``"yes"`` (compiled) or ``"both"`` (eager then compiled,
    per batch size). ``torch_workers > 0``: also the torch backend in that many
    single-threaded processes (``TorchPool``), with its ratio to the in-process figure.
    ``native_threads``: threads of the native backend (default: all cores)."""
    backends = (backend,) if isinstance(backend, str) else tuple(backend)
    if threads is not None:
        torch.set_num_threads(threads)
    rng = np.random.default_rng(seed)
    rows = []
    if "torch" in backends:
        from tasks.hexapod.torch_sim import TorchHexapodSimulator
        modes = {"no": (False,), "yes": (True,), "both": (False, True)}[compile]
        sims, pools = {}, {}
        for batch in batch_sizes:
            params = torch.tensor(rng.random((batch, 36)), dtype=torch.float32, device=device)
            for compiled in modes:
                if compiled not in sims:   # one compiled simulator serves every batch size
                    sims[compiled] = TorchHexapodSimulator(compile=compiled, chunk=None if compiled else 1 << 30)
                    start = time.perf_counter()
                    sims[compiled].run(params[:2])
                    first = time.perf_counter() - start
                    if compiled:
                        rows.append({"backend": "torch", "compile": True, "first_call_s": first})
                        if verbose:
                            print(f"torch  compiled: first call (compile or cache load) {first:.1f} s", flush=True)
                sim = sims[compiled]
                if device.startswith("cuda"):
                    torch.cuda.synchronize()
                start = time.perf_counter()
                sim.run(params)
                if device.startswith("cuda"):
                    torch.cuda.synchronize()
                seconds = time.perf_counter() - start
                rows.append({"backend": "torch", "compile": compiled, "device": device, "batch": batch,
                             "threads": torch.get_num_threads(), "seconds": seconds, "evals_per_s": batch / seconds})
                if verbose:
                    print(f"torch  {'compiled' if compiled else 'eager   '} device={device} "
                          f"threads={torch.get_num_threads()} batch={batch:6d}: "
                          f"{batch / seconds:8.1f} evals/s ({seconds:.1f} s)", flush=True)
                if torch_workers > 0 and device == "cpu":
                    rows.append(_pool_row(pools, torch_workers, compiled, params.numpy(), batch / seconds, verbose))
        for pool in pools.values():
            pool.close()
    if "native" in backends:
        rows += _native_rows(batch_sizes, native_threads, seed, rows, verbose)
    if "dart" in backends:
        from tasks.hexapod.dart_sim import DartPool
        pool = DartPool(workers=workers)
        params = rng.random((dart_n, 36))
        pool.run(params[:max(1, workers)])
        start = time.perf_counter()
        pool.run(params)
        seconds = time.perf_counter() - start
        pool.close()
        rows.append({"backend": "dart", "workers": workers, "batch": dart_n, "seconds": seconds,
                     "evals_per_s": dart_n / seconds})
        if verbose:
            print(f"dart   workers={workers} n={dart_n}: {dart_n / seconds:8.1f} evals/s ({seconds:.1f} s)", flush=True)
    return rows


MODELS = {  # contact-model settings timed against each other by --models (the first named is the baseline)
    "coulomb": {"contact": "coulomb"},
    "dart-6": {"contact": "coulomb", "friction": 1.0, "friction_rule": "dart"},   # coulomb's 6 sweeps
    "dart-15": {"contact": "coulomb", "friction": 1.0, "friction_rule": "dart", "iterations": 15},
    "dart-20-sor": {"contact": "coulomb", "friction": 1.0, "friction_rule": "dart", "iterations": 20,
                    "relaxation": 1.3},
    "dart-25-sor": {"contact": "dart"},
    "dart-50": {"contact": "coulomb", "friction": 1.0, "friction_rule": "dart", "iterations": 50},
    "dart-100-sor": {"contact": "dart-converged"},
    "dart-pivoting": {"contact": "dart-pivoting"},
    # where dart-pivoting's time goes: without its exact solve, and with fewer sweeps before it
    "dart-pivoting-sweeps-only": {"contact": "dart-pivoting", "pivots": 0},
    "dart-pivoting-4": {"contact": "dart-pivoting", "iterations": 4},
    "dart-pivoting-2": {"contact": "dart-pivoting", "iterations": 2},
}


def model_rows(models, batch_sizes, seed: int = 0, rounds: int = 3, verbose: bool = True,
               native_threads: int = 1, backends=("native", "torch"), compile: bool = False) -> list[dict]:
    """Evaluations/s of the native backend (``native_threads`` threads) and the torch backend
    (eager, or compiled if ``compile``), those of ``backends``, for each of ``models`` (names
    of ``MODELS``) on the same controllers, in interleaved rounds (best of ``rounds``), with
    the ratio to the first model's figure of the same backend and batch."""
    from tasks.hexapod.native_sim import NativeHexapodSimulator
    from tasks.hexapod.torch_sim import TorchHexapodSimulator

    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise ValueError(f"unknown models {unknown}; choose from {list(MODELS)}")
    rng = np.random.default_rng(seed)
    sims = {(m, "native"): NativeHexapodSimulator(threads=native_threads, **MODELS[m])
            for m in models if "native" in backends}
    sims.update({(m, "torch"): TorchHexapodSimulator(chunk=None if compile else 1 << 30, compile=compile, **MODELS[m])
                 for m in models if "torch" in backends})
    rows = []
    for batch in batch_sizes:
        params = torch.tensor(rng.random((batch, 36)), dtype=torch.float32)
        best = {key: math.inf for key in sims}
        for key, sim in sims.items():
            sim.run(params[:2])  # warm-up: library, threads, caches
        for _ in range(rounds):
            for key, sim in sims.items():
                start = time.perf_counter()
                sim.run(params)
                best[key] = min(best[key], time.perf_counter() - start)
        for (model, backend), seconds in best.items():
            base = best[(models[0], backend)]
            row = {"backend": backend, "model": model, "batch": batch, "evals_per_s": batch / seconds,
                   "ratio_to_first": base / seconds}
            rows.append(row)
            if verbose:
                print(f"{backend:6s} {model:8s} batch={batch:5d}: {batch / seconds:8.1f} evals/s, "
                      f"{base / seconds:.2f}x {models[0]}", flush=True)
    for (_, backend), sim in sims.items():
        if backend == "native":
            sim.close()
    return rows


def _pool_row(pools: dict, workers: int, compiled: bool, params: np.ndarray, in_process: float,
              verbose: bool) -> dict:
    from tasks.hexapod.torch_sim import TorchPool

    if compiled not in pools:   # start the workers (and compile in each) before timing
        pools[compiled] = TorchPool(workers, compile=compiled, chunk=None if compiled else 1 << 30)
        start = time.perf_counter()
        pools[compiled].run(params[:2 * workers])
        if verbose:
            print(f"torch  pool of {workers}: start-up {time.perf_counter() - start:.1f} s", flush=True)
    seconds = math.inf
    for _ in range(2):  # best of two: a worker's first batch of a new size costs more
        start = time.perf_counter()
        pools[compiled].run(params)
        seconds = min(seconds, time.perf_counter() - start)
    rate = params.shape[0] / seconds
    if verbose:
        print(f"torch  {'compiled' if compiled else 'eager   '} {workers} worker processes x 1 thread "
              f"batch={params.shape[0]:6d}: {rate:8.1f} evals/s ({seconds:.1f} s), "
              f"{rate / in_process:.2f}x in-process", flush=True)
    return {"backend": "torch", "compile": compiled, "workers": workers, "batch": params.shape[0],
            "seconds": seconds, "evals_per_s": rate, "ratio_in_process": rate / in_process}


def _native_rows(batch_sizes, threads: int | None, seed: int, torch_rows: list[dict], verbose: bool) -> list[dict]:
    from tasks.hexapod.native_sim import NativeHexapodSimulator

    rng = np.random.default_rng(seed)   # the torch section's controllers (same seed, same order)
    sim = NativeHexapodSimulator(threads=threads)
    sim.run(torch.rand(2, 36))          # builds (or loads) the library, starts the threads
    rows = []
    for batch in batch_sizes:
        params = torch.tensor(rng.random((batch, 36)), dtype=torch.float32)
        calls, start = 0, time.perf_counter()
        while calls == 0 or time.perf_counter() - start < 1.0:
            sim.run(params)
            calls += 1
        seconds = (time.perf_counter() - start) / calls
        row = {"backend": "native", "threads": sim.threads, "batch": batch, "seconds": seconds,
               "evals_per_s": batch / seconds}
        ratios = []
        for other in torch_rows:
            if other.get("backend") == "torch" and other.get("batch") == batch and "workers" not in other:
                name = "compiled" if other["compile"] else "eager"
                row[f"ratio_torch_{name}"] = row["evals_per_s"] / other["evals_per_s"]
                ratios.append(f"{row[f'ratio_torch_{name}']:.1f}x torch {name}")
        rows.append(row)
        if verbose:
            print(f"native threads={sim.threads} batch={batch:6d}: {batch / seconds:8.1f} evals/s "
                  f"({seconds:.3f} s per call, {calls} calls){', ' if ratios else ''}{', '.join(ratios)}",
                  flush=True)
    sim.close()
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=list(BATCH_SIZES))
    parser.add_argument("--backend", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    parser.add_argument("--dart-n", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--compile", choices=["no", "yes", "both"], default="no",
                        help="torch backend eager, compiled (TorchHexapodSimulator(compile=True)) or both")
    parser.add_argument("--torch-workers", type=int, default=0,
                        help="also time the torch backend in this many single-threaded processes (TorchPool)")
    parser.add_argument("--native-threads", type=int, default=None,
                        help="threads of the native backend (default: all CPU cores)")
    parser.add_argument("--models", nargs="+", default=None, choices=list(MODELS),
                        help="time these contact-model settings against each other instead (native on "
                             "--native-threads, default 1, and eager torch, as --backend says; the first is the "
                             "baseline)")
    args = parser.parse_args(argv)
    if args.models:
        if args.compile == "both":
            parser.error("--models times one torch form: --compile no or yes, not both")
        model_rows(args.models, args.batch_sizes, seed=0, native_threads=args.native_threads or 1,
                   backends=[b for b in args.backend if b != "dart"], compile=args.compile == "yes")
        return
    benchmark(args.batch_sizes, args.backend, args.dart_n, args.workers, args.device, args.threads,
              compile=args.compile, torch_workers=args.torch_workers, native_threads=args.native_threads)


if __name__ == "__main__":
    main()
