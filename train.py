"""Run a Quality-Diversity experiment: one variant on one task, logged to TensorBoard.

    python train.py                                   # Deep-Grid on noisy Rastrigin, 2M evals
    python train.py --task arm --algo map-elites --evals 2e7 --replications 10
    python train.py --resume runs/NAME                # continue an interrupted run
    python train.py --algo all --replications 5       # the paper's six variants, compared

Output goes to --logdir (default: a new folder under runs/): TensorBoard events,
config.json, checkpoint.pt and summary.json. Watch it with `tensorboard --logdir runs`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from dgtorch.checkpoint import CheckpointError
from dgtorch.experiment import DEFAULTS, Experiment, describe_summary, make_config
from dgtorch.variants import VARIANT_NAMES

PAPER_VARIANTS = ("noise-free", "map-elites", "naive-50", "adaptive", "adaptive-drift", "deep-grid")
from tasks import TASK_NAMES, make_task


def count(text: str) -> int:
    """A count written as an integer or in scientific notation (2e7)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value.is_integer() or value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive whole number, got {text!r}")
    return int(value)


def non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def parser() -> argparse.ArgumentParser:
    d = DEFAULTS
    p = argparse.ArgumentParser(
        description="Deep-Grid MAP-Elites and its comparison variants on the paper's noisy tasks.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Variants: deep-grid (depth 50, mutation 0.05, roulette), map-elites (1 noisy sample), "
               "noise-free (map-elites without noise), naive-N (explicit averaging over N samples), "
               "adaptive (adaptive sampling), adaptive-drift (adaptive sampling with drifting elites, "
               "depth 10); all but deep-grid mutate at 0.1 (docs/variants.md).\n"
               "Counts accept scientific notation: --evals 2e7.")
    run = p.add_argument_group("experiment")
    run.add_argument("--task", choices=TASK_NAMES, help="benchmark task (default: rastrigin)")
    run.add_argument("--algo", metavar="NAME",
                     help=f"variant: {', '.join(VARIANT_NAMES)}, or all (the paper's six, one after the "
                          f"other, then compared) (default: {d['algo']})")
    run.add_argument("--evals", type=count, help=f"evaluation budget per replication (default: {d['evals']:.0e})")
    run.add_argument("--seed", type=int, help=f"random seed (default: {d['seed']})")
    run.add_argument("--replications", type=count,
                     help="independent runs advanced together in one batched program (default: 1)")
    run.add_argument("--device", help="torch device, e.g. cpu, cuda, cuda:1 (default: cpu)")
    run.add_argument("--threads", type=count, default=1,
                     help="torch intra-op CPU threads (default: 1, fastest for the paper's batches of "
                          "100; more can pay for large batches)")
    run.add_argument("--logdir", type=Path, help="output folder (default: runs/TASK_ALGO_TIME)")
    run.add_argument("--resume", type=Path, metavar="PATH",
                     help="continue the run saved in PATH (a run folder or its checkpoint.pt); "
                          "--evals may raise its budget, settings that shape the search must match")

    algo = p.add_argument_group("algorithm (defaults follow the reference code)")
    algo.add_argument("--batch-size", type=count, help=f"offspring per generation (default: {d['batch_size']})")
    algo.add_argument("--init-size", type=count, help=f"initial random genotypes (default: {d['init_size']})")
    algo.add_argument("--depth", type=count, help="cell depth (default: the variant's; deep-grid 50)")
    algo.add_argument("--mutation", choices=("polynomial", "gaussian"), help="mutation operator (default: polynomial)")
    algo.add_argument("--mutation-rate", type=non_negative,
                      help="per-gene mutation probability (default: the variant's; deep-grid 0.05, others 0.1)")
    algo.add_argument("--eta", type=non_negative, help=f"polynomial mutation eta (default: {d['eta']:g})")
    algo.add_argument("--sigma", type=non_negative, help=f"gaussian mutation sigma (default: {d['sigma']:g})")
    algo.add_argument("--selector", choices=("roulette", "elite", "uniform"),
                      help="in-cell selector (default: the variant's; deep-grid roulette, others elite)")
    algo.add_argument("--fitness-noise", type=non_negative,
                      help=f"std of the noise on normalised fitness (default: {d['fitness_noise']})")
    algo.add_argument("--descriptor-noise", type=non_negative,
                      help=f"std of the noise on descriptors (default: {d['descriptor_noise']})")

    out = p.add_argument_group("metrics and output")
    out.add_argument("--metrics-every", type=count,
                     help="evaluations between metric points (default: budget/20, budget/4 for the hexapod, "
                          "whose metric points cost ~10^5 simulations each; the paper: 4e5)")
    out.add_argument("--n-repeat", type=count,
                     help=f"re-evaluations per cell for the corrected metrics (default: {d['n_repeat']})")
    out.add_argument("--checkpoint-every", type=count, help="evaluations between checkpoints (default: budget/10)")
    out.add_argument("--no-images", action="store_true", help="do not log container images")
    out.add_argument("--quiet", action="store_true", help="no progress bar")

    tasks = p.add_argument_group("task options")
    tasks.add_argument("--compile-fk", action="store_true",
                       help="arm: evaluate the pytorch-kinematics chain through torch.compile (faster, "
                            "needs a C++ compiler, compiles for a few seconds at start)")
    tasks.add_argument("--urdf", type=Path, help="arm: illuminate this serial-chain URDF instead of the paper's arm")
    tasks.add_argument("--end-link", help="arm: the URDF link whose planar position is the descriptor")
    tasks.add_argument("--hexapod-backend", choices=("torch", "native", "dart"),
                       help="hexapod simulator: the batched torch approximation, the same model as native C "
                            "on the CPU (fastest on a CPU), or DART (default: torch)")
    tasks.add_argument("--workers", type=int,
                       help="hexapod: simulator worker processes, one torch thread each (DART default: "
                            "all CPU cores; torch default: 0, i.e. in this process with --threads threads; "
                            "on a CPU, --workers 2 beats --threads 2 for batches of 1000 and more); "
                            "native backend: its threads (default: all CPU cores)")
    tasks.add_argument("--hexapod-compile", action="store_true",
                       help="hexapod, torch backend: run the time step through torch.compile (3-4x faster, "
                            "needs a C++ compiler; compiles for ~2 min the first time, ~20 s from the cache)")
    return p


SETTING_FLAGS = ("algo", "evals", "seed", "replications", "device", "batch_size", "init_size", "depth",
                 "mutation", "mutation_rate", "eta", "sigma", "selector", "fitness_noise",
                 "descriptor_noise", "metrics_every", "n_repeat", "checkpoint_every")


def task_config(args) -> dict | None:
    """The task's settings from the command line (None: none given, keep the default)."""
    arm_flags = args.compile_fk or args.urdf is not None or args.end_link is not None
    hexapod_flags = args.hexapod_backend is not None or args.workers is not None or args.hexapod_compile
    if args.task is None and not (arm_flags or hexapod_flags):
        return None
    name = args.task or "rastrigin"
    if arm_flags and name != "arm":
        raise ValueError("--compile-fk, --urdf and --end-link apply to --task arm only")
    if hexapod_flags and name != "hexapod":
        raise ValueError("--hexapod-backend, --workers and --hexapod-compile apply to --task hexapod only")
    config = {"name": name}
    if name == "arm":
        if (args.urdf is None) != (args.end_link is None):
            raise ValueError("--urdf and --end-link go together")
        if args.urdf is not None:
            try:
                config.update(urdf=args.urdf.read_text(), end_link=args.end_link)
            except OSError as error:
                raise ValueError(f"cannot read --urdf {args.urdf}: {error}") from None
        if args.compile_fk:
            config["compile_fk"] = True
    if name == "hexapod":
        config["backend"] = args.hexapod_backend or "torch"
        if args.workers is not None:
            if args.workers < 0:
                raise ValueError(f"--workers must be >= 0, got {args.workers}")
            config["workers"] = args.workers
        if args.hexapod_compile:
            if config["backend"] != "torch":
                raise ValueError("--hexapod-compile applies to the torch backend only")
            config["compile"] = True
    return config


def build_task(config: dict):
    options = {k: v for k, v in config.items() if k != "name"}
    return make_task(config["name"], **options)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    settings = {k: getattr(args, k) for k in SETTING_FLAGS if getattr(args, k) is not None}
    if args.no_images:
        settings["images"] = False
    if args.algo == "all":
        return compare_all(args, settings)
    try:
        task = task_config(args)
        if task is not None:
            settings["task"] = task
        if args.resume is not None:
            experiment = Experiment.resume(args.resume, build_task, overrides=settings, logdir=args.logdir)
            print(f"resuming {args.resume} at {experiment.loop.evaluations.min().item():,} evaluations",
                  file=sys.stderr)
        else:
            experiment = new_experiment(settings, args.logdir)
    except (ValueError, TypeError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return run_experiment(experiment, args.quiet)


def new_experiment(settings: dict, logdir: Path | None) -> Experiment:
    config = make_config(**settings)
    logdir = logdir or Path("runs") / f"{config['task']['name']}_{config['algo']}_{time.strftime('%Y%m%d-%H%M%S')}"
    if (Path(logdir) / "checkpoint.pt").exists():
        raise ValueError(f"{logdir} already holds a run; use --resume {logdir} or another --logdir")
    return Experiment(config, build_task(config["task"]), logdir)


def run_experiment(experiment: Experiment, quiet: bool) -> int:
    config = experiment.config
    print(f"{config['algo']} on {config['task']['name']}: {config['evals']:,} evaluations x "
          f"{config['replications']} replication(s) on {config['device']}, seed {config['seed']}; "
          f"output in {experiment.logdir}", file=sys.stderr)
    task = config["task"]
    if (task["name"] == "hexapod" and task.get("backend", "torch") == "torch" and config["device"] == "cpu"
            and not task.get("compile") and not task.get("workers")):
        print("hint: on a CPU, --hexapod-backend native (the same model in C) simulates the hexapod "
              "20-40x faster (docs/hexapod.md)", file=sys.stderr)
    try:
        summary = experiment.run(progress=not quiet)
    finally:
        close = getattr(experiment.task, "close", None)  # e.g. the DART hexapod's worker pool
        if close is not None:
            close()
    print(describe_summary(summary), file=sys.stderr)
    if summary["status"] == "interrupted":
        print(f"interrupted: resume with  python train.py --resume {experiment.logdir}", file=sys.stderr)
        return 130
    return 0


def compare_all(args, settings: dict) -> int:
    """Run the paper's six variants with the same settings into LOGDIR/VARIANT, then compare."""
    from dgtorch.report import load_run, plot_curves, summary_table

    if args.resume is not None:
        print("error: --algo all does not resume; resume each run: --resume LOGDIR/VARIANT", file=sys.stderr)
        return 2
    try:
        task = task_config(args)
        if task is not None:
            settings["task"] = task
        base = args.logdir or Path("runs") / f"compare_{(task or {'name': 'rastrigin'})['name']}_" \
                                              f"{time.strftime('%Y%m%d-%H%M%S')}"
        experiments = [new_experiment({**settings, "algo": algo}, base / algo) for algo in PAPER_VARIANTS]
    except (ValueError, TypeError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for experiment in experiments:
        code = run_experiment(experiment, args.quiet)
        if code:
            return code
    runs = [load_run(e.logdir) for e in experiments]
    print(summary_table(runs, "deep-grid"))
    plot = plot_curves(runs, base / "comparison.png", title=f"{runs[0]['task']}: median and quartiles")
    print(f"curves: {plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
