"""The reproduction's report: the paper's Figure 3 (metrics against evaluations, tasks as
columns), its container figures, the table of final values with rank-sum tests and wall
times, and each claim of its results section checked against our numbers.

Input: ``{task: {variant: run}}`` as ``tasks.reproduce.load_results`` gives it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from dgtorch.grids import grid_from_config
from dgtorch.plots import rasterise, require
from dgtorch.report import LABELS, PAPER_METRICS, final_values, quartile_curves
from dgtorch.report import rank_sum_p as report_rank_sum_p
from dgtorch.variants import PAPER_VARIANTS

TASK_ORDER = ("rastrigin", "arm", "hexapod")
NOISY = tuple(v for v in PAPER_VARIANTS if v != "noise-free")
SIGNIFICANCE = 0.003  # the paper: all p-values < 0.003
SIMILAR = 0.10  # "similar performance": final medians within 10 % of each other


def write_report(results: dict[str, dict], out: Path, notes: str = "adaptive_vs_reference.md") -> str:
    """Draw the figures into ``out`` and write ``out/results.md``; returns its text.
    ``notes``: the link from ``out`` to docs/reproduction/adaptive_vs_reference.md."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    present = {task: runs for task, runs in results.items() if runs}
    lines = ["# Reproduction of the paper's comparison", ""]
    if not present:
        lines.append("No finished runs yet: `python train.py --reproduce TASK` makes them.")
    else:
        figure3(present, out / "figure3.png")
        lines += ["![Figure 3](figure3.png)", ""]
        for task, runs in present.items():
            path = out / f"containers_{task}.png"
            if container_figure(task, runs, path):
                lines += [f"![{task} containers](containers_{task}.png)", ""]
        lines += table(present) + [""] + claims(present) + [
            "", f"Where a claim does not hold, see [adaptive_vs_reference.md]({notes}): the "
            "adaptive protocols match the authors' code, and the paper's \"adaptive-drift reaches it faster\" "
            "comes from how the reference stops and measures adaptive runs (each variant's own last point, "
            "~2.5e7 evaluations for adaptive-drift against 2e7, coarse logging)."]
    text = "\n".join(lines) + "\n"
    (out / "results.md").write_text(text)
    return text


# --------------------------------------------------------------------------- figures
def pyplot():
    require("matplotlib", "the reproduction's figures").use("Agg", force=False)
    return require("matplotlib.pyplot", "the reproduction's figures")


def figure3(results: dict[str, dict], path: Path) -> Path:
    """Rows: the paper's three metrics; columns: the tasks; median line and quartile band
    over replications against evaluations, one colour per variant (the same in every panel)."""
    plt = pyplot()
    tasks = list(TASK_ORDER) + [t for t in results if t not in TASK_ORDER]  # the paper's columns, always
    colours = {v: plt.get_cmap("tab10")(i) for i, v in enumerate(PAPER_VARIANTS)}
    fig, axes = plt.subplots(len(PAPER_METRICS), len(tasks), figsize=(4.3 * len(tasks), 9.5), squeeze=False)
    for column, task in enumerate(tasks):
        for row, metric in enumerate(PAPER_METRICS):
            ax = axes[row][column]
            runs = results.get(task, {})
            if not runs:
                ax.text(0.5, 0.5, "no runs yet", ha="center", va="center", transform=ax.transAxes, color="grey")
                ax.set_title(task if row == 0 else "", fontsize=10)
                continue
            for variant, run in runs.items():
                steps, q = quartile_curves(run, metric)
                ax.plot(steps, q[:, 1], color=colours[variant], lw=1.4, label=variant)
                ax.fill_between(steps, q[:, 0], q[:, 2], color=colours[variant], alpha=0.2, lw=0)
            reps = max(len(final_values(r, metric)) for r in runs.values())
            if row == 0:
                ax.set_title(f"{task} ({reps} replications)", fontsize=10)
            if column == 0:
                ax.set_ylabel(LABELS[metric], fontsize=9)
            if row == len(PAPER_METRICS) - 1:
                ax.set_xlabel("evaluations")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle("median and quartiles over replications", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def container_figure(task: str, runs: dict[str, dict], path: Path) -> Path | None:
    """The paper's container figures (Figs. 2 and 4): each variant's re-evaluated and
    corrected container (replication 0, end of the run), and Deep-Grid's best members.
    None when no run of ``task`` saved its panels (``containers.npz``)."""
    panels = {}
    for variant, run in runs.items():
        saved = Path(run["folder"]) / "containers.npz"
        if saved.exists():
            panels[variant] = dict(np.load(saved))
    if not panels:
        return None
    plt = pyplot()
    grid = grid_from_config(json.loads(str(next(iter(panels.values()))["grid"])))
    if grid.descriptor_dim != 2 and not hasattr(grid, "shape"):
        return None  # a grid of more dimensions is drawn only if it is Cartesian (nested)
    variants = list(panels)
    extra = 1 if "deep-grid" in panels else 0  # a last column: Deep-Grid's best members
    fig, axes = plt.subplots(2, len(variants) + extra, figsize=(2.5 * (len(variants) + extra), 5.4), squeeze=False)
    cells = [(axes[row][col], variant, name) for row, name in enumerate(("reevaluated", "corrected"))
             for col, variant in enumerate(variants)]
    if extra:
        cells.append((axes[0][-1], "deep-grid", "best"))
        axes[1][-1].axis("off")
    for ax, variant, name in cells:
        shown = ax.imshow(_image(grid, panels[variant][name]), vmin=0, vmax=1, cmap="viridis",
                          extent=(0, 1, 0, 1), interpolation="nearest")
        ax.set_title(f"{variant}\n{name}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    flat = [ax for row in axes for ax in row]
    fig.colorbar(shown, ax=flat, shrink=0.6, label="fitness (normalised)")
    fig.suptitle(f"{task}: containers at the end of replication 0", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _image(grid, values: np.ndarray) -> np.ndarray:
    """A container's ``(C,)`` values as an image: a 2-D grid rasterised, a Cartesian grid
    of ``d > 2`` dimensions nested (the first half of its axes down, the rest across, the
    first axis of each half the coarsest, as the hexapod's 6-D grid in the paper's Fig. 4)."""
    if grid.descriptor_dim == 2:
        return rasterise(grid, torch.from_numpy(values), resolution=300)
    shape = tuple(grid.shape)  # cell ids are row-major over the axes
    down, across = shape[: len(shape) // 2], shape[len(shape) // 2:]
    image = values.reshape(int(np.prod(down)), int(np.prod(across)))
    return image[::-1]  # the first row of cells at the bottom, as the 2-D pictures


# ----------------------------------------------------------------------------- table
def format_value(x: float) -> str:
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"


def format_minutes(summary: dict) -> str:
    seconds = (summary.get("search_seconds") or 0) + (summary.get("metric_seconds") or 0)
    return f"{seconds / 60:.1f}" if seconds else "-"


def rank_sum_p(run: dict, reference: dict, metric: str) -> float | None:
    """Wilcoxon rank-sum p-value (``dgtorch.report.rank_sum_p``) of ``run``'s final values
    against ``reference``'s."""
    a, b = final_values(run, metric), final_values(reference, metric)
    if len(a) < 2 or len(b) < 2:
        return None
    return report_rank_sum_p(a, b)


def final_cell(run: dict, reference: dict | None, metric: str) -> str:
    """A table cell: ``median [q1, q3]`` of ``metric`` at the run's last point, and the rank-sum
    p-value against ``reference`` (none for the reference itself)."""
    q1, med, q3 = np.percentile(final_values(run, metric), [25, 50, 75])
    p = rank_sum_p(run, reference, metric) if reference is not None and run is not reference else None
    return f"{format_value(med)} [{format_value(q1)}, {format_value(q3)}]" + (f" p={p:.2g}" if p is not None else "")


def table(results: dict[str, dict]) -> list[str]:
    """Markdown: final median [quartiles] per variant, task and metric, the p-value against
    Deep-Grid, and the run's wall time (search + metrics)."""
    lines = ["## Final values", "",
             "Median [first quartile, third quartile] over replications at the last metric point; p: "
             "Wilcoxon rank-sum test against deep-grid (two-sided, exact where the splits can be counted: "
             "dgtorch.report.rank_sum_p); time: the run's search and metrics, wall minutes (summed over "
             "the parts of a run split by replications). A run sent to Ray (`--sweep ray`) has one core; "
             "one run at a time here has the whole machine (the hexapod's native backend uses every core).", ""]
    for task, runs in results.items():
        reference = runs.get("deep-grid")
        header = "| variant | evaluations | reps | " + " | ".join(LABELS[m] for m in PAPER_METRICS) + " | time (min) |"
        lines += [f"### {task}", "", header, "|" + "---|" * (len(PAPER_METRICS) + 4)]
        for variant, run in runs.items():
            cells = [final_cell(run, reference, metric) for metric in PAPER_METRICS]
            reps = len(final_values(run, PAPER_METRICS[0]))
            lines.append(f"| {variant} | {max(run['points']):,} | {reps} | " + " | ".join(cells)
                         + f" | {format_minutes(run['summary'])} |")
        lines.append("")
    return lines


# ---------------------------------------------------------------------------- claims
def final_median(run: dict, metric: str) -> float:
    return float(np.median(final_values(run, metric)))


def _num_cells(run: dict) -> int:
    if "num_cells" in run:
        return int(run["num_cells"])
    from tasks import task_from_config  # runs written before metrics.json held it

    config = json.loads((Path(run["folder"]) / "config.json").read_text())
    return task_from_config(config["task"]).grid.num_cells


def _filled(run: dict) -> float:
    return float(np.median(final_values(run, "coverage"))) * _num_cells(run)


def reach(run: dict, metric: str, level: float) -> float:
    """Evaluations at which the median first reaches ``level`` (inf: never)."""
    for step in sorted(run["points"]):
        values = [v for v in run["points"][step][metric] if v is not None]
        if values and np.median(values) >= level:
            return float(step)
    return math.inf


def claim_checks(task: str, runs: dict[str, dict]) -> list[tuple[str, str, bool | None]]:
    """``(claim, our numbers, holds)`` for each claim of the paper's results section that
    the runs of ``task`` can test (holds: None when a variant it needs is missing)."""
    checks = []
    need = lambda *names: all(n in runs for n in names)  # noqa: E731
    if need(*NOISY):
        beaten = [f"{m}: " + ", ".join(f"{v} {format_value(final_median(runs[v], m))}" for v in NOISY)
                  for m in PAPER_METRICS]
        holds = all(final_median(runs["deep-grid"], m) > max(final_median(runs[v], m) for v in NOISY if v != "deep-grid")
                    for m in PAPER_METRICS)
        checks.append(("Deep-Grid gets the highest score of the (noisy) algorithms on each metric",
                       "; ".join(beaten), holds))
    if need("map-elites"):
        share = final_median(runs["map-elites"], "correct_bd") / max(_filled(runs["map-elites"]), 1)
        checks.append(("MAP-Elites: fewer than 20 % of its elites are correctly placed",
                       f"{share:.1%} of its filled cells have a correct BD", share < 0.20))
    if need("deep-grid"):
        wrong = 1 - final_median(runs["deep-grid"], "correct_bd") / max(_filled(runs["deep-grid"]), 1)
        checks.append(("Deep-Grid mis-evaluates only about 20 % of its cells",
                       f"{wrong:.1%} of its filled cells have an incorrect BD", 0.10 <= wrong <= 0.30))
    if need("adaptive", "map-elites"):
        parts = [f"{m}: {format_value(final_median(runs['adaptive'], m))} vs "
                 f"{format_value(final_median(runs['map-elites'], m))}" for m in PAPER_METRICS]
        holds = all(final_median(runs["adaptive"], m) < final_median(runs["map-elites"], m) for m in PAPER_METRICS)
        checks.append(("Adaptive sampling (no drift) does worse than MAP-Elites", "; ".join(parts), holds))
    if need("adaptive-drift", "naive-50"):
        checks += _drift_against_naive(runs["adaptive-drift"], runs["naive-50"])
    if need(*NOISY):
        ps = [rank_sum_p(runs[v], runs["deep-grid"], m) for v in NOISY if v != "deep-grid" for m in PAPER_METRICS]
        known = [p for p in ps if p is not None]
        checks.append((f"All differences with Deep-Grid are significant (rank-sum p < {SIGNIFICANCE})",
                       f"largest p = {max(known):.2g} over {len(known)} tests" if known else "too few replications",
                       (max(known) < SIGNIFICANCE) if known else None))
    return checks


def _drift_against_naive(drift: dict, naive: dict) -> list[tuple[str, str, bool]]:
    similar, faster = [], []
    for m in PAPER_METRICS:
        a, b = final_median(drift, m), final_median(naive, m)
        similar.append((abs(a - b) <= SIMILAR * max(abs(a), abs(b)), f"{m}: {format_value(a)} vs {format_value(b)}"))
        level = 0.9 * min(a, b)  # 90 % of the level both reach
        faster.append((reach(drift, m, level) <= reach(naive, m, level),
                       f"{m}: {reach(drift, m, level):.3g} vs {reach(naive, m, level):.3g}"))
    return [
        (f"Adaptive-drift and naive-50 reach similar performance (final medians within {SIMILAR:.0%})",
         "; ".join(text for _, text in similar), all(ok for ok, _ in similar)),
        ("Adaptive-drift reaches it faster (evaluations to 90 % of the lower final median)",
         "; ".join(text for _, text in faster), all(ok for ok, _ in faster)),
    ]


def claims(results: dict[str, dict]) -> list[str]:
    """Markdown: each claim per task, our numbers, and whether it holds."""
    lines = ["## The paper's claims, checked", "",
             "| task | claim | ours | holds |", "|---|---|---|---|"]
    verdict = {True: "yes", False: "**no**", None: "-"}
    for task, runs in results.items():
        for claim, evidence, holds in claim_checks(task, runs):
            lines.append(f"| {task} | {claim} | {evidence} | {verdict[holds]} |")
    return lines
