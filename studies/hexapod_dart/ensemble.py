"""How close a hexapod simulator comes to DART, measured against DART's own spread.

    python -m studies.hexapod_dart.crosscheck --ensemble --workers 2

This robot's trajectories part fast: DART against itself with the start raised 1e-4 m keeps
only ~55-62 % of controllers in the same or a neighbouring cell (docs/hexapod_validation.md). So a
simulator is not scored against one DART run but against an *ensemble*: DART (the
reference set-up, Bullet) started at 9 heights 1e-4 m apart around 0.15 m. For each
simulator under test (a *row*: the native backend, DART with another collision detector,
DART started half a spacing off the ensemble's heights) and each controller:

- **inside DART's 90 % envelope**: the row's final (x, y) ``y`` against every 8-member
  leave-one-out ensemble ``E``: ``z = |y - mean(E)| / spread(E)`` (spread: the RMS distance
  to the mean, at least 1 mm); the null is the same z of each held-out DART member against
  the other 8, and its 90th percentile over all controllers the threshold. A simulator
  exchangeable with DART's members scores ~90 %.
- **energy score** against the 9 members (``mean |e_i - y| - mean |e_i - e_j| / 2``, m).
- **shift of ensemble means**: the row run at the ensemble's 9 heights too; the distance
  between its mean and DART's, in DART spreads.
- **slopes** of the row's final x and y regressed on DART's nominal run, and the ratio of
  the 90th percentiles of the distance walked.
- **transfer**: the elites of a short noise-free MAP-Elites run *in the row's simulator*,
  re-simulated in DART: same or neighbouring cell, within 2 cells, fitness within 0.1 rad.

The controllers: the hand-made gaits and ``n`` uniform random ones, plus each row's
``elites`` elites (a random subset of its MAP-Elites archive). Writes
``hexapod_ensemble.json``, ``hexapod_ensemble.md`` and ``hexapod_ensemble.png`` to ``--out``.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import time

import numpy as np
import torch

from dgtorch.grids import PolarGrid
from studies.hexapod_dart import RESULTS

HEIGHTS = 0.15 + 1e-4 * np.arange(-4, 5)  # the DART ensemble's start heights
MIN_SPREAD = 1e-3  # m: ensembles tighter than this count as this wide
# The native rows are written against the first contact model, the default when they were
# measured: their options override it.
COULOMB = {"contact": "coulomb"}
POSES = "runs/hexapod_ensemble"  # each row's poses (not committed): the plot of a merged report
ROWS = {  # name -> (backend, options); native options override the coulomb model (COULOMB), the DART
        # rows the reference set-up
    "native": ("native", {}),  # the coulomb model
    "native, DART's friction rule": ("native", {"friction": 1.0, "friction_rule": "dart"}),
    "native, DART's friction rule, 15 sweeps": ("native", {"friction": 1.0, "friction_rule": "dart", "iterations": 15}),
    "native, DART's friction rule, 50 sweeps": ("native", {"friction": 1.0, "friction_rule": "dart", "iterations": 50}),
    "native, DART's friction rule, 20 sweeps, SOR 1.3": (
        "native", {"friction": 1.0, "friction_rule": "dart", "iterations": 20, "relaxation": 1.3}),
    "native, DART's friction rule, 25 sweeps, SOR 1.3": ("native", {"contact": "dart"}),
    "native, DART's friction rule, 50 sweeps, SOR 1.3": (
        "native", {"friction": 1.0, "friction_rule": "dart", "iterations": 50, "relaxation": 1.3}),
    "native, DART's friction rule, 100 sweeps, SOR 1.3": ("native", {"contact": "dart-converged"}),
    "native, DART's friction rule, 10 sweeps, SOR 1.3, pivoting": ("native", {"contact": "dart-pivoting"}),
    "DART, FCL detector": ("dart", {"collision": "fcl"}),
    "DART, DART's detector": ("dart", {"collision": "dart"}),
    "DART, feet-only contacts": ("dart", {"contacts": "feet"}),
    "DART, start +5e-5 m": ("dart", {"height_offset": 5e-5}),
}


# ---------------------------------------------------------------- simulating at many heights
_SIMULATORS: dict = {}


def _dart_chunk(job: tuple) -> np.ndarray:
    """In a worker: ``(options, start height, params (n, 36))`` -> ``(n, 7)`` DART poses,
    one ``DartSimulator`` kept per set of options."""
    from tasks.hexapod.dart_sim import DartSimulator
    options, height, params = job
    key = tuple(sorted(options.items()))
    if key not in _SIMULATORS:
        torch.set_num_threads(1)
        _SIMULATORS[key] = DartSimulator(**dict(options))
    sim = _SIMULATORS[key]
    sim.start_height = float(height)
    return sim.run(params)


class Simulators:
    """Final poses of controllers at given start heights, DART in ``workers`` processes
    (0: here) and native here."""

    def __init__(self, workers: int = 2):
        self.workers = int(workers)
        self._pool = None

    def poses(self, backend: str, options: dict, params: np.ndarray, heights) -> np.ndarray:
        """``(N, 36)`` params -> ``(H, N, 7)`` final poses at each of ``heights (H,)``."""
        options = dict(options)
        heights = np.asarray(heights, dtype=np.float64) + options.pop("height_offset", 0.0)
        if backend == "native":
            from tasks.hexapod.native_sim import NativeHexapodSimulator
            genes = torch.as_tensor(params, dtype=torch.float64)
            options = {**COULOMB, **options}
            return np.stack([NativeHexapodSimulator(start_height=float(h), threads=1, **options).run(genes).numpy()
                             for h in heights])
        if backend != "dart":
            raise ValueError(f"unknown backend {backend!r}: 'native' or 'dart'")
        chunk = max(1, math.ceil(len(params) / max(1, 4 * self.workers)))
        jobs = [(tuple(sorted(options.items())), h, params[i:i + chunk])
                for h in heights for i in range(0, len(params), chunk)]
        if self.workers == 0:
            parts = [_dart_chunk((dict(o), h, p)) for o, h, p in jobs]
        else:
            if self._pool is None:
                method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
                self._pool = mp.get_context(method).Pool(self.workers)
            parts = self._pool.map(_dart_chunk, [(dict(o), h, p) for o, h, p in jobs])
        return np.concatenate(parts).reshape(len(heights), len(params), 7)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None


def map_elites_elites(backend: str, options: dict, evals: int, count: int, seed: int, workers: int) -> np.ndarray:
    """A noise-free MAP-Elites run of ``evals`` evaluations (batch 100) in the simulator;
    returns up to ``count`` of its elites at random: genes ``(M, 36)`` (rounded, as
    simulated)."""
    from dgtorch.variants import build_loop
    from tasks.hexapod.task import HexapodTask

    options = dict(options)
    offset = options.pop("height_offset", 0.0)
    if offset:
        options["start_height"] = float(HEIGHTS[len(HEIGHTS) // 2]) + offset  # the nominal start, moved
    options = options if backend == "dart" else {**COULOMB, **options}
    task = HexapodTask(backend=backend, workers=workers if backend == "dart" else 1, **options)
    try:
        loop = build_loop("noise-free", task, seed=seed, batch_size=100)
        loop.run(evals)
    finally:
        task.close()
    container = loop.container
    filled = container.occupied().reshape(-1)
    genes = task.phenotype(container.genotypes.reshape(-1, 36)[filled]).double().numpy()
    return genes[np.sort(np.random.default_rng(seed).permutation(len(genes))[:count])]


# ---------------------------------------------------------------- scores (pure numpy)
def spread(ensemble: np.ndarray) -> np.ndarray:
    """``(..., K, 2)`` -> ``(...)`` RMS distance of the members to their mean, at least
    ``MIN_SPREAD``."""
    centre = ensemble.mean(axis=-2, keepdims=True)
    return np.maximum(np.sqrt(((ensemble - centre) ** 2).sum(-1).mean(-1)), MIN_SPREAD)


def leave_one_out_z(ensemble: np.ndarray, outcome: np.ndarray | None = None) -> np.ndarray:
    """``(N, K, 2)`` ensembles -> ``(N, K)`` z-scores against each leave-one-out ensemble:
    of ``outcome (N, 2)`` if given, else of the held-out member itself (the null)."""
    k = ensemble.shape[1]
    z = np.empty(ensemble.shape[:2])
    for out in range(k):
        rest = np.delete(ensemble, out, axis=1)
        point = ensemble[:, out] if outcome is None else outcome
        z[:, out] = np.linalg.norm(point - rest.mean(1), axis=-1) / spread(rest)
    return z


def energy_score(ensemble: np.ndarray, outcome: np.ndarray) -> np.ndarray:
    """``(N, K, 2)`` ensembles, ``(N, 2)`` outcomes -> ``(N,)`` energy scores (m; 0: the
    outcome is as close to the members as they are to each other, in the proper sense)."""
    to_outcome = np.linalg.norm(ensemble - outcome[:, None], axis=-1).mean(1)
    between = np.linalg.norm(ensemble[:, :, None] - ensemble[:, None], axis=-1).mean((1, 2))
    return to_outcome - between / 2


def slope(reference: np.ndarray, other: np.ndarray) -> float:
    """Least-squares slope of ``other`` regressed on ``reference`` (both ``(N,)``)."""
    x = reference - reference.mean()
    return float((x * (other - other.mean())).sum() / (x * x).sum())


def transfer(own_descriptors: np.ndarray, own_fitness: np.ndarray, dart_pose: np.ndarray) -> dict:
    """Elites as found in a simulator (descriptors ``(M, 2)``, fitness ``(M,)``, rad) against
    their DART runs ``(M, 7)``: shares in the same or a neighbouring cell, within 2 cells,
    and with fitness within 0.1 rad."""
    from studies.hexapod_dart.agreement import cells_within
    from tasks.hexapod.task import outcome
    grid = PolarGrid()
    dart = outcome(torch.as_tensor(dart_pose, dtype=torch.float64))
    dart_cells = grid.index(dart.descriptors)
    own = torch.as_tensor(own_descriptors, dtype=torch.float64)

    def near(steps: int) -> float:
        found = (cells_within(grid, own, steps) == dart_cells[:, None]).any(1) & dart.valid & (dart_cells >= 0)
        return float(found.double().mean())

    return {"n": int(len(dart_pose)), "same_or_neighbour_cell": near(1), "within_2_cells": near(2),
            "fitness_within_0.1_rad": float((np.abs(dart.fitness.numpy() - own_fitness) <= 0.1).mean())}


def wilson_interval(share: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (95 % at ``z`` 1.96) of a proportion ``share`` of ``n`` trials:
    how finely a transfer share of a few hundred elites resolves the simulator's true one."""
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    centre = (share + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(share * (1 - share) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def score_row(dart: np.ndarray, row: np.ndarray, threshold: float) -> dict:
    """``(H, N, 7)`` DART ensemble and the row's poses at the same heights -> the scores
    (module docstring); the row's own outcome is its run at the middle height."""
    members, own = np.moveaxis(dart[:, :, :2], 0, 1), row[len(row) // 2, :, :2]   # (N, H, 2), (N, 2)
    nominal = dart[len(dart) // 2]
    shift = np.linalg.norm(row[:, :, :2].mean(0) - members.mean(1), axis=-1) / spread(members)
    radius = [np.quantile(np.linalg.norm(p[:, :2], axis=1), 0.9) for p in (row[len(row) // 2], nominal)]
    return {"inside_envelope": float((leave_one_out_z(members, own) <= threshold).mean()),
            "median_energy_score_m": float(np.median(energy_score(members, own))),
            "median_mean_shift_spreads": float(np.median(shift)),
            "slope_x": slope(nominal[:, 0], own[:, 0]), "slope_y": slope(nominal[:, 1], own[:, 1]),
            "p90_radius_ratio": float(radius[0] / radius[1])}


# ---------------------------------------------------------------- the protocol
def run_ensemble(n: int = 300, elites: int = 300, evals: int = 10_000, workers: int = 2, seed: int = 0,
                 rows: tuple[str, ...] = tuple(ROWS), out: str | None = RESULTS, log=print,
                 poses_dir: str = POSES) -> dict:
    """The protocol of the module docstring; returns the report of ``rows``. With ``out``,
    writes the report there, merged with the rows of an earlier report of the same
    settings; each row's poses go to ``poses_dir`` (for the plot of a merged report)."""
    from tasks.hexapod.gaits import controllers
    from tasks.hexapod.task import outcome

    unknown = [name for name in rows if name not in ROWS]
    if unknown:
        raise ValueError(f"unknown rows {unknown}; choose from {list(ROWS)}")
    base, labels = controllers(n + 10, seed)  # the 10 hand-made gaits, then n random
    sims = Simulators(workers)
    report = {"n_random": n, "elites": elites, "map_elites_evals": evals, "seed": seed, "workers": workers,
              "heights": HEIGHTS.tolist(), "min_spread_m": MIN_SPREAD, "rows": {}}
    try:
        start = time.perf_counter()
        dart_base = sims.poses("dart", {}, base, HEIGHTS)
        log(f"DART ensemble of {len(base)} controllers x {len(HEIGHTS)} heights: {time.perf_counter() - start:.0f} s")
        for name in rows:
            start = time.perf_counter()
            backend, options = ROWS[name]
            genes = map_elites_elites(backend, options, evals, elites, seed, workers)
            dart_elites = sims.poses("dart", {}, genes, HEIGHTS)
            row = sims.poses(backend, options, np.concatenate([base, genes]), HEIGHTS)
            dart = np.concatenate([dart_base, dart_elites], axis=1)
            threshold = float(np.quantile(leave_one_out_z(np.moveaxis(dart[:, :, :2], 0, 1)), 0.9))
            own = outcome(torch.as_tensor(row[len(HEIGHTS) // 2, len(base):], dtype=torch.float64))
            figures = {**score_row(dart, row, threshold), "null_threshold": threshold,
                       "transfer": transfer(own.descriptors.numpy(), own.fitness.numpy(),
                                            dart_elites[len(HEIGHTS) // 2]),
                       "seconds": time.perf_counter() - start}
            report["rows"][name] = figures
            file = _poses_file(poses_dir, name, _settings(report))
            os.makedirs(os.path.dirname(file), exist_ok=True)
            np.savez(file, dart=dart, row=row, settings=json.dumps(_settings(report)))
            log(f"{name}: inside envelope {100 * figures['inside_envelope']:.0f} %, energy score "
                f"{100 * figures['median_energy_score_m']:.2f} cm, transfer same-or-neighbour "
                f"{100 * figures['transfer']['same_or_neighbour_cell']:.0f} % ({figures['seconds']:.0f} s)")
    finally:
        sims.close()
    return write_report(report, out, poses_dir) if out else report


def _settings(report: dict) -> dict:
    return {key: report[key] for key in ("n_random", "elites", "map_elites_evals", "seed", "heights", "min_spread_m")}


def _poses_file(folder: str, name: str, settings: dict) -> str:
    """The poses of row ``name`` under ``settings`` (one file per row, seed and size)."""
    tag = f"seed{settings['seed']}-n{settings['n_random']}-e{settings['elites']}-m{settings['map_elites_evals']}"
    return os.path.join(folder, tag, "".join(c if c.isalnum() else "_" for c in name) + ".npz")


def table(report: dict) -> str:
    """The report as a markdown table, one column per row."""
    names = list(report["rows"])
    lines = ["| criterion | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    cells = {
        "inside DART's 90 % envelope": lambda f: f"{100 * f['inside_envelope']:.0f} %",
        "median energy score": lambda f: f"{100 * f['median_energy_score_m']:.2f} cm",
        "shift of ensemble means (DART spreads)": lambda f: f"{f['median_mean_shift_spreads']:.2f}",
        "transfer: same or neighbouring cell (95 % interval)":
            lambda f: _share(f["transfer"], "same_or_neighbour_cell"),
        "transfer: within 2 cells (95 % interval)": lambda f: _share(f["transfer"], "within_2_cells"),
        "transfer: fitness within 0.1 rad": lambda f: f"{100 * f['transfer']['fitness_within_0.1_rad']:.0f} %",
        "slope of final x / y on DART's": lambda f: f"{f['slope_x']:.2f} / {f['slope_y']:.2f}",
        "90th-percentile radius ratio": lambda f: f"{f['p90_radius_ratio']:.2f}",
    }
    for label, cell in cells.items():
        lines.append(f"| {label} | " + " | ".join(cell(report["rows"][name]) for name in names) + " |")
    return "\n".join(lines)


def _share(transfer: dict, key: str) -> str:
    low, high = wilson_interval(transfer[key], transfer["n"])
    return f"{100 * transfer[key]:.0f} % ({100 * low:.0f}-{100 * high:.0f})"


def write_report(report: dict, out: str, poses_dir: str = POSES) -> dict:
    """``hexapod_ensemble.json``/``.md``/``.png`` in ``out``: ``report``'s rows and those of
    the report already there if its settings are the same (rows in ``ROWS`` order); the
    plot shows the rows whose poses ``poses_dir`` holds for these settings. Returns the
    merged report."""
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "hexapod_ensemble.json")
    if os.path.exists(path):
        with open(path) as f:
            earlier = json.load(f)
        if _settings(earlier) == _settings(report):
            merged = {**earlier["rows"], **report["rows"]}
            report = {**report, "rows": {name: merged[name] for name in sorted(merged, key=_row_order)}}
    poses = {}
    for name in report["rows"]:
        file = _poses_file(poses_dir, name, _settings(report))
        if os.path.exists(file):
            stored = np.load(file)
            if json.loads(str(stored["settings"])) == _settings(report):
                poses[name] = (stored["dart"], stored["row"])
    with open(path, "w") as f:
        json.dump(report, f, indent=2)
    text = (f"# Hexapod simulators against a DART ensemble\n\n`python -m studies.hexapod_dart.crosscheck --ensemble "
            f"--n {report['n_random']} --elites {report['elites']} --evals {report['map_elites_evals']} "
            f"--seed {report['seed']}` (studies/hexapod_dart/ensemble.py explains every criterion).\n\n"
            + table(report) + "\n")
    with open(os.path.join(out, "hexapod_ensemble.md"), "w") as f:
        f.write(text)
    if poses:
        plot(poses, report, os.path.join(out, "hexapod_ensemble.png"))
    return report


def _row_order(name: str) -> int:
    return list(ROWS).index(name) if name in ROWS else len(ROWS)


def plot(poses: dict, report: dict, path: str) -> None:
    """Left: the z-scores of each row against the null's; right: distance walked, the row's
    nominal run against DART's."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5))
    for i, (name, (dart, row)) in enumerate(poses.items()):
        members = np.moveaxis(dart[:, :, :2], 0, 1)
        if i == 0:
            null = np.sort(leave_one_out_z(members).reshape(-1))
            left.plot(null, np.linspace(0, 1, len(null)), "k--", lw=1.2, label="DART member (null)")
        z = np.sort(leave_one_out_z(members, row[len(row) // 2, :, :2]).reshape(-1))
        left.plot(z, np.linspace(0, 1, len(z)), lw=1.2, label=name)
        radius = [np.linalg.norm(p[:, :2], axis=1) for p in (dart[len(dart) // 2], row[len(row) // 2])]
        right.scatter(radius[0], radius[1], s=4, alpha=0.5, label=name)
    left.set_xscale("log")
    left.set_xlim(1e-2, 1e2)  # identical members (a robot standing still) give z ~ 0
    left.axvline(report["rows"][next(iter(poses))]["null_threshold"], color="k", lw=0.6, ls=":")
    left.set_xlabel("z: distance to the leave-one-out DART mean, in DART spreads")
    left.set_ylabel("share of (controller, member)")
    left.legend(fontsize=8)
    top = max(float(ax_max) for ax_max in right.get_xlim() + right.get_ylim())
    right.plot([0, top], [0, top], "k--", lw=0.8)
    right.set_xlabel("DART: distance walked (m)")
    right.set_ylabel("row: distance walked (m)")
    right.legend(fontsize=8, markerscale=3)
    fig.suptitle(f"hexapod: {report['n_random']} random controllers + gaits + {report['elites']} elites per row")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
