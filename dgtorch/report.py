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
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from dgtorch.plots import require

PAPER_METRICS = ("correct_bd", "corrected_size", "corrected_quality")
LABELS = {"correct_bd": "number of correct BD", "corrected_size": "corrected collection size",
          "corrected_quality": "total corrected quality"}


def load_run(folder: str | os.PathLike[str]) -> dict:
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


EXACT_POOLED_UP_TO = 400  # pooled values up to which rank_sum_p counts the splits exactly


def paper_rank_sum_p(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided Wilcoxon rank-sum p-value of samples ``a`` and ``b`` as the paper's analysis
    script computed it: ``scipy.stats.ranksums``, the normal approximation of the rank sum
    without continuity or tie correction. Its floor is that of the approximation, not of
    the data: with ``n`` values against ``n`` the smallest p it can give (complete
    separation) is ``2 (1 - Phi(z))``, ``z = (W_max - n (2n + 1) / 2) / sqrt(n^2 (2n + 1) / 12)``,
    ``W_max = n (3n + 1) / 2``: about 0.0039 for 6 against 6, 1.6e-4 for 10 against 10 and
    6.9e-18 for 50 against 50 (the exact test, ``rank_sum_p``: 0.0022, 1.1e-5 and 2.0e-29)."""
    stats = require("scipy.stats", "the rank-sum tests")
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(stats.ranksums(a, b).pvalue)


def _splits_at_most(values: np.ndarray, k: int, limit: int) -> float:
    """How many of the ``C(len(values), k)`` ways to pick ``k`` of the non-negative integers
    ``values`` have a sum of at most ``limit``: dynamic programming over the values, with
    ``counts[j, s]`` the number of picks of ``j`` of the values seen so far summing to ``s``
    (float64: exact up to 2^53, then to ~1e-16 relative; C(400, 200) ~ 1e119 fits)."""
    values = np.sort(values)
    low = int(values[0])
    limit -= k * low  # every pick of k sums k * low more than with the values shifted to 0
    values = values - low
    step = int(np.gcd.reduce(values)) or 1
    values, limit = values // step, limit // step  # sums of multiples of step
    if limit < 0:
        return 0.0
    total = len(values)
    counts = np.zeros((k + 1, limit + 1))
    counts[0, 0] = 1.0
    for i, v in enumerate(values.tolist()):
        if v > limit:
            break  # sorted: no later value fits under the limit either
        # picks of j values among the first i + 1 that can still grow to k: j >= k - (total - i - 1)
        top, bottom = min(i + 1, k), max(1, k - (total - i - 1))
        if top >= bottom:  # numpy buffers the overlapping operands: each value is used once
            counts[bottom:top + 1, v:] += counts[bottom - 1:top, :limit + 1 - v]
    return float(counts[k].sum())


def rank_sum_p(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided Wilcoxon rank-sum (Mann-Whitney U) p-value of samples ``a`` and ``b``, exact
    for any sample sizes, ties included: the share of the ``C(n + m, n)`` splits of the pooled
    values into ``n`` and ``m`` whose rank sum (midranks for ties) is at least as far from
    its mean as the observed one (the permutation, conditional, distribution of the rank
    sum; without ties the same as ``scipy.stats.mannwhitneyu(method="exact")``). Complete
    separation of n against n gives ``2 / C(2n, n)``: 0.0022 for 6 against 6, 1.1e-5 for 10 against 10, 2.0e-29 for 50
    against 50, whatever the ties inside each sample. The splits are counted by dynamic
    programming over the pooled values on doubled midranks (integers), keeping only the
    sums in each tail; the work grows as ``n^2 (n + m)^2`` for the smaller sample's ``n``
    (50 against 50: milliseconds; 200 against 200: seconds). Above ``EXACT_POOLED_UP_TO``
    pooled values it falls back to the normal approximation with continuity and tie
    correction (``scipy.stats.mannwhitneyu(method="asymptotic")``), no longer exact.
    NaN when a value is NaN. For the paper's own (approximate) test see ``paper_rank_sum_p``."""
    stats = require("scipy.stats", "the rank-sum tests")
    a, b = np.asarray(a, dtype=np.float64).ravel(), np.asarray(b, dtype=np.float64).ravel()
    if len(a) == 0 or len(b) == 0:
        raise ValueError("rank_sum_p needs at least one value in each sample")
    if np.isnan(a).any() or np.isnan(b).any():
        return math.nan
    if len(a) + len(b) > EXACT_POOLED_UP_TO:
        return float(stats.mannwhitneyu(a, b, alternative="two-sided", method="asymptotic").pvalue)
    if len(b) < len(a):
        a, b = b, a  # the rank sum of the smaller sample: fewer picks to count, same p
    n, pooled = len(a), np.concatenate([a, b])
    ranks = np.rint(2 * stats.rankdata(pooled)).astype(np.int64)  # doubled midranks
    observed, mean = int(ranks[:n].sum()), n * (len(pooled) + 1)  # mean of the doubled rank sum
    distance = abs(observed - mean)
    if distance == 0:
        return 1.0
    top = int(ranks.max())
    # sum <= mean - distance, and sum >= mean + distance (the picks of top - rank at most
    # n * top - mean - distance): disjoint tails, as distance > 0
    extreme = (_splits_at_most(ranks, n, mean - distance)
               + _splits_at_most(top - ranks, n, n * top - mean - distance))
    return min(1.0, extreme / math.comb(len(pooled), n))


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


def plot_curves(runs: list[dict], path: str | os.PathLike[str], title: str | None = None) -> str | os.PathLike[str]:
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


def main(argv: Sequence[str] | None = None) -> int:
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
