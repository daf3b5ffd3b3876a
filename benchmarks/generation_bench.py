"""Where a generation's microseconds go, stage by stage, in real generations of the loop
(``python -m benchmarks.bench --suite generation --threads 1``; docs/performance.md).

Each stage of a warm loop (its container filled by 200k evaluations) is wrapped in a
``perf_counter`` timer: selection, mutation, the task (``phenotype`` + ``evaluate``), the
rest of the evaluator, the container's ``add``, the protocol's glue around them and what is
left of ``step()``, the loop's own bookkeeping. The figures are those of the window with
the least thread CPU time, so that another job on the machine disturbs them least; the
timers add a few tenths of a microsecond each (the unwrapped ``step()`` is printed beside
them). Separate generations then count each stage's torch ops (a ``TorchDispatchMode``:
every aten call, views included); the native kernel calls beside them are the seam's
(``NATIVE_CALLS``). pyribs, when installed, is
split the same way on the same noisy task: ``ask``, the evaluation in numpy, ``tell``.
Nothing here asserts a time.
"""

from __future__ import annotations

import collections
import time
from typing import Any, Callable

from torch.utils._python_dispatch import TorchDispatchMode

from dgtorch import kernels
from dgtorch.loop import MapElitesLoop
from dgtorch.variants import build_loop
from tasks.rastrigin import RastriginTask

STAGES = ("selection", "mutation", "task", "evaluator", "add", "protocol")
# Native kernel calls a generation makes on a CPU (dgtorch.kernels), by stage.
NATIVE_CALLS = {"map-elites": {"selection": 1, "add": 2}, "deep-grid": {"selection": 2, "add": 2}}


class _Stages:
    """Timers around a loop's parts; ``current`` names the innermost stage running."""

    def __init__(self) -> None:
        self.current = "loop"
        self.nanoseconds: collections.Counter = collections.Counter()

    def wrap(self, name: str, part: Callable) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            outer, self.current = self.current, name
            start = time.perf_counter_ns()
            try:
                return part(*args, **kwargs)
            finally:
                self.nanoseconds[name] += time.perf_counter_ns() - start
                self.current = outer
        return timed


def instrumented_loop(algo: str, batch: int) -> tuple[MapElitesLoop, _Stages]:
    """A warm loop of ``algo`` on noisy Rastrigin with every stage wrapped."""
    loop = build_loop(algo, RastriginTask(), seed=0, batch_size=batch)
    loop.run(200_000)
    stages = _Stages()
    evaluator = loop.evaluator
    task = evaluator.task
    task.phenotype = stages.wrap("task", task.phenotype)
    task.evaluate = stages.wrap("task", task.evaluate)
    loop.selector = stages.wrap("selection", loop.selector)
    loop.mutation = stages.wrap("mutation", loop.mutation)
    loop.evaluator = stages.wrap("evaluator", evaluator)
    loop.container.add = stages.wrap("add", loop.container.add)
    loop.protocol = stages.wrap("protocol", loop.protocol)
    return loop, stages


def best_window(loop: MapElitesLoop, stages: _Stages, windows: int, generations: int) -> dict[str, float]:
    """Microseconds per generation of each stage (exclusive of the stages inside it) in the
    window of least thread CPU time, and ``total``."""
    best: dict[str, float] = {}
    for _ in range(windows):
        stages.nanoseconds.clear()
        start = time.thread_time_ns()
        for _ in range(generations):
            loop.step()
        total = (time.thread_time_ns() - start) / generations / 1000
        if not best or total < best["total"]:
            us = {name: stages.nanoseconds[name] / generations / 1000 for name in STAGES}
            best = {"selection": us["selection"], "mutation": us["mutation"], "task": us["task"],
                    "evaluator": us["evaluator"] - us["task"], "add": us["add"],
                    "protocol": us["protocol"] - us["evaluator"] - us["add"],
                    "loop": total - us["selection"] - us["mutation"] - us["protocol"], "total": total}
    return best


class _OpCount(TorchDispatchMode):
    def __init__(self, stages: _Stages) -> None:
        super().__init__()
        self.stages, self.ops = stages, collections.Counter()

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        self.ops[self.stages.current] += 1
        return func(*args, **(kwargs or {}))


def stage_ops(loop: MapElitesLoop, stages: _Stages, generations: int = 50) -> dict[str, float]:
    """Torch ops per generation of each stage."""
    with _OpCount(stages) as mode:
        for _ in range(generations):
            loop.step()
    return {name: n / generations for name, n in mode.ops.items()}


def unwrapped_step_us(algo: str, batch: int, windows: int, generations: int) -> float:
    """``step()`` of a warm loop without timers, best window of thread CPU time."""
    loop = build_loop(algo, RastriginTask(), seed=0, batch_size=batch)
    loop.run(200_000)
    best = float("inf")
    for _ in range(windows):
        start = time.thread_time_ns()
        for _ in range(generations):
            loop.step()
        best = min(best, (time.thread_time_ns() - start) / generations / 1000)
    return best


LABELS = {"selection": "selection", "mutation": "mutation", "task": "evaluation: the task",
          "evaluator": "evaluation: the evaluator", "add": "insertion: container add",
          "protocol": "insertion: protocol glue", "loop": "loop bookkeeping"}


def report(batch: int = 100, windows: int = 25, generations: int = 300) -> None:
    """Print the stage table of map-elites and deep-grid at ``batch``, then pyribs'."""
    for algo in ("map-elites", "deep-grid"):
        bare = unwrapped_step_us(algo, batch, windows, generations)
        loop, stages = instrumented_loop(algo, batch)
        us = best_window(loop, stages, windows, generations)
        ops = stage_ops(loop, stages)
        calls = NATIVE_CALLS[algo] if kernels.native_available() else {}
        print(f"  {algo}, batch {batch}: {us['total']:.1f} us a generation timed by stage "
              f"({bare:.1f} us unwrapped)")
        for name, label in LABELS.items():
            count = ops.get(name, 0.0)
            print(f"    {label:<28} {us[name]:6.1f} us  {count:5.1f} torch ops  {calls.get(name, 0.0):3.0f} native")
        print(f"    {'total':<28} {us['total']:6.1f} us  {sum(ops.values()):5.1f} torch ops  "
              f"{sum(calls.values()):3.0f} native")
    ribs = pyribs_stages(batch, windows, generations)
    if ribs is not None:
        print(f"  pyribs, batch {batch}: ask {ribs[0]:.1f} us, evaluation in numpy {ribs[1]:.1f} us, "
              f"tell {ribs[2]:.1f} us: {sum(ribs):.1f} us a generation")


def pyribs_stages(batch: int, windows: int, generations: int) -> tuple[float, float, float] | None:
    """pyribs' ``ask``, numpy evaluation and ``tell`` in us per generation (best window), as
    ``benchmarks.bench.pyribs_rate`` runs them; None without pyribs."""
    try:
        import numpy as np
        from ribs.archives import GridArchive
        from ribs.emitters import GaussianEmitter
        from ribs.schedulers import Scheduler
    except ImportError:
        return None
    rng = np.random.default_rng(0)
    archive = GridArchive(solution_dim=6, dims=[100, 100], ranges=[(0, 1), (0, 1)], seed=0)
    scheduler = Scheduler(archive, [GaussianEmitter(archive, sigma=0.05, x0=np.full(6, 0.5), batch_size=batch,
                                                    seed=0, bounds=[(0, 1)] * 6)])

    def evaluate(x: Any) -> tuple[Any, Any]:
        p = -5.12 + 10.24 * x
        z = p - 2.048
        f = -60 - (z * z - 10 * np.cos(2 * np.pi * z)).sum(axis=1)
        f = (f + 450) / 450 + rng.normal(0, 0.05, len(f))
        return f, np.clip(np.clip(p[:, :2] / 5.12 + 0.5, 0, 1) + rng.normal(0, 0.01, (len(f), 2)), 0, 1)

    for _ in range(200_000 // batch):  # as full as the dgtorch loops
        scheduler.tell(*evaluate(scheduler.ask()))
    best: tuple[float, float, float] | None = None
    for _ in range(windows):
        ask = told = evaluated = 0
        for _ in range(generations):
            t0 = time.perf_counter_ns()
            x = scheduler.ask()
            t1 = time.perf_counter_ns()
            answer = evaluate(x)
            t2 = time.perf_counter_ns()
            scheduler.tell(*answer)
            ask, evaluated, told = ask + t1 - t0, evaluated + t2 - t1, told + time.perf_counter_ns() - t2
        window = (ask / generations / 1000, evaluated / generations / 1000, told / generations / 1000)
        if best is None or sum(window) < sum(best):
            best = window
    return best
