"""Benchmarks: evaluations per second, with ratios against baselines measured in the same run.

    python -m benchmarks.bench                       # core suite (run from the repository root)
    python -m benchmarks.bench --suite all --threads 1
    python -m benchmarks.bench --suite paper --full  # time a whole paper-configuration replication

Suites: ``generation`` (where a batch-100 generation's microseconds go, stage by stage,
``benchmarks/generation_bench.py``), ``kernels`` (each native form's gain in the whole loop), ``ask-tell`` (ask/tell
against ``step()``), ``core`` (deep-grid and map-elites on noisy 6-D Rastrigin at batch 100 and 4096,
against a bare vectorised torch MAP-Elites loop and, when installed, pyribs), ``replications``
(R runs in one batched program against R lone runs), ``metrics`` (one corrected-metrics
point), ``paper`` (projected cost of the paper's Rastrigin protocol), ``variants`` (every
variant at batch 100 and 4096), ``arm`` and ``hexapod`` (the robot tasks' own benchmarks),
``ray`` (evaluation through Ray actors against this process, ``benchmarks/ray_bench.py``).

Each figure is the best of ``--repeats`` timed windows after a warm-up; the machine's other
load makes single timings noisy, ratios within one run are what to compare.

This is harness code (it needs the tasks), so it lives beside them rather than in the
library; it reaches the native forms only through the seam's switches (``dgtorch.kernels``:
``native_available()``, ``native_switched(False)`` to time the torch rules, ``without(NAME)``
to time the loop without one form).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time

import torch

from dgtorch import kernels
from dgtorch.experiment import Experiment, make_config
from dgtorch.logging import format_count
from dgtorch.metrics import all_metrics
from dgtorch.variants import VARIANTS, build_loop
from tasks.rastrigin import RastriginTask


def _rastrigin() -> RastriginTask:
    return RastriginTask()


def native_kernels_used(device: str) -> bool:
    """True when the loops timed on ``device`` take the native CPU kernels."""
    return device == "cpu" and kernels.native_available()


def best_rate(step, evals_per_step: int | None, seconds: float, repeats: int, spent=None, sync=None) -> float:
    """Evaluations per second of ``step()``: best of ``repeats`` windows of ~``seconds``.

    ``evals_per_step`` for steps of fixed cost; else ``spent()`` returns the evaluations
    spent so far (variants whose generations differ in cost). ``sync()`` waits for queued
    device work before a window's clock is read (``torch.cuda.synchronize``)."""
    spent = spent or (lambda: 0)
    sync = sync or (lambda: None)
    step()
    start = time.perf_counter()
    calls = 0
    while time.perf_counter() - start < 0.2 * seconds or calls < 3:  # warm-up, and size a window
        step()
        calls += 1
    per_call = (time.perf_counter() - start) / calls
    n = max(3, int(seconds / per_call))
    best = 0.0
    for _ in range(repeats):
        before = spent()
        start = time.perf_counter()
        for _ in range(n):
            step()
        sync()
        elapsed = time.perf_counter() - start
        done = n * evals_per_step if evals_per_step is not None else spent() - before
        best = max(best, done / elapsed)
    return best


def loop_rate(algo: str, batch: int, replications=None, seconds=1.0, repeats=3, device="cpu",
              warm_evals: int = 200_000, task=None) -> float:
    """Evaluations per second of variant ``algo``'s loop (on noisy Rastrigin unless ``task``
    is given) after ``warm_evals`` evaluations per replication have filled its container."""
    task = task or _rastrigin()
    loop = build_loop(algo, task, replications=replications, device=device, seed=0, batch_size=batch)
    loop.initialise()
    while int(loop.evaluations.min()) < warm_evals:  # a realistically filled container
        loop.step()
    return best_rate(loop.step, None, seconds, repeats, spent=lambda: int(loop.evaluations.sum()),
                     sync=device_sync(device))


def device_sync(device):
    """The function that waits for ``device``'s queued work (None for a CPU)."""
    device = torch.device(device)
    return torch.cuda.synchronize if device.type == "cuda" else None


class BareMapElites:
    """The baseline: MAP-Elites on noisy Rastrigin as a bare vectorised torch loop, no
    library around it (uniform parents, polynomial mutation, scatter-max insertion), under
    ``torch.inference_mode`` as dgtorch's loop."""

    def __init__(self, batch: int, device="cpu", seed=0):
        self.task = _rastrigin()
        self.g = torch.Generator(device=device).manual_seed(seed)
        self.batch, self.device = batch, device
        c = self.task.grid.num_cells
        self.genotypes = torch.zeros(c, 6, device=device)
        self.fitness = torch.full((c,), -math.inf, device=device)
        self._insert(torch.rand(200, 6, generator=self.g, device=device))

    def _insert(self, x):
        phen = self.task.phenotype(x)
        ev = self.task.evaluate(phen)
        f = (ev.fitness + 450) / 450 + 0.05 * torch.randn(x.shape[0], generator=self.g, device=self.device)
        bd = (ev.descriptors + 0.01 * torch.randn(x.shape[0], 2, generator=self.g, device=self.device)).clamp(0, 1)
        cells = self.task.grid.index(bd)
        best = torch.full_like(self.fitness, -math.inf).scatter_reduce_(0, cells, f, "amax")
        win = (f == best[cells]) & (f > self.fitness[cells])
        self.fitness[cells[win]] = f[win]
        self.genotypes[cells[win]] = x[win]

    @torch.inference_mode()
    def step(self):
        filled = torch.nonzero(self.fitness > -math.inf).squeeze(1)
        pick = filled[torch.randint(0, filled.shape[0], (self.batch,), generator=self.g, device=self.device)]
        parents = self.genotypes[pick]
        mask = torch.rand(parents.shape, generator=self.g, device=self.device) < 0.1
        u = torch.rand(parents.shape, generator=self.g, device=self.device)
        delta = torch.where(u < 0.5, (2 * u) ** (1 / 11) - 1, 1 - (2 * (1 - u)) ** (1 / 11))
        self._insert(torch.where(mask, (parents + delta).clamp(0, 1), parents))


def pyribs_rate(batch: int, seconds: float, repeats: int) -> float | None:
    """pyribs (GridArchive + GaussianEmitter + Scheduler) on the same noisy Rastrigin, if
    installed (``pip install ribs``); None otherwise."""
    try:
        import numpy as np
        from ribs.archives import GridArchive
        from ribs.emitters import GaussianEmitter
        from ribs.schedulers import Scheduler
    except ImportError:
        return None
    rng = np.random.default_rng(0)
    archive = GridArchive(solution_dim=6, dims=[100, 100], ranges=[(0, 1), (0, 1)], seed=0)
    emitter = GaussianEmitter(archive, sigma=0.05, x0=np.full(6, 0.5), batch_size=batch, seed=0,
                              bounds=[(0, 1)] * 6)
    scheduler = Scheduler(archive, [emitter])

    def step():
        x = scheduler.ask()
        p = -5.12 + 10.24 * x
        z = p - 2.048
        f = -60 - (z * z - 10 * np.cos(2 * np.pi * z)).sum(axis=1)
        f = (f + 450) / 450 + rng.normal(0, 0.05, len(f))
        bd = np.clip(np.clip(p[:, :2] / 5.12 + 0.5, 0, 1) + rng.normal(0, 0.01, (len(f), 2)), 0, 1)
        scheduler.tell(f, bd)

    return best_rate(step, batch, seconds, repeats)


def _row(label: str, rate: float, baseline: float | None, extra: str = "") -> str:
    ratio = f"{rate / baseline:6.2f}x" if baseline else "      -"
    return f"  {label:<38} {format_count(rate):>9} evals/s   {ratio}  {extra}"


def suite_core(args) -> None:
    native_used = native_kernels_used(args.device)
    print("core: noisy 6-D Rastrigin, 100x100 grid (ratio: against the bare torch loop, same batch)")
    print(f"  native CPU kernels: {'on (each row also times the torch path)' if native_used else 'off'}")
    for batch in (100, 4096):
        bare = BareMapElites(batch, args.device)
        base = best_rate(bare.step, batch, args.seconds, args.repeats, sync=device_sync(args.device))
        print(_row(f"bare torch MAP-Elites, batch {batch}", base, base))
        ribs = pyribs_rate(batch, args.seconds, args.repeats) if args.device == "cpu" else None
        if ribs is not None:
            print(_row(f"pyribs GridArchive, batch {batch}", ribs, base))
        for algo in ("map-elites", "deep-grid"):
            rate = loop_rate(algo, batch, seconds=args.seconds, repeats=args.repeats, device=args.device)
            extra = ""
            if native_used:
                with kernels.native_switched(False):
                    torch_path = loop_rate(algo, batch, seconds=args.seconds, repeats=args.repeats,
                                           device=args.device)
                extra = f"torch path {format_count(torch_path)}: native kernels {rate / torch_path:.2f}x"
            print(_row(f"dgtorch {algo}, batch {batch}", rate, base, extra))
        if ribs is None and batch == 100 and args.device == "cpu":
            print("  (pyribs not installed: `pip install ribs` adds it to this table)")


def suite_replications(args) -> None:
    print("replications: deep-grid, batch 100 per replication (ratio: against R lone runs in sequence)")
    lone = loop_rate("deep-grid", 100, seconds=args.seconds, repeats=args.repeats, device=args.device)
    print(_row("R = 1", lone, lone))
    for r in (10, 50):
        rate = loop_rate("deep-grid", 100, replications=r, seconds=args.seconds, repeats=args.repeats,
                         device=args.device, warm_evals=50_000)
        print(_row(f"R = {r} in one batched program", rate, lone))


def metric_seconds(algo: str, replications, device, n_repeat=50, warm_evals=400_000) -> float:
    """Seconds of one corrected-metrics point of ``algo`` on noisy Rastrigin, batch 4096."""
    loop = build_loop(algo, _rastrigin(), replications=replications, device=device, seed=0, batch_size=4096)
    loop.run(budget=warm_evals)
    start = time.perf_counter()
    all_metrics(loop.container, loop.selector, loop.evaluator, n_repeat, loop.metrics_generator)
    return time.perf_counter() - start


def suite_metrics(args) -> None:
    print("metrics: one corrected-metrics point (N_repeat = 50 re-evaluations per filled cell)")
    for algo in ("deep-grid", "map-elites"):
        seconds = metric_seconds(algo, None, args.device)
        print(f"  {algo:<38} {seconds * 1e3:9.1f} ms per metric point")


def suite_paper(args) -> None:
    print("paper protocol, Rastrigin: 2e7 evaluations at batch 100, metrics every 4000 generations (50 points)")
    generations, points = 200_000, 50
    for replications in (None, 50):
        r = replications or 1
        rate = loop_rate("deep-grid", 100, replications=replications, seconds=args.seconds,
                         repeats=args.repeats, device=args.device, warm_evals=50_000 if r > 1 else 200_000)
        search = generations * 100 * r / rate
        metric = metric_seconds("deep-grid", replications, args.device, warm_evals=50_000 if r > 1 else 400_000)
        total = search + points * metric
        label = "1 replication" if r == 1 else f"{r} replications batched"
        print(f"  {label:<24} projected {total / 60:6.1f} min (search {search / 60:.1f} min + "
              f"{points} metric points x {metric:.2f} s)")
    if args.full:
        config = make_config(evals=20_000_000, metrics_every=400_000, checkpoint_every=5_000_000,
                             device=args.device)
        with tempfile.TemporaryDirectory() as folder:
            start = time.perf_counter()
            summary = Experiment(config, _rastrigin(), folder).run(progress=False)
            wall = time.perf_counter() - start
        print(f"  measured: one full replication took {wall / 60:.1f} min "
              f"(search {summary['search_seconds'] / 60:.1f} min, metrics {summary['metric_seconds'] / 60:.1f} min)")


def suite_variants(args) -> None:
    print("variants on noisy Rastrigin (ratio: against deep-grid at the same batch)")
    on = native_kernels_used(args.device)
    print(f"  native CPU kernels: {'on' if on else 'off'}")
    names = [*VARIANTS, "naive-50", "deep-grid-sampling", "me-ls"]  # VARIANTS holds archive-sampling and pas
    sampled = {"naive-50": 50, "deep-grid-sampling": 8, "me-ls": 32}  # evaluations per offspring
    for batch in (100, 4096):
        reference = None
        for algo in ["deep-grid"] + [n for n in names if n != "deep-grid"]:
            # the same number of generations fills every container alike
            rate = loop_rate(algo, batch, seconds=args.seconds, repeats=args.repeats, device=args.device,
                             warm_evals=200_000 * sampled.get(algo, 1) if algo != "naive-50" else 2_000_000)
            reference = reference or rate
            print(_row(f"{algo}, batch {batch}", rate, reference))


def suite_arm(args) -> None:
    """Forward kinematics (benchmarks/arm_bench.py), then the whole deep-grid loop on the arm and
    the projected cost of a paper-configuration replication."""
    from benchmarks import arm_bench
    from tasks.arm import ArmTask

    arm_bench.main(["--threads", str(torch.get_num_threads())])
    print("arm: deep-grid loop, batch 100 (ratio: against the eager chain)")
    eager = None
    for label, task in (("eager pytorch-kinematics", ArmTask()),
                        ("compiled (compile_fk=True)", ArmTask(compile_fk=True))):
        rate = loop_rate("deep-grid", 100, seconds=args.seconds, repeats=args.repeats, device=args.device,
                         task=task, warm_evals=100_000)
        eager = eager or rate
        metric = _metric_seconds_on(task, args.device)
        total = 2e7 / rate + 50 * metric
        print(_row(f"deep-grid on the arm, {label}", rate, eager,
                   f"paper replication: {total / 60:.1f} min (50 metric points x {metric:.1f} s)"))


def _metric_seconds_on(task, device, warm_evals=200_000) -> float:
    loop = build_loop("deep-grid", task, device=device, seed=0, batch_size=4096)
    loop.run(budget=warm_evals)
    start = time.perf_counter()
    all_metrics(loop.container, loop.selector, loop.evaluator, 50, loop.metrics_generator)
    return time.perf_counter() - start


def suite_hexapod(args) -> None:
    try:
        from benchmarks import hexapod_bench
    except ImportError as error:
        print(f"hexapod: benchmark unavailable ({error})")
        return
    hexapod_bench.main([])



def _window_rate(loop, seconds: float, generation=None) -> float:
    """Evaluations per second of ``generation()`` (default ``loop.step``, one generation of
    ``loop``) over one window of ~``seconds`` (after one generation that is not timed)."""
    generation = generation or loop.step
    generation()
    before, start = int(loop.evaluations.sum()), time.perf_counter()
    while time.perf_counter() - start < seconds:
        generation()
    return (int(loop.evaluations.sum()) - before) / (time.perf_counter() - start)


def kernel_gains(algo: str, batch: int, seconds: float, repeats: int, task=None,
                 warm_evals: int = 200_000) -> dict[str, float]:
    """Evaluations per second of one warm loop with every native form on, with each one
    off in turn, and with all off (the torch rules only): best of ``repeats`` rounds of
    windows taken in turn on the same loop, so that all see the same container."""
    loop = build_loop(algo, task or _rastrigin(), seed=0, batch_size=batch)
    loop.initialise()
    while int(loop.evaluations.min()) < warm_evals:
        loop.step()
    settings = {"all on": (), **{name: (name,) for name in kernels.FORMS}, "torch only": tuple(kernels.FORMS)}
    best = dict.fromkeys(settings, 0.0)
    for _ in range(repeats):
        for label, off in settings.items():
            with kernels.without(*off):
                best[label] = max(best[label], _window_rate(loop, seconds))
    return best


def suite_kernels(args) -> None:
    """Each native form's gain in the whole loop: the loop's rate with every form on over
    its rate with that form off (1.00: the form buys nothing in this loop)."""
    if not native_kernels_used(args.device):
        print("kernels: native forms not built or not on this device; nothing to measure")
        return
    from tasks.arm import ArmTask

    print("native forms: whole-loop rate with all forms on / with the named form off")
    print("  (windows of each setting taken in turn on one warm loop; best of --repeats)")
    cases = [("rastrigin", None, algo, batch) for algo in ("deep-grid", "map-elites", "adaptive", "adaptive-drift")
             for batch in (100, 4096)]
    cases += [("arm", ArmTask(), algo, 100) for algo in ("deep-grid", "adaptive-drift")]
    header = None
    for task_name, task, algo, batch in cases:
        rates = kernel_gains(algo, batch, args.seconds / 2, args.repeats, task=task,
                             warm_evals=100_000 if task_name == "arm" else 200_000)
        names = [k for k in rates if k != "all on"]
        if header is None:
            header = f"  {'loop':<32} {'evals/s':>9}  " + "  ".join(f"{n:>16}" for n in names)
            print(header)
        gains = "  ".join(f"{rates['all on'] / rates[n]:>15.2f}x" for n in names)
        print(f"  {f'{task_name} {algo}, batch {batch}':<32} {format_count(rates['all on']):>9}  {gains}")

ASK_TELL_CASES = (("deep-grid", 100), ("deep-grid", 4096), ("map-elites", 100), ("map-elites", 4096),
                  ("adaptive", 100), ("adaptive", 4096), ("adaptive-drift", 100), ("adaptive-drift", 4096))
ASK_TELL_GOAL = 0.9  # ask/tell rate / step() rate for deep-grid at batch 100, the task answered in Python


def ask_tell_rates(algo: str, batch: int, seconds: float, repeats: int) -> dict[str, float]:
    """Evaluations per second of one warm loop run by ``step()`` and by ``AskTell`` with
    the task answered in Python (its raw outputs told), the task run as the caller runs
    it and under ``torch.inference_mode`` (as ``step()`` runs it): best of ``repeats``
    rounds of windows taken in turn on the same loop."""
    from dgtorch import AskTell

    task = _rastrigin()
    loop = build_loop(algo, task, seed=0, batch_size=batch)
    while int(loop.evaluations.min()) < 200_000:
        loop.step()
    driver = AskTell(loop)

    def ask_tell_generation(inference: bool) -> None:
        generation = loop.generation
        while loop.generation == generation:
            genotypes = driver.ask()
            with torch.inference_mode(inference):
                raw = task.evaluate(task.phenotype(genotypes))
            driver.tell(raw.fitness, raw.descriptors, raw.valid)

    settings = {"step()": None, "ask/tell": lambda: ask_tell_generation(False),
                "ask/tell, task in inference mode": lambda: ask_tell_generation(True)}
    best = dict.fromkeys(settings, 0.0)
    for _ in range(repeats):
        for label, generation in settings.items():
            best[label] = max(best[label], _window_rate(loop, seconds, generation))
    return best


def suite_ask_tell(args) -> None:
    """The cost of driving a loop by ask/tell (each request handed out, the task answered
    by the caller in Python, its raw outputs told) against ``step()`` with the built-in
    evaluator, on the same warm loop in the same run."""
    print("ask-tell: ask/tell rate / step() rate, same warm loop, windows taken in turn (best of --repeats)")
    print("  (task answered in Python on the handed-out genotypes, its raw outputs told; 'inference':")
    print("   the caller runs the task under torch.inference_mode, as step() runs its evaluator)")
    print(f"  {'loop':<36} {'step() evals/s':>15} {'ask/tell':>10} {'ratio':>7} {'inference':>10} {'ratio':>7}")
    goal = None
    for algo, batch in ASK_TELL_CASES:
        rates = ask_tell_rates(algo, batch, args.seconds, args.repeats)
        step, plain, inference = rates.values()
        print(f"  {f'rastrigin {algo}, batch {batch}':<36} {format_count(step):>15} {format_count(plain):>10} "
              f"{plain / step:>6.2f}x {format_count(inference):>10} {inference / step:>6.2f}x", flush=True)
        if (algo, batch) == ("deep-grid", 100):
            goal = plain / step
    if goal is not None:
        verdict = "met" if goal >= ASK_TELL_GOAL else "NOT met"
        print(f"  goal: deep-grid at batch 100, ask/tell >= {ASK_TELL_GOAL}x step(): {goal:.2f}x, {verdict}")


def suite_ray(args) -> None:
    from benchmarks import ray_bench

    ray_bench.main()


def suite_generation(args) -> None:
    """Where a batch-100 generation's microseconds go, stage by stage (benchmarks/generation_bench.py)."""
    from benchmarks import generation_bench

    print("generation: us per stage of real generations at batch 100 (perf_counter around each stage; "
          "best window of thread CPU time)")
    generation_bench.report(windows=max(5, 8 * args.repeats), generations=max(50, int(300 * args.seconds)))


SUITES = {"generation": suite_generation, "kernels": suite_kernels, "ask-tell": suite_ask_tell, "core": suite_core,
          "replications": suite_replications,
          "metrics": suite_metrics, "paper": suite_paper, "variants": suite_variants, "arm": suite_arm,
          "hexapod": suite_hexapod, "ray": suite_ray}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="core",
                        help=f"comma-separated: {', '.join(SUITES)}, or all (default: core)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    parser.add_argument("--seconds", type=float, default=1.0, help="length of one timed window (default: 1)")
    parser.add_argument("--repeats", type=int, default=3, help="timed windows per figure; the best counts")
    parser.add_argument("--full", action="store_true", help="paper suite: also run a whole replication")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    names = list(SUITES) if args.suite == "all" else args.suite.split(",")
    unknown = [n for n in names if n not in SUITES]
    if unknown:
        parser.error(f"unknown suite(s): {', '.join(unknown)}")
    print(f"dgtorch bench: torch {torch.__version__}, device {args.device}, {torch.get_num_threads()} thread(s)")
    for name in names:
        SUITES[name](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
