"""The paper's comparison, reproduced: every variant of a task at the paper's protocol,
then its figures, its table and its claims checked.

    python train.py --reproduce rastrigin              # runs, then the report
    python train.py --reproduce all --report-only      # redraw from docs/reproduction/

Runs go to ``runs/reproduction/TASK/VARIANT`` (a finished run is skipped, an interrupted
one resumed from its checkpoint); each finished run's ``metrics.json``, ``config.json``,
``summary.json`` and ``containers.npz`` are copied to ``docs/reproduction/TASK/VARIANT``,
from which the report is drawn: ``figure3.png`` (the paper's Fig. 3), ``containers_TASK.png``
(its Figs. 2 and 4), ``results.md`` (table and claims).
"""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

from dgtorch.checkpoint import CheckpointError
from dgtorch.experiment import Experiment, describe_summary, make_config
from dgtorch.report import load_run
from dgtorch.variants import PAPER_VARIANTS
from tasks import task_from_config

RUNS = Path("runs/reproduction")
RESULTS = Path("docs/reproduction")


@dataclass(frozen=True)
class Protocol:
    """One task's runs: ``evals`` per replication, ``replications``, a metric point every
    ``metrics_every`` evaluations with ``n_repeat`` re-evaluations per cell."""

    task: str
    evals: int
    replications: int
    metrics_every: int
    n_repeat: int = 50
    task_options: dict = field(default_factory=dict)
    paper: str = ""  # the paper's protocol, where ours departs from it
    cost: str = ""  # what it takes on this project's 2-core CPU

    def config(self, variant: str) -> dict:
        return make_config(task={"name": self.task, **self.task_options}, algo=variant, evals=self.evals,
                           replications=self.replications, metrics_every=self.metrics_every,
                           n_repeat=self.n_repeat, seed=0)


PROTOCOLS = {
    "rastrigin": Protocol("rastrigin", 20_000_000, 50, 400_000,
                          cost="about 1.5 h for the six variants, adaptive-drift 38 min of it"),
    "arm": Protocol("arm", 20_000_000, 10, 400_000, paper="50 replications",
                    cost="about 35 min per variant, 3.5-4 h in all"),
    "hexapod": Protocol("hexapod", 1_000_000, 5, 250_000, task_options={"backend": "native"},
                        paper="5e6 evaluations x 10 replications, projected at ~3 days on this CPU",
                        cost="projected 4-5 h (native backend, ~2500 evals/s)"),
}


def describe_protocols() -> str:
    """The protocols, for ``--help``."""
    lines = []
    for name, p in PROTOCOLS.items():
        text = f"{name}: {p.evals:.0e} evaluations x {p.replications} replications, metrics every {p.metrics_every:.0e}"
        text += f" ({p.cost}" + (f"; the paper: {p.paper})" if p.paper else ")")
        lines.append(text)
    return "; ".join(lines)


# ------------------------------------------------------------------------------ runs
def run_variant(protocol: Protocol, variant: str, root: Path = RUNS, quiet: bool = False) -> Path:
    """Run (or skip, or resume) one variant's run of ``protocol``; returns its folder."""
    folder = root / protocol.task / variant
    config = protocol.config(variant)
    summary = folder / "summary.json"
    if summary.exists() and json.loads(summary.read_text()).get("status") == "finished":
        saved = json.loads((folder / "config.json").read_text())
        if all(saved.get(k) == config[k] for k in ("evals", "replications", "metrics_every", "n_repeat")):
            print(f"{protocol.task}/{variant}: finished earlier, skipped", file=sys.stderr)
            return folder
    if (folder / "checkpoint.pt").exists():
        experiment = Experiment.resume(folder, task_from_config, overrides={"evals": config["evals"]})
    else:
        experiment = Experiment(config, task_from_config(config["task"]), folder)
    print(f"{protocol.task}/{variant}: {config['evals']:,} evaluations x {config['replications']} "
          f"replications into {folder}", file=sys.stderr)
    try:
        result = experiment.run(progress=not quiet)
    finally:
        close = getattr(experiment.task, "close", None)
        if close is not None:
            close()
    print(describe_summary(result), file=sys.stderr)
    if result["status"] != "finished":
        raise KeyboardInterrupt(f"{folder} stopped ({result['status']}): run the command again to resume")
    return folder


def collect(task: str, root: Path = RUNS, results: Path = RESULTS) -> None:
    """Copy each finished run's small files of ``task`` into ``results/TASK/VARIANT``."""
    for variant in PAPER_VARIANTS:
        folder = root / task / variant
        summary = folder / "summary.json"
        if not summary.exists() or json.loads(summary.read_text()).get("status") != "finished":
            continue
        target = results / task / variant
        target.mkdir(parents=True, exist_ok=True)
        for name in ("metrics.json", "config.json", "summary.json", "containers.npz"):
            if (folder / name).exists():
                shutil.copy2(folder / name, target / name)


def load_results(task: str, results: Path = RESULTS) -> dict[str, dict]:
    """The runs of ``task`` in ``results``, by variant (in the paper's order), each with its
    summary (wall times) beside its metric points."""
    runs = {}
    for variant in PAPER_VARIANTS:
        folder = results / task / variant
        if (folder / "metrics.json").exists():
            run = load_run(folder)
            run["summary"] = json.loads((folder / "summary.json").read_text()) if (folder / "summary.json").exists() else {}
            runs[variant] = run
    return runs


def reproduce(tasks: list[str], overrides: dict | None = None, report_only: bool = False, quiet: bool = False,
              root: Path = RUNS, results: Path = RESULTS) -> int:
    """Run every variant of each task (unless ``report_only``), collect the results and
    write the report; returns a process exit code."""
    from tasks.reproduction_report import write_report

    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    for task in tasks:
        protocol = replace(PROTOCOLS[task], **overrides)
        if not report_only:
            for variant in PAPER_VARIANTS:
                try:
                    run_variant(protocol, variant, root, quiet)
                except (ValueError, CheckpointError, ImportError) as error:
                    print(f"error: {task}/{variant}: {error}", file=sys.stderr)
                    return 2
                except KeyboardInterrupt as stop:
                    print(stop, file=sys.stderr)
                    return 130
        collect(task, root, results)
    report = write_report({task: load_results(task, results) for task in PROTOCOLS}, results)
    print(report)
    return 0


__all__ = ["PROTOCOLS", "Protocol", "collect", "describe_protocols", "load_results", "reproduce", "run_variant"]
