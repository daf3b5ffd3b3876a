"""Cross-check of the torch simulator against DART on the same controllers.

    python -m studies.hexapod_dart.crosscheck --n 1000 --workers 2

Simulates the hand-made gaits (``gaits.hand_made``) plus uniform random controllers (the
reference's initial population) in both backends and reports: Pearson correlation of final
x, of final y (and of yaw), median and 90th percentile position error, median yaw error,
the fraction of controllers whose torch descriptor falls in the same polar cell as DART's
or in a neighbouring one, agreement of validity, and evaluations/s of each backend. Writes
``hexapod_crosscheck.json`` and ``hexapod_crosscheck.png`` (torch vs DART scatter) to
``--out``.

    python -m studies.hexapod_dart.crosscheck --ceiling --n 1000 --workers 2

compares DART with itself instead: the reference set-up against the same set-up with the
base started 1e-9, 1e-6 and 1e-4 m higher, and with DART's own and FCL's collision
detectors instead of Bullet (``hexapod_dart_ceiling.json``). It measures how much of the
agreement any re-implementation can reach: how fast nearby trajectories of this robot part,
and how far two sound contact implementations of the same simulator are apart.

    python -m studies.hexapod_dart.crosscheck --ensemble --n 300 --elites 300 --workers 2

scores the native backend and DART variants against a 9-height DART ensemble, on random
controllers and on elites found in each simulator (``studies.hexapod_dart.ensemble``).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from dgtorch.grids import PolarGrid
from studies.hexapod_dart import RESULTS
from studies.hexapod_dart.agreement import cells_within
from tasks.hexapod.contact import CONTACT_MODELS, DEFAULT_CONTACT
from tasks.hexapod.gaits import controllers
from tasks.hexapod.task import outcome, wrap_angle


def compare(dart_pose: np.ndarray, torch_pose: np.ndarray) -> dict:
    """Agreement figures between ``(N, >= 4)`` final poses of the two backends."""
    grid = PolarGrid()
    a, b = torch.as_tensor(dart_pose, dtype=torch.float64), torch.as_tensor(torch_pose, dtype=torch.float64)
    ea, eb = outcome(a), outcome(b)
    cell_a, cell_b = grid.index(ea.descriptors), grid.index(eb.descriptors)
    near = (cells_within(grid, ea.descriptors) == cell_b[:, None]).any(1) | (cell_a == cell_b)
    err = torch.linalg.vector_norm(a[:, :2] - b[:, :2], dim=1).numpy()
    yaw_err = torch.abs(wrap_angle(a[:, 3] - b[:, 3])).numpy()

    def corr(i):
        return float(np.corrcoef(dart_pose[:, i], torch_pose[:, i])[0, 1])

    return {"n": int(len(a)), "pearson_x": corr(0), "pearson_y": corr(1), "pearson_yaw": corr(3),
            "median_position_error_m": float(np.median(err)),
            "p90_position_error_m": float(np.quantile(err, 0.9)),
            "median_yaw_error_rad": float(np.median(yaw_err)),
            "same_cell": float((cell_a == cell_b).double().mean()),
            "same_or_neighbour_cell": float(near.double().mean()),
            "validity_agreement": float((ea.valid == eb.valid).double().mean()),
            "median_fitness_error": float(torch.median(torch.abs(ea.fitness - eb.fitness))),
            "dart_spread_m": [float(dart_pose[:, 0].std()), float(dart_pose[:, 1].std())]}


def run(n: int = 1000, workers: int | None = 2, seed: int = 0, batch: int = 1024,
        device: str = "cpu", out: str | None = RESULTS, plot: bool = True, compile: bool = False,
        contact: str = DEFAULT_CONTACT) -> dict:
    """The torch backend under the contact model ``contact``. ``compile``: also run
    ``TorchHexapodSimulator(compile=True)`` on the same controllers and report it against
    DART and against the eager backend (``report["compiled"]``)."""
    from tasks.hexapod.dart_sim import DartPool
    from tasks.hexapod.torch_sim import TorchHexapodSimulator

    params, labels = controllers(n, seed)
    sim = TorchHexapodSimulator(chunk=batch, contact=contact)
    start = time.perf_counter()
    torch_pose = sim.run(torch.tensor(params, dtype=torch.float32, device=device)).double().cpu().numpy()
    torch_time = time.perf_counter() - start
    compiled = None
    if compile:
        csim = TorchHexapodSimulator(compile=True, contact=contact)
        p32 = torch.tensor(params, dtype=torch.float32, device=device)
        start = time.perf_counter()
        csim.run(p32[:2])
        first_call = time.perf_counter() - start
        start = time.perf_counter()
        compiled_pose = csim.run(p32).double().cpu().numpy()
        compiled_time = time.perf_counter() - start
        diff = np.abs(compiled_pose[:, :2] - torch_pose[:, :2]).max(1)
        compiled = {"evals_per_s": n / compiled_time, "first_call_s": first_call, "chunk": csim.chunk,
                    "vs_eager_position_m": {"median": float(np.median(diff)), "p90": float(np.percentile(diff, 90)),
                                            "p99": float(np.percentile(diff, 99)), "max": float(diff.max())}}
    pool = DartPool(workers=workers)
    pool.run(params[:1])                       # start the workers outside the timing
    start = time.perf_counter()
    dart_pose = pool.run(params)
    dart_time = time.perf_counter() - start
    pool.close()
    labels_arr = np.array(labels)
    report = {"all": compare(dart_pose, torch_pose),
              "random": compare(dart_pose[labels_arr == "random"], torch_pose[labels_arr == "random"]),
              "hand_made": {name: {"dart": dart_pose[i, [0, 1, 3]].round(4).tolist(),
                                   "torch": torch_pose[i, [0, 1, 3]].round(4).tolist()}
                            for i, name in enumerate(labels) if name != "random"},
              "torch_evals_per_s": n / torch_time, "dart_evals_per_s": n / dart_time,
              "torch_batch": batch, "dart_workers": pool.workers, "torch_device": device,
              "torch_threads": torch.get_num_threads(), "seed": seed,
              "torch_simulator": sim.config()}
    if compiled is not None:
        compiled["vs_dart"] = compare(dart_pose, compiled_pose)
        report["compiled"] = compiled
    if out:
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "hexapod_crosscheck.json"), "w") as f:
            json.dump(report, f, indent=2)
        if plot:
            scatter(dart_pose, torch_pose, labels_arr, os.path.join(out, "hexapod_crosscheck.png"), report["all"])
    return report


# DART against itself: perturbations of the start, and other collision detectors.
CEILING_VARIANTS = {"start 1e-9 m higher": {"start_height": 0.15 + 1e-9},
                    "start 1e-6 m higher": {"start_height": 0.15 + 1e-6},
                    "start 1e-4 m higher": {"start_height": 0.15 + 1e-4},
                    "DART's collision detector": {"collision": "dart"},
                    "FCL collision detector": {"collision": "fcl"}}


def dart_ceiling(n: int = 1000, workers: int | None = 2, seed: int = 0, out: str | None = RESULTS) -> dict:
    """The reference DART set-up against each of ``CEILING_VARIANTS`` on the cross-check's
    controllers: ``compare`` figures per variant (the reference plays DART's part)."""
    from tasks.hexapod.dart_sim import DartPool

    params, _ = controllers(n, seed)
    pool = DartPool(workers=workers)
    reference = pool.run(params)
    pool.close()
    report = {"n": n, "seed": seed, "variants": {}}
    for name, options in CEILING_VARIANTS.items():
        pool = DartPool(workers=workers, **options)
        report["variants"][name] = {"options": options, **compare(reference, pool.run(params))}
        pool.close()
    if out:
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "hexapod_dart_ceiling.json"), "w") as f:
            json.dump(report, f, indent=2)
    return report


def scatter(dart_pose, torch_pose, labels, path, stats) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.3))
    hand = labels != "random"
    for ax, i, name in zip(axes, (0, 1, 3), ("final x (m)", "final y (m)", "final yaw (rad)")):
        ax.scatter(dart_pose[~hand, i], torch_pose[~hand, i], s=5, alpha=0.5, label="random")
        ax.scatter(dart_pose[hand, i], torch_pose[hand, i], s=25, c="red", marker="x", label="hand-made")
        lo, hi = min(dart_pose[:, i].min(), torch_pose[:, i].min()), max(dart_pose[:, i].max(), torch_pose[:, i].max())
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        key = {0: "pearson_x", 1: "pearson_y", 3: "pearson_yaw"}[i]
        ax.set_title(f"{name}: r = {stats[key]:.3f}")
        ax.set_xlabel("DART")
        ax.set_ylabel("torch")
    axes[0].legend(loc="upper left")
    fig.suptitle(f"hexapod, {stats['n']} controllers: torch vs DART (same-or-neighbour cell "
                 f"{100 * stats['same_or_neighbour_cell']:.0f}%)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=None,
                        help="random controllers (default 1000; with --ensemble 300, beside the hand-made gaits)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", default=RESULTS, help=f"where the results go (default {RESULTS})")
    parser.add_argument("--contact", choices=tuple(CONTACT_MODELS), default=DEFAULT_CONTACT,
                        help=f"the torch backend's contact model (default {DEFAULT_CONTACT})")
    parser.add_argument("--compile", action="store_true",
                        help="also cross-check the compiled torch backend (TorchHexapodSimulator(compile=True))")
    parser.add_argument("--ceiling", action="store_true",
                        help="compare DART with itself (perturbed start, other collision detectors) instead")
    parser.add_argument("--ensemble", action="store_true",
                        help="score simulators against a 9-height DART ensemble (studies.hexapod_dart.ensemble)")
    parser.add_argument("--elites", type=int, default=300, help="--ensemble: elites per row")
    parser.add_argument("--evals", type=int, default=10_000,
                        help="--ensemble: evaluations of the MAP-Elites run that finds each row's elites")
    parser.add_argument("--rows", nargs="+", default=None,
                        help="--ensemble: simulators to score (default: all of studies.hexapod_dart.ensemble.ROWS)")
    args = parser.parse_args()
    if args.ensemble:
        from studies.hexapod_dart.ensemble import ROWS, run_ensemble, table
        report = run_ensemble(300 if args.n is None else args.n, args.elites, args.evals, args.workers, args.seed,
                              tuple(args.rows or ROWS), args.out)
        print(table(report))
        return
    args.n = 1000 if args.n is None else args.n
    if args.ceiling:
        report = dart_ceiling(args.n, args.workers, args.seed, args.out)
        for name, figures in report["variants"].items():
            print(f"{name:28s} r x {figures['pearson_x']:.3f}  r y {figures['pearson_y']:.3f}  "
                  f"median error {100 * figures['median_position_error_m']:.1f} cm  "
                  f"same or neighbour cell {100 * figures['same_or_neighbour_cell']:.1f} %")
        return
    report = run(args.n, args.workers, args.seed, args.batch, args.device, args.out, compile=args.compile,
                 contact=args.contact)
    print(json.dumps({k: v for k, v in report.items() if k != "hand_made"}, indent=2))


if __name__ == "__main__":
    main()
