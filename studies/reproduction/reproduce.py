"""The paper's comparison, reproduced: every variant of a task at the paper's protocol,
then its figures, its table and its claims checked.

    python train.py --reproduce rastrigin              # runs, then the report
    python train.py --reproduce all --report-only      # redraw from studies/reproduction/results/

Runs go to ``runs/reproduction/TASK/VARIANT`` (a finished run is skipped, an interrupted
one resumed from its checkpoint); each finished run's ``metrics.json``, ``config.json``,
``summary.json`` and ``containers.npz`` are copied to ``studies/reproduction/results/TASK/VARIANT``,
from which the report is drawn: ``figure3.png`` (the paper's Fig. 3), ``containers_TASK.png``
(its Figs. 2 and 4), ``results.md`` (table and claims).
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

from dgtorch.checkpoint import CheckpointError
from dgtorch.experiment import make_config
from dgtorch.report import load_run
from dgtorch.run_folder import RunFolderError
from dgtorch.sweep import RESULT_FILES, SweepError, SweepRun, run_sweep
from dgtorch.variants import PAPER_VARIANTS
from tasks import task_from_config, task_on_cores
from tasks.hexapod.contact import DEFAULT_CONTACT

RUNS = Path("runs/reproduction")
RESULTS = Path("studies/reproduction/results")


@dataclass(frozen=True)
class Protocol:
    """One task's runs: ``evals`` per replication, ``replications``, a metric point every
    ``metrics_every`` evaluations with ``n_repeat`` re-evaluations per cell.

    ``replication_batch``: split each variant's replications into runs of at most that
    many (seeds 0, 1, ...), so that a sweep spreads them over more cores; their results are
    merged into the variant's. None: one run of all replications (seed 0)."""

    task: str
    evals: int
    replications: int
    metrics_every: int
    n_repeat: int = 50
    task_options: dict = field(default_factory=dict)
    paper: str = ""  # the paper's protocol, where ours departs from it
    paper_evals: int | None = None  # the paper's budget and replications (None: ours), for the report's caveats
    paper_replications: int | None = None
    replication_batch: int | None = None
    variants: tuple[str, ...] = PAPER_VARIANTS
    uqd_reevals: int = 0  # also the TEVC paper's metrics, with this many re-evaluations per elite

    def parts(self) -> list[int]:
        """Replications of each run of a variant (one run unless ``replication_batch``)."""
        batch = self.replication_batch or self.replications
        if batch < 1:
            raise ValueError(f"replication_batch must be >= 1, got {batch}")
        return [min(batch, self.replications - start) for start in range(0, self.replications, batch)]

    def config(self, variant: str, replications: int | None = None, seed: int = 0) -> dict:
        return make_config(task={"name": self.task, **self.task_options}, algo=variant, evals=self.evals,
                           replications=replications or self.replications, metrics_every=self.metrics_every,
                           n_repeat=self.n_repeat, seed=seed, uqd_reevals=self.uqd_reevals)


PROTOCOLS = {
    "rastrigin": Protocol("rastrigin", 20_000_000, 50, 400_000, paper_evals=20_000_000, paper_replications=50),
    "arm": Protocol("arm", 20_000_000, 10, 400_000, paper="50 replications", paper_evals=20_000_000,
                    paper_replications=50),
    "hexapod": Protocol("hexapod", 500_000, 10, 250_000, replication_batch=3,
                        task_options={"backend": "native", "contact": DEFAULT_CONTACT}, paper_evals=5_000_000,
                        paper_replications=10,
                        paper="5e6 evaluations x 10 replications; docs/ray.md projects its cost"),
}


def contact_model_setup(contact: str) -> tuple[dict, Path, Path]:
    """The hexapod protocol under the contact model ``contact`` (a key of
    ``tasks.hexapod.contact.CONTACT_MODELS``), for ``reproduce``: its overrides (the task
    options) and its runs and results folders. The default model's are ``RUNS`` and
    ``RESULTS``; another model's its own, ``runs/reproduction-CONTACT`` and
    ``studies/reproduction/results-CONTACT``, apart from the default's."""
    from tasks.hexapod.contact import CONTACT_MODELS

    if contact not in CONTACT_MODELS:
        raise ValueError(f"unknown contact model {contact!r}; choose from {list(CONTACT_MODELS)}")
    options = {**PROTOCOLS["hexapod"].task_options, "contact": contact}
    if contact == DEFAULT_CONTACT:
        return {"task_options": options}, RUNS, RESULTS
    return ({"task_options": options}, RUNS.with_name(f"{RUNS.name}-{contact}"),
            RESULTS.with_name(f"{RESULTS.name}-{contact}"))


def describe_protocols() -> str:
    """The protocols, for ``--help`` (what they cost on the machines that ran them is in
    docs/paper_reproduction.md)."""
    lines = []
    for name, p in PROTOCOLS.items():
        text = f"{name}: {p.evals:.0e} evaluations x {p.replications} replications, metrics every {p.metrics_every:.0e}"
        text += f" (the paper: {p.paper})" if p.paper else ""
        lines.append(text)
    return "; ".join(lines)


# ------------------------------------------------------------------------------ runs
def sweep_runs(protocol: Protocol, root: Path = RUNS) -> list[SweepRun]:
    """The runs of ``protocol``: per variant one into ``root/TASK/VARIANT``, or with
    ``replication_batch`` one per batch into ``root/TASK/VARIANT/part-K`` (seed K)."""
    parts = protocol.parts()
    runs = []
    for variant in protocol.variants:
        folder = root / protocol.task / variant
        if len(parts) == 1:
            runs.append(SweepRun(f"{protocol.task}/{variant}", folder, protocol.config(variant)))
            continue
        runs += [SweepRun(f"{protocol.task}/{variant}/part-{k}", folder / f"part-{k}",
                          protocol.config(variant, replications, seed=k)) for k, replications in enumerate(parts)]
    return runs


def _finished(folder: Path) -> bool:
    summary = folder / "summary.json"
    return summary.exists() and json.loads(summary.read_text()).get("status") == "finished"


def merge_parts(folders: list[Path], target: Path) -> None:
    """Write into ``target`` one variant's results from its finished part runs: metric
    points with every part's replications in part order (steps all parts reached), the
    first part's config with the total replications and the parts' seeds, the summed
    search and metric seconds, and the first part's container panels. A folder may itself
    hold merged parts (its config's ``seeds``): more replications join results already
    merged, and ``target`` may be that folder."""
    metrics = [json.loads((f / "metrics.json").read_text()) for f in folders]
    configs = [json.loads((f / "config.json").read_text()) for f in folders]
    summaries = [json.loads((f / "summary.json").read_text()) for f in folders]
    steps = set.intersection(*(set(m["points"]) for m in metrics))
    points = {step: {key: [v for m in metrics for v in m["points"][step][key]] for key in metrics[0]["points"][step]}
              for step in sorted(steps, key=int)}
    total = sum(m["replications"] for m in metrics)
    config = dict(configs[0])
    config.update(replications=total, seeds=[seed for c in configs for seed in c.get("seeds", [c["seed"]])],
                  replication_batch=configs[0].get("replication_batch", metrics[0]["replications"]))
    summary = {"status": "finished", "parts": sum(s.get("parts", 1) for s in summaries),
               "search_seconds": sum(s.get("search_seconds") or 0 for s in summaries),
               "metric_seconds": sum(s.get("metric_seconds") or 0 for s in summaries),
               "evaluations": [e for s in summaries for e in s["evaluations"]]}
    target.mkdir(parents=True, exist_ok=True)
    (target / "metrics.json").write_text(json.dumps({**metrics[0], "replications": total, "points": points},
                                                    indent=1) + "\n")
    (target / "config.json").write_text(json.dumps(config, indent=1) + "\n")
    (target / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    panels = folders[0] / "containers.npz"
    if panels.exists() and panels.resolve() != (target / "containers.npz").resolve():
        shutil.copy2(panels, target / "containers.npz")


def collect(task: str, root: Path = RUNS, results: Path = RESULTS, variants=PAPER_VARIANTS,
            parts: int = 1) -> None:
    """Copy each finished run's small files of ``task`` into ``results/TASK/VARIANT``; a
    run split into ``parts`` runs (``replication_batch``) is merged once all of
    ``part-0`` ... ``part-{parts-1}`` have finished, and left alone otherwise (a subset of
    parts must never replace the results it would be merged with)."""
    for variant in variants:
        folder, target = root / task / variant, results / task / variant
        if parts > 1:
            folders = [folder / f"part-{k}" for k in range(parts)]
            if all(_finished(part) for part in folders):
                merge_parts(folders, target)
            continue
        if not _finished(folder):
            continue
        target.mkdir(parents=True, exist_ok=True)
        for name in RESULT_FILES:
            if (folder / name).exists():
                shutil.copy2(folder / name, target / name)


def load_results(task: str, results: Path = RESULTS, variants=PAPER_VARIANTS) -> dict[str, dict]:
    """The runs of ``task`` in ``results``, by variant (in the order of ``variants``), each
    with its summary (wall times) beside its metric points."""
    runs = {}
    for variant in variants:
        folder = results / task / variant
        if (folder / "metrics.json").exists():
            run = load_run(folder)
            summary, config = folder / "summary.json", folder / "config.json"
            run["summary"] = json.loads(summary.read_text()) if summary.exists() else {}
            run["config"] = json.loads(config.read_text()) if config.exists() else {}
            runs[variant] = run
    return runs


def reproduce(tasks: list[str], overrides: dict | None = None, report_only: bool = False, quiet: bool = False,
              root: Path = RUNS, results: Path = RESULTS, on: str = "local", address: str | None = None) -> int:
    """Run every variant of each task (unless ``report_only``; skipping finished runs and
    resuming interrupted ones), collect the results and write the report; returns a process
    exit code.

    ``on="ray"`` sends the runs to Ray as a sweep (``dgtorch.sweep.run_sweep``: one CPU
    each, on a local instance or the cluster at ``address``); otherwise they run here, one
    after the other.
    """
    from studies.reproduction.report import write_report

    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    protocols = [replace(PROTOCOLS[task], **overrides) for task in tasks]
    code = 0 if report_only else run_protocols(protocols, root, on, address, quiet)
    for protocol in protocols:  # what finished is collected and reported, even after a failure
        collect(protocol.task, root, results, parts=len(protocol.parts()))
    notes = os.path.relpath(RESULTS / "adaptive_vs_reference.md", results)
    paper = {task: (p.paper_evals, p.paper_replications) for task, p in PROTOCOLS.items()}
    report = write_report({task: load_results(task, results) for task in PROTOCOLS}, results, notes, paper)
    print(report)
    return code


def run_protocols(protocols: list[Protocol], root: Path, on: str = "local", address: str | None = None,
                  quiet: bool = False) -> int:
    """Every run of ``protocols`` as one sweep (here, or on Ray with one core each); returns
    a process exit code: 0, 2 after a failed run (named), 130 when stopped."""
    runs = [run for protocol in protocols for run in sweep_runs(protocol, root)]
    try:
        run_sweep(runs, functools.partial(task_on_cores, cores=1) if on == "ray" else task_from_config,
                  on=on, address=address, progress=not quiet)
    except (SweepError, ValueError, TypeError, CheckpointError, RunFolderError, ImportError, ConnectionError,
            MemoryError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:
        print(stop, file=sys.stderr)
        return 130
    return 0


__all__ = ["PROTOCOLS", "Protocol", "collect", "describe_protocols", "load_results", "merge_parts", "reproduce",
           "run_protocols", "sweep_runs"]
