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
import functools
import importlib.util
import sys
import time
from pathlib import Path

from dgtorch.checkpoint import CheckpointError
from dgtorch.distributed import RayEvaluationError
from dgtorch.experiment import Experiment, describe_summary, make_config
from dgtorch.run_folder import RunFolderError
from dgtorch.settings import add_setting_arguments, count, flag_name, settings_from_args
from dgtorch.variants import PAPER_VARIANTS, SAMPLED, VARIANTS
from studies.reproduction.reproduce import PROTOCOLS, contact_model_setup, describe_protocols, reproduce
from tasks import TASK_NAMES, task_from_config, task_on_cores
from tasks.hexapod.contact import CONTACT_MODELS, DEFAULT_CONTACT

REPRODUCIBLE = tuple(PROTOCOLS)

# what a run needs beyond the library (the harness extra); checked before the search starts
HARNESS_NEEDS = {"tensorboard": "TensorBoard output", "matplotlib": "the container figure"}
COMPARE_NEEDS = {"scipy": "the comparison's rank-sum tests"}


def parser() -> argparse.ArgumentParser:
    """The command line: the experiment settings' flags (``dgtorch.settings``) with this
    program's own (threads, output, resume, task options) among them."""
    p = argparse.ArgumentParser(
        description="Deep-Grid MAP-Elites and its comparison variants on the paper's noisy tasks.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=variants_epilog() + "\nCounts accept scientific notation: --evals 2e7.")
    run = p.add_argument_group("experiment")
    add_setting_arguments(run, "experiment", choices={"task": TASK_NAMES}, help_extra={
        "algo": "or all (the paper's six, one after the other, then compared)"})
    run.add_argument("--threads", type=count, default=1,
                     help="torch intra-op CPU threads (default: 1, fastest for the paper's batches of "
                          "100; more can pay for large batches)")
    run.add_argument("--logdir", type=Path, help="output folder (default: runs/TASK_ALGO_TIME)")
    run.add_argument("--reproduce", choices=(*REPRODUCIBLE, "all"), metavar="TASK",
                     help="the paper's comparison on TASK (rastrigin, arm, hexapod or all): every variant at "
                          "the paper's protocol into runs/reproduction/ (finished runs are skipped, interrupted "
                          "ones resumed), then figures, table and claims in studies/reproduction/results/; --evals, "
                          "--replications, --metrics-every, --n-repeat override the protocol (other settings and task "
                          "flags are refused); with "
                          "--hexapod-contact M, the hexapod's under contact model M into runs/reproduction-M/ and "
                          f"studies/reproduction/results-M/. Protocols: {describe_protocols()}")
    run.add_argument("--replication-batch", type=count, metavar="K",
                     help="with --reproduce: split each variant's replications into runs of K (seeds 0, 1, ...), "
                          "so that --sweep ray spreads them over more cores; results are merged per variant")
    run.add_argument("--report-only", action="store_true",
                     help="with --reproduce: only redraw the report from the results collected so far")
    run.add_argument("--resume", type=Path, metavar="PATH",
                     help="continue the run saved in PATH (a run folder or its checkpoint.pt); "
                          "--evals may raise its budget, settings that shape the search must match")
    add_setting_arguments(p.add_argument_group("algorithm (defaults follow the reference code)"), "algorithm")
    out = p.add_argument_group("metrics and output")
    add_setting_arguments(out, "output")
    out.add_argument("--quiet", action="store_true", help="no progress bar")

    ray = p.add_argument_group('Ray: evaluation and sweeps (pip install -e ".[ray]"; docs/ray.md)')
    ray.add_argument("--evaluator", choices=("local", "ray"), default="local",
                     help="evaluate in this process, or split each batch over Ray actors (the same run, bit for "
                          "bit; default: local)")
    ray.add_argument("--sweep", choices=("local", "ray"), default="local",
                     help="--algo all and --reproduce: run their runs here, one after the other, or send them "
                          "to Ray as tasks of one CPU each, all at once (each writes its folder as here; a run "
                          "whose worker dies resumes from its checkpoint; default: local)")
    ray.add_argument("--ray-address", metavar="ADDRESS",
                     help="--evaluator ray or --sweep ray: the cluster to join, host:port (default: a local "
                          "instance of this machine's cores on "
                          "127.0.0.1; Ray has no authentication worth the name: keep a cluster's ports on a "
                          "trusted network)")
    ray.add_argument("--ray-actors", type=int, metavar="N",
                     help="--evaluator ray: actors (default: the cluster's CPUs)")

    tasks = p.add_argument_group("task options")
    tasks.add_argument("--compile-fk", action="store_true",
                       help="arm: evaluate the pytorch-kinematics chain through torch.compile (faster, "
                            "needs a C++ compiler, compiles for a few seconds at start)")
    tasks.add_argument("--urdf", type=Path, help="arm: illuminate this serial-chain URDF instead of the paper's arm")
    tasks.add_argument("--end-link", help="arm: the URDF link whose planar position is the descriptor")
    tasks.add_argument("--uqd-noise", metavar="TYPE",
                       help="uqd-arm: the UQD benchmark's noise (gaussian_fit, gaussian_desc, multi_modal_fit, "
                            "multi_modal_desc, selected_gaussian_params, gaussian_desc_bi_variance, "
                            "gaussian_desc_fitprop_variance; default gaussian_fit)")
    tasks.add_argument("--hexapod-backend", choices=("torch", "native", "dart"),
                       help="hexapod simulator: the batched torch approximation, the same model as native C "
                            "on the CPU (fastest on a CPU), or DART (default: native on a CPU where it builds, "
                            "torch on a GPU, with --hexapod-compile or without a C compiler)")
    tasks.add_argument("--workers", type=int,
                       help="hexapod: simulator worker processes, one torch thread each (DART default: "
                            "all CPU cores; torch default: 0, i.e. in this process with --threads threads; "
                            "on a CPU, --workers 2 beats --threads 2 for batches of 1000 and more); "
                            "native backend: its threads (default: all CPU cores)")
    tasks.add_argument("--hexapod-contact", choices=tuple(CONTACT_MODELS),
                       help="hexapod, torch and native backends: the contact model (default dart-pivoting: DART's "
                            "friction rule, 10 sweeps then an exact solve, the closest to DART; coulomb: the first "
                            "model, effective mu 0.6, 6 sweeps, the meaning of runs made before this option; dart: "
                            "25 sweeps; dart-converged: 100 sweeps; docs/hexapod.md)")
    tasks.add_argument("--hexapod-compile", action="store_true",
                       help="hexapod, torch backend: run the time step through torch.compile (faster, "
                            "needs a C++ compiler; compiles for ~2 min the first time, ~20 s from the cache)")
    return p


def variants_epilog() -> str:
    """Every variant with its cell depth and mutation rate, from the variant table."""
    shown = [f"{name} ({spec.depth}, {spec.mutation_rate:g})" for name, spec in VARIANTS.items()]
    shown += [f"{name}-N ({spec.depth}, {spec.mutation_rate:g}" + (f"; N = {default})" if default else ")")
              for name, (spec, default) in SAMPLED.items()]
    return f"Variants (cell depth, mutation rate): {', '.join(shown)}; docs/variants.md."


# the task options' flags (argparse destination: flag), by the task they apply to
TASK_FLAGS = {
    "uqd-arm": {"uqd_noise": "--uqd-noise"},
    "arm": {"compile_fk": "--compile-fk", "urdf": "--urdf", "end_link": "--end-link"},
    "hexapod": {"hexapod_backend": "--hexapod-backend", "workers": "--workers", "hexapod_contact": "--hexapod-contact",
                "hexapod_compile": "--hexapod-compile"},
}


def given_task_flags(args, task: str) -> list[str]:
    """The flags of ``task``'s options given on the command line."""
    return [flag for name, flag in TASK_FLAGS[task].items() if getattr(args, name) not in (None, False)]


def task_config(args) -> dict | None:
    """The task's settings from the command line (None: none given, keep the default)."""
    given = {task: given_task_flags(args, task) for task in TASK_FLAGS}
    if args.task is None and not any(given.values()):
        return None
    name = args.task or "rastrigin"
    for task, flags in given.items():
        if flags and name != task:
            *others, last = TASK_FLAGS[task].values()
            listed = f"{', '.join(others)} and {last} apply" if others else f"{last} applies"
            raise ValueError(f"{listed} to --task {task} only")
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
    if name == "uqd-arm":
        config["noise"] = args.uqd_noise or "gaussian_fit"
    if name == "hexapod":
        config["backend"] = args.hexapod_backend or default_hexapod_backend(args)
        if args.workers is not None:
            if args.workers < 0:
                raise ValueError(f"--workers must be >= 0, got {args.workers}")
            config["workers"] = args.workers
        if args.hexapod_compile:
            if config["backend"] != "torch":
                raise ValueError("--hexapod-compile applies to the torch backend only")
            config["compile"] = True
        if config["backend"] == "dart":
            if args.hexapod_contact is not None:
                raise ValueError("--hexapod-contact applies to the torch and native backends only")
        else:  # the name goes into the run's config (a name never changes meaning): a resumed run keeps it
            config["contact"] = args.hexapod_contact or DEFAULT_CONTACT
    return config


def default_hexapod_backend(args) -> str:
    """The hexapod's simulator when none is named: the native C step on a CPU where it
    builds, the batched torch step on a GPU, with --hexapod-compile or without a compiler;
    says which it picked and why."""
    device = args.device or "cpu"
    if args.hexapod_compile or not device.startswith("cpu"):
        backend, why = "torch", "--hexapod-compile" if args.hexapod_compile else f"the batched step on {device}"
    else:
        from tasks.hexapod.native_sim import library

        try:
            library()
            backend, why = "native", "the C step, fastest on a CPU"
        except RuntimeError as error:
            backend, why = "torch", f"the native step cannot be built here: {error}"
    print(f"hexapod backend: {backend} ({why}; --hexapod-backend torch|native|dart to choose)", file=sys.stderr)
    return backend


def build_task(config: dict):
    return task_from_config(config)


def task_builder(args):
    """``build_task``, or with ``--evaluator ray`` one that wraps the task in a ``RayTask``
    (each actor builds the task from its config; the run's config is unchanged)."""
    if args.evaluator != "ray":
        return build_task

    def build_ray_task(config: dict):
        from dgtorch.distributed import RayTask

        # one core per actor
        return RayTask(functools.partial(task_on_cores, config, cores=1), args.ray_actors, address=args.ray_address)

    return build_ray_task


def check_ray_flags(args, comparing: bool) -> str | None:
    """Why the Ray flags do not fit together, or None."""
    if args.evaluator == "ray" and comparing:
        return ("--evaluator ray splits one run's batches; --algo all and --reproduce send whole runs to Ray "
                "with --sweep ray")
    if args.sweep == "ray" and not comparing:
        return "--sweep ray goes with --algo all or --reproduce (one run: --evaluator ray)"
    if args.ray_address is not None and args.evaluator != "ray" and args.sweep != "ray":
        return "--ray-address goes with --evaluator ray or --sweep ray"
    if args.ray_actors is not None and args.evaluator != "ray":
        return "--ray-actors goes with --evaluator ray"
    return None


# what a user's mistake (or a machine's limit) raises while a run is set up: one error line
SETUP_ERRORS = (ValueError, TypeError, CheckpointError, RunFolderError, ImportError, ConnectionError,
                RayEvaluationError, MemoryError, OSError)


# the settings --reproduce takes from the command line (the protocol's own overrides)
PROTOCOL_OVERRIDES = ("evals", "replications", "metrics_every", "n_repeat")


def reproduce_flag_error(args) -> str | None:
    """Why flags given with ``--reproduce`` would be ignored (the protocol fixes the task,
    the variants and their settings), or None."""
    ignored = [flag_name(name) for name in settings_from_args(args) if name not in PROTOCOL_OVERRIDES]
    ignored += [flag for task in TASK_FLAGS for flag in given_task_flags(args, task) if flag != "--hexapod-contact"]
    ignored += [flag for flag, value in (("--logdir", args.logdir), ("--resume", args.resume)) if value is not None]
    if not ignored:
        return None
    return (f"--reproduce runs the paper's protocol and would ignore {', '.join(ignored)}; it takes "
            f"{', '.join(flag_name(name) for name in PROTOCOL_OVERRIDES)}, --replication-batch, --report-only, "
            "--hexapod-contact and the Ray flags")


def missing_extra(needs: dict[str, str]) -> str | None:
    """An error message naming the harness extra if a package of ``needs`` is missing."""
    missing = [f"{name} ({purpose})" for name, purpose in needs.items() if importlib.util.find_spec(name) is None]
    if not missing:
        return None
    return (f"train.py needs {', '.join(missing)}, not installed: pip install -e \".[harness]\" "
            f"(or pip install \"dgtorch[harness]\")")


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    comparing = args.algo == "all" or args.reproduce is not None
    error = missing_extra({**HARNESS_NEEDS, **(COMPARE_NEEDS if comparing else {})})
    if error is not None:
        print(f"error: {error}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(args.threads)
    error = check_ray_flags(args, comparing)
    if error is not None:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.reproduce is not None:
        error = reproduce_flag_error(args)
        if error is not None:
            print(f"error: {error}", file=sys.stderr)
            return 2
        tasks = list(PROTOCOLS) if args.reproduce == "all" else [args.reproduce]
        overrides = {name: getattr(args, name) for name in (*PROTOCOL_OVERRIDES, "replication_batch")}
        folders = {}
        if args.hexapod_contact is not None:
            if args.reproduce != "hexapod":
                print("error: --hexapod-contact goes with --reproduce hexapod", file=sys.stderr)
                return 2
            contact_overrides, folders["root"], folders["results"] = contact_model_setup(args.hexapod_contact)
            overrides.update(contact_overrides)
        return reproduce(tasks, overrides, report_only=args.report_only, quiet=args.quiet, on=args.sweep,
                         address=args.ray_address, **folders)
    if args.report_only or args.replication_batch is not None:
        print("error: --report-only and --replication-batch go with --reproduce", file=sys.stderr)
        return 2
    settings = settings_from_args(args)  # only the flags given: a resumed run keeps the rest
    if args.algo == "all":
        return compare_all(args, settings)
    try:
        builder = task_builder(args)
        task = task_config(args)
        if task is not None:
            settings["task"] = task
        if args.resume is not None:
            experiment = Experiment.resume(args.resume, builder, overrides=settings, logdir=args.logdir)
            for note in experiment.resume_notes:
                print(f"warning: {note}; resuming from the previous checkpoint", file=sys.stderr)
            print(f"resuming {args.resume} at {experiment.loop.evaluations.min().item():,} evaluations",
                  file=sys.stderr)
        else:
            experiment = new_experiment(settings, args.logdir, build=builder)
    except SETUP_ERRORS as error:
        print(f"error: {one_line(error)}", file=sys.stderr)
        return 2
    return run_experiment(experiment, args.quiet)


def one_line(error: BaseException) -> str:
    """An exception as one line of text (an OSError with its file, others as they say)."""
    if isinstance(error, OSError) and error.filename is not None and error.strerror:
        return f"{error.filename}: {error.strerror}"
    return " ".join(str(error).split()) or type(error).__name__


def new_experiment(settings: dict, logdir: Path | None, build=build_task) -> Experiment:
    config = make_config(**settings)
    logdir = logdir or Path("runs") / f"{config['task']['name']}_{config['algo']}_{time.strftime('%Y%m%d-%H%M%S')}"
    return Experiment(config, build(config["task"]), logdir)


def run_experiment(experiment: Experiment, quiet: bool) -> int:
    config = experiment.config
    print(f"{config['algo']} on {config['task']['name']}: {config['evals']:,} evaluations x "
          f"{config['replications']} replication(s) on {config['device']}, seed {config['seed']}; "
          f"output in {experiment.logdir}", file=sys.stderr)
    task = config["task"]
    if task["name"] == "uqd-arm" and (config["fitness_noise"] or config["descriptor_noise"]):
        print("hint: the uqd-arm tasks carry the UQD benchmark's own noise; run them as published with "
              "--fitness-noise 0 --descriptor-noise 0 (docs/variants.md)", file=sys.stderr)
    if (task["name"] == "hexapod" and task.get("backend", "torch") == "torch" and config["device"] == "cpu"
            and not task.get("compile") and not task.get("workers")):
        print("hint: on a CPU, --hexapod-backend native (the same model in C) simulates the hexapod "
              "much faster (docs/hexapod.md)", file=sys.stderr)
    try:
        summary = experiment.run(progress=not quiet)
    except (RunFolderError, MemoryError) as error:
        print(f"error: {one_line(error)}", file=sys.stderr)
        return 2
    except OSError as error:  # a full disk, a folder made read-only: the last checkpoint is whole
        then = (f"its last checkpoint is intact: fix that, then python train.py --resume {experiment.logdir}"
                if experiment.checkpoint_path.exists() else "no checkpoint was written yet: fix that, then run "
                "the same command again")
        print(f"error: cannot write the run's files ({one_line(error)}); {then}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as stop:
        print(f"\n{stop or 'interrupted'}: resume with  python train.py --resume {experiment.logdir}", file=sys.stderr)
        return 130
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
    """Run the paper's six variants with the same settings into LOGDIR/VARIANT (here or, with
    ``--sweep ray``, as Ray tasks), then compare. Run again with the same ``--logdir``, it
    skips the finished runs and resumes the interrupted ones."""
    from dgtorch.report import load_run, plot_curves, summary_table
    from dgtorch.sweep import SweepError, SweepRun, run_sweep

    if args.resume is not None:
        print("error: --algo all resumes by itself: run it again with the same --logdir", file=sys.stderr)
        return 2
    try:
        task = task_config(args)
        if task is not None:
            settings["task"] = task
        base = args.logdir or Path("runs") / f"compare_{(task or {'name': 'rastrigin'})['name']}_" \
                                              f"{time.strftime('%Y%m%d-%H%M%S')}"
        runs = [SweepRun(algo, base / algo, make_config(**{**settings, "algo": algo})) for algo in PAPER_VARIANTS]
        build = functools.partial(task_on_cores, cores=1) if args.sweep == "ray" else build_task
        run_sweep(runs, build, on=args.sweep, address=args.ray_address, progress=not args.quiet)
    except (SweepError, *SETUP_ERRORS) as error:
        print(f"error: {one_line(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:
        print(f"{stop}\nresume with the same command and --logdir {base}", file=sys.stderr)
        return 130
    loaded = [load_run(run.folder) for run in runs]
    print(summary_table(loaded, "deep-grid"))
    plot = plot_curves(loaded, base / "comparison.png", title=f"{loaded[0]['task']}: median and quartiles")
    print(f"curves: {plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
