"""Sweeps: many whole runs (task x variant x replication batch), each into its own folder,
one after the other in this process or as Ray tasks on a local instance or a cluster.

    runs = [SweepRun("arm/map-elites", Path("runs/arm/map-elites"), config), ...]
    summaries = run_sweep(runs, build_task)                    # here, one after the other
    summaries = run_sweep(runs, build_task, on="ray")          # Ray tasks, one CPU each

Every run goes through ``run_or_resume``: a finished run with the same budget is skipped, an
interrupted one continues from its checkpoint, a new one starts. So a sweep that is stopped
(or whose node dies) is finished by running it again, and a Ray task that Ray retries after
its worker died resumes from the run's last checkpoint instead of starting over. Each run
writes its folder as a single run does (TensorBoard events, ``config.json``,
``checkpoint.pt``, ``metrics.json``, ``summary.json``).

On Ray, ``build_task`` (a module-level function or a ``functools.partial`` of one) is pickled
to the workers, and each run's folder is written where the worker runs: on one machine, or
a cluster with a shared filesystem, that is the folder itself. Without one, the run's small
result files (``RESULT_FILES``) come back with its summary and are written into the folder
here, so reports can be drawn; its checkpoint stays on the node that ran it.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Callable

from dgtorch.checkpoint import CheckpointError
from dgtorch.experiment import DEFAULTS, Experiment, describe_summary
from dgtorch.task import describe_callable

if TYPE_CHECKING:
    from dgtorch.interfaces import Task

__all__ = ["PROTOCOL_KEYS", "RESULT_FILES", "SweepError", "SweepRun", "run_or_resume", "run_sweep"]

RESULT_FILES = ("metrics.json", "config.json", "summary.json", "containers.npz")
# A finished run is skipped when it was made with the same values of these settings.
PROTOCOL_KEYS = ("evals", "replications", "metrics_every", "n_repeat", "uqd_reevals")
TASK_RETRIES = 3  # Ray re-runs of a run whose worker died; each resumes from the checkpoint


class SweepError(RuntimeError):
    """Some runs of a sweep failed; ``failures`` maps each one's name to its error text, and
    ``summaries`` holds the runs that finished."""

    def __init__(self, failures: dict[str, str], summaries: dict[str, dict]):
        self.failures, self.summaries = failures, summaries
        listed = "; ".join(f"{name}: {error}" for name, error in failures.items())
        super().__init__(f"{len(failures)} of {len(failures) + len(summaries)} runs failed: {listed}")


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: a ``name`` for messages, the ``folder`` it writes and its
    ``config`` (``dgtorch.experiment.make_config``)."""

    name: str
    folder: Path
    config: dict


def _finished_summary(run: SweepRun) -> dict | None:
    """The summary of ``run``'s folder when it holds a finished run of the same protocol."""
    summary_path, config_path = run.folder / "summary.json", run.folder / "config.json"
    if not (summary_path.exists() and config_path.exists()):
        return None
    summary = json.loads(summary_path.read_text())
    saved = json.loads(config_path.read_text())
    # a setting newer than the run's config.json was at its default when the run was made
    if summary.get("status") == "finished" and all(saved.get(k, DEFAULTS.get(k)) == run.config.get(k, DEFAULTS.get(k))
                                                   for k in PROTOCOL_KEYS):
        return summary
    return None


def run_or_resume(run: SweepRun, build_task: Callable[[dict], Task], progress: bool = True,
                  log: Callable[[str], object] | None = None) -> dict:
    """Skip ``run`` if its folder holds it finished, continue it from its checkpoint if one
    is there (raising the budget to ``run.config["evals"]``), else start it; returns its
    summary (``status`` "finished", "interrupted" or "stopped").

    Args:
        build_task: ``build_task(task_config)`` -> the task (``config["task"]``).
        progress: show the run's progress line.
        log: where the one-line notes go (default: stderr).

    Raises:
        CheckpointError: the folder's checkpoint cannot be continued with ``run.config``.
    """
    say = log or (lambda text: print(text, file=sys.stderr))
    summary = _finished_summary(run)
    if summary is not None:
        say(f"{run.name}: finished earlier, skipped")
        return summary
    config = run.config
    if (run.folder / "checkpoint.pt").exists():
        experiment = Experiment.resume(run.folder, build_task, overrides={"evals": config["evals"]})
        say(f"{run.name}: resuming {run.folder} at {int(experiment.loop.evaluations.min()):,} evaluations")
    else:
        experiment = Experiment(config, build_task(config["task"]), run.folder)
        say(f"{run.name}: {config['evals']:,} evaluations x {config['replications']} replications into {run.folder}")
    try:
        return experiment.run(progress=progress)
    finally:
        close = getattr(experiment.task, "close", None)  # e.g. a hexapod's worker pool
        if close is not None:
            close()


def _run_in_worker(run: SweepRun, build_task: Callable[[dict], Task], threads: int) -> tuple[dict, dict[str, bytes]]:
    """A Ray task's body: ``run_or_resume`` with ``threads`` torch threads; returns the
    summary and the run's result files (for a driver that does not share the filesystem)."""
    import torch

    torch.set_num_threads(threads)
    summary = run_or_resume(run, build_task, progress=False, log=lambda text: None)
    files = {name: (run.folder / name).read_bytes() for name in RESULT_FILES if (run.folder / name).exists()}
    return summary, files


def run_sweep(runs: list[SweepRun], build_task: Callable[[dict], Task], *, on: str = "local",
              address: str | None = None, cpus_per_run: int = 1, progress: bool = True,
              log: Callable[[str], object] | None = None) -> dict[str, dict]:
    """Run every run of ``runs`` (see ``run_or_resume``); returns the summaries by name.

    Args:
        on: ``"local"``: one after the other in this process. ``"ray"``: each as a Ray task
            of ``cpus_per_run`` CPUs (and as many torch threads), all submitted at once, on
            the Ray at ``address`` (``dgtorch.distributed.connect``: none means a local
            instance of this machine's cores, on 127.0.0.1 only).
        progress: local runs show their progress line; Ray runs report when each ends.

    Raises:
        SweepError: some runs failed (the others completed; their summaries are in it).
        KeyboardInterrupt: a local run was interrupted (it checkpointed), or the sweep was
            stopped on Ray (its runs were cancelled; each resumes from its last checkpoint).
        TypeError: ``build_task`` cannot be sent to Ray workers.
    """
    say = log or (lambda text: print(text, file=sys.stderr))
    names = [run.name for run in runs]
    if len(set(names)) != len(names):
        raise ValueError(f"sweep runs need distinct names, got {names}")
    if on == "local":
        return _run_here(runs, build_task, progress, say)
    if on != "ray":
        raise ValueError(f"a sweep runs on 'local' or 'ray', got {on!r}")
    if int(cpus_per_run) < 1:
        raise ValueError(f"cpus_per_run must be >= 1, got {cpus_per_run}")
    return _run_on_ray(runs, build_task, address, int(cpus_per_run), say)


def _run_here(runs: list[SweepRun], build_task: Callable[[dict], Task], progress: bool,
              say: Callable[[str], object]) -> dict[str, dict]:
    summaries, failures = {}, {}
    for run in runs:
        try:
            summary = run_or_resume(run, build_task, progress=progress, log=say)
        except (ValueError, TypeError, CheckpointError, ImportError) as error:
            failures[run.name] = f"{type(error).__name__}: {error}"
            say(f"error: {run.name}: {error}")
            continue
        if summary["status"] != "finished":
            raise KeyboardInterrupt(f"{run.folder} stopped ({summary['status']}): run the sweep again to resume")
        say(describe_summary(summary))
        summaries[run.name] = summary
    if failures:
        raise SweepError(failures, summaries)
    return summaries


def _run_on_ray(runs: list[SweepRun], build_task: Callable[[dict], Task], address: str | None, cpus: int,
                say: Callable[[str], object]) -> dict[str, dict]:
    from dgtorch.distributed import connect, disconnect, import_ray

    ray = import_ray()
    try:
        ray.cloudpickle.dumps(build_task)
    except Exception as error:  # noqa: BLE001 (cloudpickle raises many kinds)
        raise TypeError(f"build_task ({describe_callable(build_task)}) cannot be sent to Ray workers: "
                        f"{type(error).__name__}: {error}") from error
    started = connect(address)
    try:
        remote = ray.remote(num_cpus=cpus, max_retries=TASK_RETRIES, retry_exceptions=False)(_run_in_worker)
        pending = {remote.remote(_absolute(run), build_task, cpus): run for run in runs}
        say(f"sweep: {len(runs)} runs sent to Ray ({cpus} CPU each; {ray.cluster_resources().get('CPU', 0):g} "
            f"CPUs in the cluster)")
        return _collect(ray, pending, say)
    finally:
        if started:
            disconnect()


def _absolute(run: SweepRun) -> SweepRun:
    return SweepRun(run.name, run.folder.resolve(), run.config)


def _collect(ray: ModuleType, pending: dict, say: Callable[[str], object]) -> dict[str, dict]:
    """Wait for the Ray runs in ``pending`` (object ref -> run); write back result files a
    worker without our filesystem made; cancel the rest on KeyboardInterrupt."""
    summaries, failures, total, start = {}, {}, len(pending), time.perf_counter()
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            run = pending.pop(ready[0])
            try:
                summary, files = ray.get(ready[0])
            except Exception as error:  # noqa: BLE001 (a RayTaskError wraps the run's own error)
                failures[run.name] = f"{type(error).__name__}: {error}"
                say(f"error: {run.name}: {error}")
                continue
            _write_back(run.folder, files)
            summaries[run.name] = summary
            say(f"sweep: {run.name} {summary['status']} ({len(summaries) + len(failures)} of {total} done, "
                f"{time.perf_counter() - start:.0f} s)\n{describe_summary(summary)}")
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise KeyboardInterrupt(f"sweep stopped: {len(pending)} runs cancelled; run it again to resume them "
                                f"from their checkpoints") from None
    if failures:
        raise SweepError(failures, summaries)
    unfinished = [name for name, s in summaries.items() if s["status"] != "finished"]
    if unfinished:
        raise KeyboardInterrupt(f"runs stopped before their budget: {unfinished}; run the sweep again to resume")
    return summaries


def _write_back(folder: Path, files: dict[str, bytes]) -> None:
    """Write the result files a worker sent unless the folder has them (a shared filesystem)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        path = folder / name
        if not path.exists() or path.read_bytes() != data:
            tmp = path.with_name(f".{name}.tmp")
            tmp.write_bytes(data)
            tmp.replace(path)
