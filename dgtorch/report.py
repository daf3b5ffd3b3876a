"""The paper's comparison from finished runs: final metrics side by side, Wilcoxon rank-sum
tests between variants, and the metric curves (median and quartiles over replications).

    python -m dgtorch.report runs/compare/*          # table + runs/compare/comparison.png
    python -m dgtorch.report RUN RUN --plot out.png --reference map-elites

Each RUN is a folder written by ``train.py`` (its ``metrics.json``).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from dgtorch.plots import require

PAPER_METRICS = ("correct_bd", "corrected_size", "corrected_quality")
LABELS = {"correct_bd": "number of correct BD", "corrected_size": "corrected collection size",
          "corrected_quality": "total corrected quality"}


def load_run(folder) -> dict:
    """``metrics.json`` of a run folder, with steps as ints, sorted."""
    folder = Path(folder)
    path = folder / "metrics.json"
    if not path.exists():
        raise FileNotFoundError(f"{folder} has no metrics.json (not a finished dgtorch run?)")
    record = json.loads(path.read_text())
    record["points"] = {int(step): values for step, values in record["points"].items()}
    record["folder"] = str(folder)
    if not record["points"]:
        raise ValueError(f"{folder} has no metric points yet")
    return record


def final_values(run: dict, metric: str) -> np.ndarray:
    """Per-replication values of ``metric`` at the run's last metric point."""
    last = max(run["points"])
    return np.array([v for v in run["points"][last][metric] if v is not None], dtype=float)


def quartile_curves(run: dict, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """Metric points ``(P,)`` and the first quartile, median and third quartile over
    replications at each ``(P, 3)`` (NaN where no replication has a value)."""
    steps = sorted(run["points"])
    values = [[v for v in run["points"][s][metric] if v is not None] for s in steps]
    return np.array(steps), np.array([np.percentile(v, [25, 50, 75]) if v else [math.nan] * 3 for v in values])


EXACT_UP_TO = 50  # replications a side for which the rank-sum p-value is exact without ties
PERMUTATIONS_UP_TO = 200_000  # splits of the pooled values enumerated when there are ties


def rank_sum_p(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided Wilcoxon rank-sum (Mann-Whitney U) p-value of samples ``a`` and ``b``
    (scipy.stats.mannwhitneyu): from the exact distribution of U when there are no ties
    and both have at most ``EXACT_UP_TO`` values (as R's ``wilcox.test``); with ties, by
    enumerating every split of the pooled values when there are at most
    ``PERMUTATIONS_UP_TO`` of them (6 replications a side: 924); from the normal
    approximation with continuity correction otherwise. (With 6 replications a side the
    normal approximation could never go below 0.0039.)"""
    stats = require("scipy.stats", "the rank-sum tests")
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    pooled = np.concatenate([a, b])
    if len(np.unique(pooled)) == len(pooled) and max(len(a), len(b)) <= EXACT_UP_TO:
        method = "exact"
    elif math.comb(len(pooled), len(a)) <= PERMUTATIONS_UP_TO:
        method = stats.PermutationMethod(n_resamples=np.inf)
    else:
        method = "asymptotic"
    return float(stats.mannwhitneyu(a, b, alternative="two-sided", method=method).pvalue)


def _number(value: float) -> str:
    return f"{value:.0f}" if abs(value) >= 1000 else f"{value:.4g}"


def summary_table(runs: list[dict], reference: str | None = "deep-grid") -> str:
    """Median [first quartile, third quartile] of the final metrics, and the rank-sum p-value
    of each variant against ``reference`` (``rank_sum_p``)."""
    ref = next((r for r in runs if r["algo"] == reference), None)
    header = f"{'variant':<16}{'evaluations':>12}{'reps':>5}" + "".join(f"{LABELS[m]:>34}" for m in PAPER_METRICS)
    lines = [header, "-" * len(header)]
    for run in runs:
        cells = []
        for metric in PAPER_METRICS:
            values = final_values(run, metric)
            q1, med, q3 = (_number(v) for v in np.percentile(values, [25, 50, 75]))
            text = f"{med} [{q1}, {q3}]"
            if ref is not None and run is not ref and len(values) > 1:
                p = rank_sum_p(values, final_values(ref, metric))
                text += f" p={p:.2g}"
            cells.append(f"{text:>34}")
        lines.append(f"{run['algo']:<16}{max(run['points']):>12,}{len(final_values(run, PAPER_METRICS[0])):>5}"
                     + "".join(cells))
    if ref is not None:
        lines.append(f"(p: Wilcoxon rank-sum test against {reference} on the replications' final values)")
    return "\n".join(lines)


def plot_curves(runs: list[dict], path, title: str | None = None):
    """The paper's figure: each metric against evaluations, median line and quartile band."""
    matplotlib = require("matplotlib", "plotting curves")
    matplotlib.use("Agg", force=False)
    plt = require("matplotlib.pyplot", "plotting curves")

    fig, axes = plt.subplots(1, len(PAPER_METRICS), figsize=(4.2 * len(PAPER_METRICS), 3.4))
    for ax, metric in zip(axes, PAPER_METRICS):
        for run in runs:
            steps, q = quartile_curves(run, metric)
            (line,) = ax.plot(steps, q[:, 1], label=run["algo"], lw=1.5)
            ax.fill_between(steps, q[:, 0], q[:, 2], color=line.get_color(), alpha=0.2, lw=0)
        ax.set_title(LABELS[metric], fontsize=10)
        ax.set_xlabel("evaluations")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (with metrics.json)")
    parser.add_argument("--reference", default="deep-grid", help="variant the others are tested against")
    parser.add_argument("--plot", type=Path, help="where to save the curves (default: next to the runs)")
    args = parser.parse_args(argv)
    runs = [load_run(folder) for folder in args.runs if (folder / "metrics.json").exists()]
    if not runs:
        parser.error("none of the folders holds a metrics.json")
    print(summary_table(runs, args.reference))
    plot = args.plot or Path(runs[0]["folder"]).parent / "comparison.png"
    plot_curves(runs, plot, title=f"{runs[0]['task']}: median and quartiles over replications")
    print(f"curves: {plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
