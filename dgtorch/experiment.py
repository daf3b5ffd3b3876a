"""An experiment: one variant on one task for a budget of evaluations, R replications,
with metrics, TensorBoard output, progress, checkpoints and resume.

``train.py`` is a thin command line over ``Experiment``; the settings are described in
``dgtorch.settings``. The search trajectory depends only on the settings in
``TRAJECTORY_KEYS`` (the seed among them): metrics draw from their own random
stream, so how often they (or checkpoints) are taken never changes the run, and a run
resumed from a checkpoint ends bit-identical to one that was never interrupted.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, cast

import numpy as np
import torch

from dgtorch.checkpoint import CheckpointError, LoadedCheckpoint, read_checkpoint, save_checkpoint
from dgtorch.logging import Progress, TensorBoardLog, format_count, format_duration
from dgtorch.loop import make_generator
from dgtorch.memory import check_fits, evaluation_rows_bytes
from dgtorch.metrics import (
    UQD_METRICS,
    corrected_container,
    corrected_metrics,
    elite_quality,
    estimate_cells,
    raw_metrics,
    uqd_metrics,
)
from dgtorch.plots import colourise, plot_containers, rasterise, require
from dgtorch.run_control import RunCallback, stop_requests
from dgtorch.run_folder import (
    EVENTS,
    RunFolderError,
    RunFolderLock,
    file_identity,
    remove_stale_temporaries,
    run_files,
    write_atomic,
)
from dgtorch.settings import DEFAULTS, TRAJECTORY_KEYS, Settings, make_config

if TYPE_CHECKING:
    from dgtorch.containers.base import CellContainer
    from dgtorch.interfaces import Task
    from dgtorch.metrics import CellEstimates

__all__ = ["DEFAULTS", "TRAJECTORY_KEYS", "Experiment", "Settings", "describe_summary", "make_config",
           "metric_steps"]  # the settings' names are dgtorch.settings', re-exported

METRIC_NAMES = ("correct_bd", "corrected_size", "corrected_quality", "coverage", "qd_score",
                "max_fitness", "size", "rejected", "evaluations")
DEFAULT_METRIC_POINTS = 20
ELITE_PANEL_MIX = 0x5851F42D4C957F2D  # the best-individual panel's own stream (seed ^ this)


def metric_steps(config: dict, points: int = DEFAULT_METRIC_POINTS) -> list[int]:
    """Evaluation counts at which metrics are taken: every ``metrics_every`` (default: the
    budget over ``points``), and the end."""
    budget = config["evals"]
    every = config["metrics_every"] or max(1, budget // points)
    steps = list(range(every, budget, every))
    return steps + [budget]


class Experiment:
    """Build (or restore) a run and drive it to its budget.

    Args:
        config: the settings, as a config dict (``make_config``) or a ``Settings``.
        task: a task object (see ``dgtorch.task``) matching the ``task`` setting.
        logdir: where TensorBoard events, ``config.json``, ``checkpoint.pt`` and
            ``summary.json`` go: a folder that holds no run (``dgtorch.run_folder``), or
            the run's own folder when it resumes.
        state: a checkpoint's state to continue from (see ``resume``): a state dict, or
            the ``LoadedCheckpoint`` it came in; with the latter and ``logdir`` its own
            folder, the run continues there (else ``logdir`` must hold no run).

    Raises:
        RunFolderError: a new run (no ``state``) pointed at a folder holding another run.
        MemoryError: the metrics' re-evaluations of one cell cannot fit in memory.

    While it runs, the experiment holds its folder's lock (``RunFolderLock``): a second
    process that tries to write there is refused.
    """

    def __init__(self, config: dict | Settings, task: Task, logdir: str | os.PathLike[str],
                 state: dict | LoadedCheckpoint | None = None):
        settings = config if isinstance(config, Settings) else Settings.from_config(config)
        self.settings = settings.for_task(task)  # the config records the noise the run adds
        self.config = self.settings.as_config()
        self.task = task
        self.logdir = Path(logdir)
        self.loop = self.settings.build_loop(task)
        # A task whose evaluations are costly takes fewer metric points by default: each one
        # re-evaluates every filled cell n_repeat times.
        self.steps = metric_steps(self.config, getattr(task, "metric_points", DEFAULT_METRIC_POINTS))
        self.next_metric = [0] * self.settings.replications  # per replication: index into self.steps
        self.history: dict[int, dict] = {}  # step -> {"values": {metric: [per rep]}, ...}
        self.logged_through = 0
        self.pending_images: dict[int, dict[str, torch.Tensor]] = {}
        self.search_seconds = 0.0
        self.metric_seconds = 0.0
        self.checkpoint_path = self.logdir / "checkpoint.pt"
        self.resumed = state is not None
        loaded = state if isinstance(state, LoadedCheckpoint) else None
        self.resume_notes: tuple[str, ...] = loaded.passed_over if loaded else ()  # newer checkpoints passed over
        self._lock = RunFolderLock(self.logdir)
        # the folder's run files are this run's (it resumed there or wrote there)
        self._own_folder = loaded is not None and _same_folder(loaded.path.parent, self.logdir)
        # file_identity of checkpoint.pt as this run last read or wrote it
        self._expected_checkpoint = loaded.latest_identity if loaded is not None and self._own_folder else None
        # checkpoint.pt was read whole or written by this run: worth keeping as the previous one
        self._latest_good = loaded is not None and self._own_folder and loaded.path.name == "checkpoint.pt"
        if not self._own_folder:
            self._refuse_foreign_folder()
        self._check_metric_sizes()
        if state is not None:
            self._restore(state.state if isinstance(state, LoadedCheckpoint) else state)

    # ------------------------------------------------------------ resume
    @classmethod
    def resume(cls, path: str | os.PathLike[str], task_factory: Callable[[dict], Task], overrides: dict | None = None,
               logdir: str | os.PathLike[str] | None = None) -> "Experiment":
        """Continue the run saved at ``path`` (a checkpoint file or its run folder).

        ``task_factory(task_config)`` rebuilds the task. ``overrides`` may raise the budget
        (``evals``) or change how often metrics/checkpoints are taken; any setting that
        shapes the search must match the checkpoint.
        """
        loaded = read_checkpoint(path)
        state = loaded.state
        try:
            saved = state["config"]
        except KeyError as error:
            raise CheckpointError(f"checkpoint {loaded.path} has no config") from error
        _check_budget_override(loaded.path, state, (overrides or {}).get("evals"))
        config = dict(saved)
        for key, value in (overrides or {}).items():
            if value is None:
                continue
            # a setting newer than the checkpoint was at its default when it was made
            if key in TRAJECTORY_KEYS and value != saved.get(key, DEFAULTS.get(key)):
                raise CheckpointError(f"checkpoint {path} was made with {key}={saved.get(key)!r}; "
                                      f"cannot resume it with {key}={value!r}")
            config[key] = value
        config = make_config(**config)
        folder = loaded.path.parent
        target = Path(logdir) if logdir is not None else folder
        if not _same_folder(target, folder) and run_files(target):
            raise RunFolderError(f"{target} already holds another run ({', '.join(run_files(target))}); a resumed "
                                 f"run writes into its own folder {folder}, or into a folder that holds no run")
        return cls(config, task_factory(config["task"]), target, state=loaded)

    # ------------------------------------------------------------ the folder
    def _refuse_foreign_folder(self) -> None:
        """A run not yet in its folder may start only where no run is, or (a new run) where
        only this same run's start is (its config and events, no checkpoint: it starts over)."""
        files = run_files(self.logdir)
        if files and (self.resumed or not self._restartable(files)):
            raise RunFolderError(f"{self.logdir} already holds {'another' if self.resumed else 'a'} run "
                                 f"({', '.join(files)}): resume it (python train.py --resume {self.logdir}, or "
                                 "Experiment.resume) or choose another folder")

    def _restartable(self, files: list[str]) -> bool:
        """``files`` (``run_files``) are only what this same run writes before its first
        checkpoint: its config and TensorBoard events."""
        if set(files) - {"config.json", EVENTS}:
            return False
        try:
            return json.loads((self.logdir / "config.json").read_text()) == json.loads(json.dumps(self.config))
        except (OSError, ValueError):
            return False

    def _claim_folder(self) -> None:
        """Take the folder's lock and check, under it, that the folder still holds what
        this run expects (its own files, or none); then remove a killed writer's
        temporaries. Raises RunFolderError (the lock is then released)."""
        self._lock.acquire()
        try:
            if self._own_folder:
                if file_identity(self.checkpoint_path) != self._expected_checkpoint:
                    raise RunFolderError(f"{self.checkpoint_path} changed since this run read or wrote it: another "
                                         "process wrote into the folder; resume from it again")
            else:
                self._refuse_foreign_folder()
            remove_stale_temporaries(self.logdir)
        except BaseException:
            self._lock.release()
            raise
        self._own_folder = True

    @contextlib.contextmanager
    def _folder_owned(self) -> Iterator[None]:
        """Hold the folder (``_claim_folder``) for a block, unless already held."""
        if self._lock.held:
            yield
            return
        self._claim_folder()
        try:
            yield
        finally:
            self._lock.release()

    def _check_metric_sizes(self) -> None:
        """Refuse metric re-evaluations whose one cell cannot fit in memory."""
        container = self.loop.container
        for name in ("n_repeat", "uqd_reevals"):
            rows = int(self.config.get(name) or 0)
            check_fits(evaluation_rows_bytes(rows, container.genotype_dim, container.descriptor_dim, container.dtype),
                       self.loop.device, f"re-evaluating one cell {rows:,} times ({name})",
                       f"use a smaller {name}")

    def _restore(self, state: dict) -> None:
        try:
            self.loop.load_state_dict(state["loop"])
            self.history = {int(k): v for k, v in state["history"].items()}
            self.logged_through = int(state["logged_through"])
            self.pending_images = {int(k): v for k, v in state["pending_images"].items()}
            self.search_seconds = float(state["search_seconds"])
            self.metric_seconds = float(state["metric_seconds"])
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise CheckpointError(f"checkpoint does not match this run: {error}") from error
        # Each replication's metric schedule restarts after the last step it recorded (the
        # steps change if the budget was raised).
        for r in range(len(self.next_metric)):
            recorded = [s for s, entry in self.history.items()
                        if entry["values"]["evaluations"][r] is not None]
            last = max(recorded, default=0)
            self.next_metric[r] = sum(1 for s in self.steps if s <= last)

    def state_dict(self) -> dict:
        return {
            "config": self.config,
            "loop": self.loop.state_dict(),
            "history": dict(self.history),
            "logged_through": self.logged_through,
            "pending_images": dict(self.pending_images),
            "search_seconds": self.search_seconds,
            "metric_seconds": self.metric_seconds,
        }

    def save(self) -> Path:
        """Write the checkpoint (the one it replaces kept as ``checkpoint.prev.pt``, when
        it was whole) and ``metrics.json``; returns the checkpoint's path."""
        with self._folder_owned():
            path = save_checkpoint(self.checkpoint_path, self.state_dict(), keep_previous=self._latest_good)
            self._expected_checkpoint = file_identity(path)
            self._latest_good = True
            self.write_metrics()
        return path

    def write_metrics(self) -> None:
        """``metrics.json``: every metric point written so far, one value per replication
        (what ``python -m dgtorch.report`` reads)."""
        points = {str(step): self.history[step]["values"] for step in sorted(self.history)
                  if step <= self.logged_through}
        record = {"task": self.config["task"]["name"], "algo": self.config["algo"],
                  "replications": self.config["replications"], "evals": self.config["evals"],
                  "num_cells": self.task.grid.num_cells, "points": points}
        _write_json(self.logdir / "metrics.json", record)

    # ---------------------------------------------------------- metrics
    def _due(self) -> list[int]:
        evals = self.loop.evaluations.tolist()
        return [r for r, i in enumerate(self.next_metric) if i < len(self.steps) and evals[r] >= self.steps[i]]

    def _take_metrics(self, due: list[int]) -> None:
        start = time.perf_counter()
        with torch.inference_mode(self.loop.inference_mode):  # as the search: one grad mode for compiled tasks
            self._metrics_for(due)
        self.metric_seconds += time.perf_counter() - start

    @property
    def metric_names(self) -> tuple[str, ...]:
        """The metrics recorded at each point (the TEVC paper's with ``uqd_reevals``)."""
        return METRIC_NAMES + (UQD_METRICS if self.config.get("uqd_reevals") else ())

    def _metrics_for(self, due: list[int]) -> None:
        loop, container = self.loop, cast("CellContainer", self.loop.container)  # build_loop's: num_rejected
        mask = torch.zeros(loop.num_replications, dtype=torch.bool, device=loop.device)
        mask[due] = True
        estimates = estimate_cells(container, loop.selector, loop.evaluator, self.config["n_repeat"],
                                   loop.metrics_generator, replications=mask)
        measured = {**raw_metrics(container), **corrected_metrics(container, estimates)}
        if self.config.get("uqd_reevals"):
            measured.update(uqd_metrics(container, estimate_cells(
                container, loop.selector, loop.evaluator, self.config["uqd_reevals"], loop.metrics_generator,
                replications=mask, statistic="median")))
        measured["rejected"] = container.num_rejected
        measured["evaluations"] = loop.evaluations
        values = {k: v.tolist() for k, v in measured.items()}
        panels = self._panels(estimates) if (0 in due and self.config["images"]) else None
        images = None if panels is None else {
            name: torch.from_numpy(colourise(rasterise(self.task.grid, v), *self._colour_scale()))
            for name, v in panels.items()}
        if panels is not None and values["evaluations"][0] >= self.config["evals"]:
            self._container_figure(panels, values["evaluations"][0])
        for r in due:
            evals = values["evaluations"][r]
            while self.next_metric[r] < len(self.steps) and evals >= self.steps[self.next_metric[r]]:
                step = self.steps[self.next_metric[r]]
                entry = self.history.setdefault(
                    step, {"values": {k: [None] * loop.num_replications for k in self.metric_names}})
                for k in self.metric_names:
                    entry["values"][k][r] = values[k][r]
                if images is not None and r == 0:
                    self.pending_images[step] = images
                self.next_metric[r] += 1

    def _container_figure(self, panels: dict[str, torch.Tensor], evaluations: int) -> None:
        """The paper's container figure (``containers.png``) and its panels as data
        (``containers.npz``, ``(C,)`` each) for replication 0 at the end of the run, with
        the best-individual container: each cell's best member re-evaluated ``n_repeat``
        times (``best_reevaluated``), drawn from a stream of its own so that the run's
        search and metrics are untouched."""
        generator = make_generator(int(self.config["seed"]) ^ ELITE_PANEL_MIX, self.loop.device)
        panels = {**panels, "best_reevaluated": elite_quality(self.loop.container, self.loop.evaluator,
                                                              self.config["n_repeat"], generator)}
        vmin, vmax = self._colour_scale()
        title = f"{self.task.name} / {self.config['algo']}, replication 0, {evaluations:,} evaluations"
        figure = plot_containers(self.task.grid, panels, self.logdir / "containers.png", vmin=vmin, vmax=vmax,
                                 label="normalised fitness" if vmin is not None else "fitness", title=title)
        require("matplotlib.pyplot", "plotting containers").close(figure)
        arrays: dict[str, Any] = {name: v.detach().to("cpu", torch.float32).numpy() for name, v in panels.items()}
        np.savez_compressed(self.logdir / "containers.npz", grid=json.dumps(self.task.grid.config()), **arrays)

    def _colour_scale(self) -> tuple[float | None, float | None]:
        """Pictures' colour scale: [0, 1] for normalised fitness (the paper's), else the data's."""
        return (0.0, 1.0) if getattr(self.task, "fitness_range", None) is not None else (None, None)

    def _panels(self, estimates: CellEstimates) -> dict[str, torch.Tensor]:
        """Replication 0's container views ``(C,)`` each, as in the paper's container figures:
        re-evaluated (each cell's N_repeat-sample quality, in place), corrected (cells moved to
        their re-evaluated descriptor), best (best member's stored fitness), mean (depth > 1)."""
        container = cast("CellContainer", self.loop.container)  # build_loop's: mean_fitness
        c = container.num_cells
        own = estimates.cells < c  # replication 0's cells
        reevaluated = torch.full((c,), float("nan"), dtype=estimates.quality.dtype, device=estimates.quality.device)
        reevaluated[estimates.cells[own]] = estimates.quality[own]
        panels = {"reevaluated": reevaluated, "corrected": corrected_container(container, estimates)[0],
                  "best": container.best_fitness().reshape(-1, c)[0]}
        if container.depth > 1:
            panels["mean"] = container.mean_fitness().reshape(-1, c)[0]
        return panels

    def _write_complete(self, log: TensorBoardLog) -> None:
        """Write every metric point that all replications have reached, in order."""
        for step in sorted(s for s in self.history if s > self.logged_through):
            values = self.history[step]["values"]
            if any(v is None for v in values["evaluations"]):
                return
            log.scalars(step, values)
            for name, image in self.pending_images.pop(step, {}).items():
                log.image(f"container/{name}", image.numpy(), step)
            self.logged_through = step

    # -------------------------------------------------------------- run
    def run(self, progress: bool = True, stop_after_evals: int | None = None) -> dict:
        """Run to the budget (or, for interruption rehearsals, until every replication has
        spent ``stop_after_evals``); returns the summary (also in ``summary.json``).

        The generations are ``MapElitesLoop.run``'s; metrics, checkpoints, the progress line
        and stop requests happen in its callback (``run_control.RunCallback``), between generations, so
        they never change the search. SIGINT/SIGTERM stop the run after the current
        generation with a checkpoint.
        """
        with self._folder_owned():
            return self._run(progress, stop_after_evals)

    def _run(self, progress: bool, stop_after_evals: int | None) -> dict:
        _write_json(self.logdir / "config.json", self.config)
        if self.resumed:
            purge_step: int | None = self.logged_through + 1
        else:  # a restart of the same run over its first attempt's events drops them all
            purge_step = 0 if EVENTS in run_files(self.logdir) else None
        log = TensorBoardLog(self.logdir, purge_step=purge_step)
        if not self.resumed:
            log.config(self.config)
        loop, budget, r = self.loop, self.config["evals"], self.config["replications"]
        label = f"{self.task.name}/{self.config['algo']}" + (f" x{r}" if r > 1 else "")
        bar = Progress(budget * r, label, start=int(loop.evaluations.sum()), enabled=progress)
        bar.set_clock(self.search_seconds, self.metric_seconds, int(loop.evaluations.sum()))  # the search clock's start
        limit = budget if stop_after_evals is None else min(budget, int(stop_after_evals))
        with stop_requests() as stop:
            callback = RunCallback(self, log, bar, stop)
            try:
                loop.run(limit, callback=callback)
            except BaseException:
                # The generation in flight may be half applied: keep the last good checkpoint.
                bar.close(int(loop.evaluations.sum()))
                log.close()
                raise
        if callback.interrupted:
            status = "interrupted"
        else:
            status = "finished" if int(loop.evaluations.min()) >= budget else "stopped"
        bar.close(int(loop.evaluations.sum()))
        self.save()
        log.flush()
        summary = self._summary(status)
        if status == "finished":
            log.hparams(self.config, {k: v for k, v in summary["median"].items() if v is not None})
        log.close()
        _write_json(self.logdir / "summary.json", summary)
        return summary

    def after_generation(self, log: TensorBoardLog, bar: Progress) -> None:
        """Metrics due after a generation: take them, log the complete points, show them."""
        due = self._due()
        if not due:
            return
        loop = self.loop
        counts = loop.container.flat_counts.view(loop.num_replications, -1)[due]
        filled = int((counts > 0).sum())
        bar.update(int(loop.evaluations.sum()), force=True,
                   note=f"metrics: re-evaluating {filled:,} cells x {self.config['n_repeat']}")
        self._take_metrics(due)
        self._write_complete(log)
        bar.note = self._note()

    def _note(self) -> str:
        last = max(self.history)
        values = self.history[last]["values"]
        parts = []
        for key, label in (("coverage", "cov"), ("correct_bd", "correct"), ("corrected_quality", "quality")):
            vals = [v for v in values[key] if v is not None]
            if vals:
                parts.append(f"{label} {np.median(vals):.3g}")
        return " ".join(parts)

    def _summary(self, status: str) -> dict:
        final_step = max((s for s in self.history if s <= self.logged_through), default=None)
        median = {}
        per_replication = {}
        if final_step is not None:
            values = self.history[final_step]["values"]
            for key, vals in values.items():
                finite = [v for v in vals if v is not None and math.isfinite(v)]
                median[key] = float(np.median(finite)) if finite else None
                per_replication[key] = vals
        total = int(self.loop.evaluations.sum())
        return {
            "status": status,
            "logdir": str(self.logdir),
            "checkpoint": str(self.checkpoint_path),
            "evaluations": self.loop.evaluations.tolist(),
            "generations": self.loop.generation,
            "metric_step": final_step,
            "median": median,
            "per_replication": per_replication,
            "search_seconds": self.search_seconds,
            "metric_seconds": self.metric_seconds,
            "search_evals_per_second": total / self.search_seconds if self.search_seconds > 0 else None,
        }


def describe_summary(summary: dict) -> str:
    """A few human lines about a finished (or stopped) run."""
    lines = [f"{summary['status']}: {format_count(sum(summary['evaluations']))} evaluations in "
             f"{format_duration(summary['search_seconds'])} of search "
             f"({format_count(summary['search_evals_per_second'] or 0)} evals/s) + "
             f"{format_duration(summary['metric_seconds'])} of metrics"]
    if summary["median"]:
        shown = ", ".join(f"{k} {v:.4g}" for k, v in summary["median"].items()
                          if v is not None and k not in ("evaluations",))
        lines.append(f"metrics at {format_count(summary['metric_step'])} evals (median): {shown}")
    lines.append(f"output: {summary['logdir']}  (tensorboard --logdir {summary['logdir']})")
    lines.append(f"checkpoint: {summary['checkpoint']}")
    return "\n".join(lines)


def _write_json(path: Path, data: object) -> None:
    """Write JSON atomically (``write_atomic``): readers never see half a file."""
    text = (json.dumps(data, indent=1) + "\n").encode()
    write_atomic(path, lambda handle: handle.write(text))


def _same_folder(a: Path, b: Path) -> bool:
    return Path(a).resolve() == Path(b).resolve()


def _check_budget_override(path: Path, state: dict, evals: int | None) -> None:
    """Refuse a budget below what the checkpoint's run has already spent."""
    if evals is None:
        return
    try:
        spent = int(state["loop"]["evaluations"].max())
    except (KeyError, TypeError, AttributeError, RuntimeError):
        return  # a malformed state: _restore names the problem
    if int(evals) < spent:
        raise ValueError(f"checkpoint {path} has already spent {spent:,} evaluations per replication; cannot "
                         f"resume it with evals={int(evals):,} (give at least {spent:,})")
