"""Evaluation on Ray against evaluation in this process, measured in one run.

    python -m benchmarks.bench --suite ray      # from the repository root; needs the ray extra

- the native hexapod (C, one thread per actor): evaluations/s in this process with 1 and 2
  threads, and through ``RayTask`` with 1 and 2 actors, at batch 100 and 1000;
- the DART hexapod: evaluations/s in this process, with the project's process pool of 2
  workers (``tasks/hexapod/pool.py``), and through ``RayTask`` with 1 and 2 actors;
- the cost of one ``evaluate`` call on noisy Rastrigin (whose evaluation is almost free, so
  the time is Ray's round trip) at batch 100 and 4096, in this process and with 1 and 2
  actors.

Each figure is the median of several timed calls after one warm-up call. The local Ray
instance has as many CPUs as the machine; actors are built (and their tasks warmed up)
before the timing.
"""

from __future__ import annotations

import functools
import importlib.util
import statistics
import time

import torch

from dgtorch.logging import format_count


def timed(evaluate, x, repeats: int) -> float:
    """Median seconds of ``evaluate(x)`` over ``repeats`` calls, after one warm-up call."""
    evaluate(x)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        evaluate(x)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _rates(label: str, evaluate, inputs: dict[int, torch.Tensor], repeats: dict[int, int]) -> None:
    cells = [f"batch {b}: {format_count(b / timed(evaluate, x, repeats[b])):>7}/s" for b, x in inputs.items()]
    print(f"  {label:<40} " + "   ".join(cells), flush=True)


def native_hexapod(RayTask) -> None:
    from tasks import make_task

    print("native hexapod, evaluations/s")
    factory = functools.partial(make_task, "hexapod", backend="native", workers=1)
    probe = factory()
    g = torch.Generator().manual_seed(0)
    inputs = {b: probe.phenotype(torch.rand(b, 36, generator=g)) for b in (100, 1000)}
    repeats = {100: 7, 1000: 3}
    _rates("in this process, 1 thread", probe.evaluate, inputs, repeats)
    _rates("in this process, 2 threads", make_task("hexapod", backend="native", workers=2).evaluate, inputs, repeats)
    for actors in (1, 2):
        with RayTask(factory, actors) as task:
            _rates(f"Ray, {actors} actor(s)", task.evaluate, inputs, repeats)


def dart_hexapod(RayTask) -> None:
    from tasks import make_task

    if importlib.util.find_spec("dartpy") is None:
        print("DART hexapod: dartpy not installed, skipped")
        return
    print("DART hexapod, evaluations/s")
    factory = functools.partial(make_task, "hexapod", backend="dart", workers=0)
    probe = factory()
    inputs = {32: probe.phenotype(torch.rand(32, 36, generator=torch.Generator().manual_seed(0)))}
    repeats = {32: 3}
    _rates("in this process", probe.evaluate, inputs, repeats)
    pool = make_task("hexapod", backend="dart", workers=2)
    try:
        _rates("process pool, 2 workers (pool.py)", pool.evaluate, inputs, repeats)
    finally:
        pool.close()
    for actors in (1, 2):
        with RayTask(factory, actors) as task:
            _rates(f"Ray, {actors} actor(s)", task.evaluate, inputs, repeats)


def round_trip(RayTask) -> None:
    from tasks.rastrigin import RastriginTask

    print("noisy Rastrigin, milliseconds per evaluate call (the evaluation itself is almost free)")
    task = RastriginTask()
    g = torch.Generator().manual_seed(0)
    inputs = {b: task.phenotype(torch.rand(b, 6, generator=g)) for b in (100, 4096)}

    def row(label, evaluate):
        cells = [f"batch {b}: {1e3 * timed(evaluate, x, 50):7.3f} ms" for b, x in inputs.items()]
        print(f"  {label:<40} " + "   ".join(cells), flush=True)

    row("in this process", task.evaluate)
    for actors in (1, 2):
        with RayTask(RastriginTask, actors) as remote:
            row(f"Ray, {actors} actor(s)", remote.evaluate)


def main() -> None:
    try:
        from dgtorch.distributed import RayTask, connect, disconnect, import_ray
        import_ray()
    except ImportError as error:
        print(f"ray: benchmark unavailable ({error})")
        return
    ray_version = import_ray().__version__
    torch.set_num_threads(1)
    print(f"ray {ray_version}: local instance, one torch thread per process")
    connect()
    try:
        native_hexapod(RayTask)
        dart_hexapod(RayTask)
        round_trip(RayTask)
    finally:
        disconnect()


if __name__ == "__main__":
    main()
