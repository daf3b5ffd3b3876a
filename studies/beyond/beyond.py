"""Beyond the paper: every method of dgtorch, the paper's six and the later uncertain-QD ones,
compared on one task with both methodologies' metrics (the 2020 paper's and the TEVC
paper's), their curves and Wilcoxon rank-sum tests against Deep-Grid.

    python -m studies.beyond.beyond rastrigin                 # runs, then studies/beyond/results/
    python -m studies.beyond.beyond arm --sweep ray           # the runs as Ray tasks, one core each
    python -m studies.beyond.beyond all --report-only         # redraw from studies/beyond/results/
    python -m studies.beyond.beyond arm --methods deep-grid me-ls   # only these methods' runs, then the report

Runs go to ``runs/beyond/TASK/VARIANT`` (finished ones skipped, interrupted ones resumed,
as ``train.py --reproduce``); their small files to ``studies/beyond/results/TASK/VARIANT``, from which
``studies/beyond/results/curves_TASK.png`` and ``studies/beyond/results/results.md`` are drawn.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from dgtorch.report import final_values, quartile_curves
from dgtorch.variants import BEYOND_THE_PAPER, PAPER_VARIANTS
from studies.reproduction.report import P_VALUES, final_cell, format_minutes, pyplot
from studies.reproduction.reproduce import Protocol, collect, load_results, run_protocols

RUNS = Path("runs/beyond")
RESULTS = Path("studies/beyond/results")
METHODS = (*PAPER_VARIANTS, *BEYOND_THE_PAPER)
METRICS = {"correct_bd": "correct BD (2020)", "corrected_quality": "corrected quality (2020)",
           "uqd_qd_score": "corrected QD-score (TEVC)", "uqd_coverage": "corrected coverage (TEVC)",
           "fitness_reproducibility": "fitness spread (TEVC)", "descriptor_reproducibility": "descriptor spread (TEVC)"}
PROTOCOLS = {
    # what they cost, measured: docs/variants.md ("Beyond the paper")
    "rastrigin": Protocol("rastrigin", 1_000_000, 10, 250_000, variants=METHODS, uqd_reevals=512),
    "arm": Protocol("arm", 1_000_000, 10, 250_000, variants=METHODS, uqd_reevals=512, replication_batch=5),
}


def write_report(results: dict[str, dict], out: Path) -> str:
    """Curves per task and the table of final values into ``out``; returns results.md's text."""
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# Beyond the paper: every method, both methodologies", "",
             "Made by `python -m studies.beyond.beyond TASK` (module docstring). Median [first quartile, third "
             "quartile] over replications at the last metric point. " + P_VALUES + " Spreads: lower is more "
             "reproducible; time: search and metrics, minutes of one core.", ""]
    present = {task: runs for task, runs in results.items() if runs}
    if not present:
        lines.append("No finished runs yet.")
    for task, runs in present.items():
        curves(task, runs, out / f"curves_{task}.png")
        lines += [f"## {task}", "", f"![{task}](curves_{task}.png)", "",
                  "| method | reps | " + " | ".join(METRICS.values()) + " | time (min) |",
                  "|" + "---|" * (len(METRICS) + 3)]
        reference = runs.get("deep-grid")
        for variant, run in runs.items():
            last = run["points"][max(run["points"])]
            cells = [final_cell(run, reference, metric) if metric in last and final_values(run, metric).size else "-"
                     for metric in METRICS]
            reps = len(final_values(run, "correct_bd"))
            lines.append(f"| {variant} | {reps} | " + " | ".join(cells) + f" | {format_minutes(run['summary'])} |")
        lines.append("")
    text = "\n".join(lines) + "\n"
    (out / "results.md").write_text(text)
    return text


def curves(task: str, runs: dict[str, dict], path: Path) -> Path:
    """One panel per metric: median and quartile band over replications against evaluations."""
    plt = pyplot()
    colours = {v: plt.get_cmap("tab20")(i) for i, v in enumerate(METHODS)}
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    for ax, (metric, label) in zip(axes.reshape(-1), METRICS.items()):
        for variant, run in runs.items():
            if metric not in run["points"][max(run["points"])]:
                continue
            steps, q = quartile_curves(run, metric)
            ax.plot(steps, q[:, 1], color=colours.get(variant), lw=1.3, label=variant)
            ax.fill_between(steps, q[:, 0], q[:, 2], color=colours.get(variant), alpha=0.15, lw=0)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("evaluations")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, ncol=2)
    fig.suptitle(f"{task}: median and quartiles over replications", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def compare(tasks: list[str], overrides: dict | None = None, report_only: bool = False, quiet: bool = False,
            root: Path = RUNS, results: Path = RESULTS, on: str = "local", address: str | None = None) -> int:
    """Run every method on each task (unless ``report_only``), collect, report; an exit code."""
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    protocols = [replace(PROTOCOLS[task], **overrides) for task in tasks]
    code = 0 if report_only else run_protocols(protocols, root, on, address, quiet)
    for protocol in protocols:
        collect(protocol.task, root, results, METHODS, parts=len(protocol.parts()))
    print(write_report({task: load_results(task, results, METHODS) for task in PROTOCOLS}, results))
    return code


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task", choices=(*PROTOCOLS, "all"))
    parser.add_argument("--evals", type=float, help="evaluations per replication (default: the protocol's, 1e6)")
    parser.add_argument("--replications", type=int, help="replications (default: 10)")
    parser.add_argument("--metrics-every", type=float, help="evaluations between metric points (default: 2.5e5)")
    parser.add_argument("--n-repeat", type=int, help="re-evaluations per cell, 2020 metrics (default: 50)")
    parser.add_argument("--uqd-reevals", type=int, help="re-evaluations per elite, TEVC metrics (default: 512)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, help="run only these methods (default: all); "
                        "the report keeps the others' results already in studies/beyond/results/")
    parser.add_argument("--report-only", action="store_true",
                        help="only redraw the report from studies/beyond/results/")
    parser.add_argument("--sweep", choices=("local", "ray"), default="local", help="where the runs run")
    parser.add_argument("--ray-address", help="--sweep ray: the cluster to join (default: a local instance)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    args = parser.parse_args(argv)
    overrides = {"evals": None if args.evals is None else int(args.evals), "replications": args.replications,
                 "metrics_every": None if args.metrics_every is None else int(args.metrics_every),
                 "n_repeat": args.n_repeat, "uqd_reevals": args.uqd_reevals,
                 "variants": None if args.methods is None else tuple(m for m in METHODS if m in args.methods)}
    tasks = list(PROTOCOLS) if args.task == "all" else [args.task]
    return compare(tasks, overrides, args.report_only, args.quiet, on=args.sweep, address=args.ray_address)


if __name__ == "__main__":
    sys.exit(main())
