"""The reproduction's report: the paper's Figure 3 (metrics against evaluations, tasks as
columns), its container figures, the table of final values with rank-sum tests and wall
times, and each claim of its results section checked against our numbers.

Input: ``{task: {variant: run}}`` as ``studies.reproduction.reproduce.load_results`` gives it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from dgtorch.grids import grid_from_config
from dgtorch.plots import rasterise, require
from dgtorch.report import LABELS, PAPER_METRICS, final_values, paper_rank_sum_p, quartile_curves
from dgtorch.report import rank_sum_p as report_rank_sum_p
from dgtorch.variants import PAPER_VARIANTS

TASK_ORDER = ("rastrigin", "arm", "hexapod")
NOISY = tuple(v for v in PAPER_VARIANTS if v != "noise-free")
SIGNIFICANCE = 0.003  # the paper: all p-values < 0.003
SIMILAR = 0.10  # "similar performance": final medians within 10 % of each other
MISEVALUATED = (0.10, 0.30)  # "about 20 %" of Deep-Grid's cells mis-evaluated: the band that counts as about


def write_report(results: dict[str, dict], out: Path, notes: str = "adaptive_vs_reference.md",
                 paper: dict[str, tuple[int, int]] | None = None) -> str:
    """Draw the figures into ``out`` and write ``out/results.md``; returns its text.
    ``notes``: the link from ``out`` to studies/reproduction/results/adaptive_vs_reference.md;
    ``paper``: per task, the paper's (evaluations, replications), for the caveats of a
    reduced protocol."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    present = {task: runs for task, runs in results.items() if runs}
    if present:
        figure3(present, out / "figure3.png", paper)
        for task, runs in present.items():
            container_figure(task, runs, out / f"containers_{task}.png")
    text = report_text(results, notes, paper)
    (out / "results.md").write_text(text)
    return text


def report_text(results: dict[str, dict], notes: str = "adaptive_vs_reference.md",
                paper: dict[str, tuple[int, int]] | None = None) -> str:
    """``results.md``'s text (what ``write_report`` writes beside its figures)."""
    present = {task: runs for task, runs in results.items() if runs}
    lines = ["# Reproduction of the paper's comparison", ""]
    if not present:
        lines.append("No finished runs yet: `python train.py --reproduce TASK` makes them.")
        return "\n".join(lines) + "\n"
    lines += ["![Figure 3](figure3.png)", ""]
    for task, runs in present.items():
        if _container_panels(runs):
            lines += [f"![{task} containers](containers_{task}.png)", ""]
        else:
            lines += [f"No container figure for {task}: none of its runs saved its panels (containers.npz).", ""]
    simulators = hexapod_simulators(present.get("hexapod", {}))
    if simulators:
        lines += [f"The hexapod's simulator: {simulators} (tasks/hexapod/contact.py).", ""]
    lines += table(present, paper) + [""] + claims(present, paper) + [
        "", f"The adaptive protocols are compared with the authors' code line by line in "
        f"[adaptive_vs_reference.md]({notes}), which also shows how the reference's way of stopping and "
        "measuring adaptive runs (each variant's own last point, ~2.5e7 evaluations for adaptive-drift "
        "against 2e7, coarse logging) shapes the paper's curves."]
    return "\n".join(lines) + "\n"


def hexapod_simulators(runs: dict[str, dict]) -> str:
    """The backends and contact models of the hexapod's runs, from their configs: "the
    native backend, contact model dart-pivoting" ("" without hexapod runs)."""
    from tasks.hexapod.contact import describe_contact

    found = []
    for run in runs.values():
        task = run.get("config", {}).get("task", {})
        backend = task.get("backend", "torch")
        text = f"the {backend} backend" + ("" if backend == "dart" else f", contact model {describe_contact(task)}")
        if text not in found:
            found.append(text)
    return "; ".join(found)


def budget(runs: dict[str, dict]) -> tuple[int, int, int]:
    """(evaluations, replications, metric points) of a task's runs (their largest)."""
    evals = max(max(run["points"]) for run in runs.values())
    reps = max(len(final_values(run, PAPER_METRICS[0])) for run in runs.values())
    points = max(len(run["points"]) for run in runs.values())
    return evals, reps, points


def short(count: float) -> str:
    """2e7, 5e5, 1.56e7: a count in the paper's notation (3 significant digits)."""
    text = f"{count:.3g}"
    if "e+" not in text:
        return text
    mantissa, exponent = text.split("e+")
    return f"{mantissa}e{int(exponent)}"


def caveat(task: str, runs: dict[str, dict], paper: dict[str, tuple[int, int]] | None) -> str:
    """"at 5e5 evaluations x 6 replications (the paper: 5e6 x 10)" for a reduced protocol,
    "" for the paper's own."""
    if not paper or task not in paper:
        return ""
    evals, reps, _ = budget(runs)
    if paper[task] == (evals, reps):
        return ""
    paper_evals, paper_reps = paper[task]
    return f"at {short(evals)} evaluations x {reps} replications (the paper: {short(paper_evals)} x {paper_reps})"


# --------------------------------------------------------------------------- figures
def pyplot():
    require("matplotlib", "the reproduction's figures").use("Agg", force=False)
    return require("matplotlib.pyplot", "the reproduction's figures")


def figure3(results: dict[str, dict], path: Path, paper: dict[str, tuple[int, int]] | None = None) -> Path:
    """Rows: the paper's three metrics; columns: the tasks; median line and quartile band
    over replications against evaluations, one colour per variant (the same in every panel);
    each column titled with its budget, replications and metric points (and the paper's,
    where ours is reduced)."""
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
            if row == 0:
                evals, reps, points = budget(runs)
                reduced = caveat(task, runs, paper)
                ax.set_title(f"{task}: {short(evals)} evaluations x {reps} replications, {points} metric points"
                             + (f"\n(the paper: {reduced.split('(the paper: ')[1]}" if reduced else ""), fontsize=9)
            if column == 0:
                ax.set_ylabel(LABELS[metric], fontsize=9)
            if row == len(PAPER_METRICS) - 1:
                ax.set_xlabel("evaluations")
            ax.grid(alpha=0.3)
    first = next(column for column, task in enumerate(tasks) if results.get(task))
    axes[0][first].legend(fontsize=7)  # in the first column that has runs
    fig.suptitle("median and quartiles over replications", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def container_figure(task: str, runs: dict[str, dict], path: Path) -> Path | None:
    """The paper's container figures (Figs. 2 and 4): each variant's re-evaluated and
    corrected container (replication 0, end of the run), and Deep-Grid's best member per
    cell re-evaluated ``N_repeat`` times (``best_reevaluated``); for runs saved before it
    was, apart and on its own colour scale, the best stored fitness (a single noisy
    sample, not re-evaluated: not a measure of quality). None when no run of ``task``
    saved its panels (``containers.npz``)."""
    panels = _container_panels(runs)
    if not panels:
        return None
    plt = pyplot()
    grid = grid_from_config(json.loads(str(next(iter(panels.values()))["grid"])))
    variants = list(panels)
    extra = 1 if "deep-grid" in panels else 0  # a last column: Deep-Grid's stored best, apart
    fig, axes = plt.subplots(2, len(variants) + extra, figsize=(2.5 * (len(variants) + extra), 5.6), squeeze=False)
    cells = [(axes[row][col], variant, name) for row, name in enumerate(("reevaluated", "corrected"))
             for col, variant in enumerate(variants)]
    for ax, variant, name in cells:
        shown = ax.imshow(_image(grid, panels[variant][name]), vmin=0, vmax=1, cmap="viridis",
                          extent=(0, 1, 0, 1), interpolation="nearest")
        ax.set_title(f"{variant}\n{name}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    reevaluated_best = extra and "best_reevaluated" in panels["deep-grid"]
    quality = [ax for row in axes for ax in (row[:-1] if extra and not reevaluated_best else row)]
    fig.colorbar(shown, ax=quality, shrink=0.6, label="fitness (normalised)")
    if extra and "best_reevaluated" in panels["deep-grid"]:
        # the reference's best-individual container: each cell's best member re-evaluated
        ax = axes[0][-1]
        ax.imshow(_image(grid, panels["deep-grid"]["best_reevaluated"]), vmin=0, vmax=1, cmap="viridis",
                  extent=(0, 1, 0, 1), interpolation="nearest")
        ax.set_title("deep-grid\nbest member, re-evaluated", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
        axes[1][-1].axis("off")
    elif extra:
        # Runs made before best_reevaluated was saved: the best of a cell's stored single noisy
        # samples is the winner's curse, not quality: its own colour scale, apart.
        axes[0][-1].axis("off")
        ax = axes[1][-1]
        stored = ax.imshow(_image(grid, panels["deep-grid"]["best"]), vmin=0, vmax=1, cmap="magma",
                           extent=(0, 1, 0, 1), interpolation="nearest")
        ax.set_title("deep-grid: best stored\nsingle noisy sample\n(not re-evaluated)", fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(stored, ax=[ax], shrink=0.6, label="stored noisy fitness")
    evals = max((max(run["points"]) for run in runs.values() if run.get("points")), default=None)
    fig.suptitle(f"{task}: containers at the end of replication 0"
                 + (f" ({short(evals)} evaluations)" if evals else ""), fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _container_panels(runs: dict[str, dict]) -> dict[str, dict]:
    """The saved container panels (``containers.npz``) of the runs that have them, by
    variant, when their grid can be drawn (2-D, or Cartesian of more dimensions, nested)."""
    panels = {}
    for variant, run in runs.items():
        saved = Path(run["folder"]) / "containers.npz"
        if saved.exists():
            panels[variant] = dict(np.load(saved))
    if panels:
        grid = grid_from_config(json.loads(str(next(iter(panels.values()))["grid"])))
        if grid.descriptor_dim != 2 and not hasattr(grid, "shape"):
            return {}
    return panels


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


def rank_sum_ps(run: dict, reference: dict, metric: str) -> tuple[float, float] | None:
    """The rank-sum p-values of ``run``'s final values against ``reference``'s: (exact,
    the paper's normal approximation) (``dgtorch.report``); None with fewer than two a side."""
    a, b = final_values(run, metric), final_values(reference, metric)
    if len(a) < 2 or len(b) < 2:
        return None
    return report_rank_sum_p(a, b), paper_rank_sum_p(a, b)


def format_ps(ps: tuple[float, float]) -> str:
    return f"p exact {ps[0]:.2g}, normal {ps[1]:.2g}"


def final_cell(run: dict, reference: dict | None, metric: str) -> str:
    """A table cell: ``median [q1, q3]`` of ``metric`` at the run's last point, and the rank-sum
    p-values against ``reference``, exact and the paper's (none for the reference itself)."""
    q1, med, q3 = np.percentile(final_values(run, metric), [25, 50, 75])
    ps = rank_sum_ps(run, reference, metric) if reference is not None and run is not reference else None
    return f"{format_value(med)} [{format_value(q1)}, {format_value(q3)}]" + (f" {format_ps(ps)}" if ps else "")


P_VALUES = ("p: two-sided Wilcoxon rank-sum test against deep-grid, twice: *exact*, from the permutation "
            "distribution of the rank sum (ties by midranks; dgtorch.report.rank_sum_p), and *normal*, the "
            "paper's test (scipy.stats.ranksums, the normal approximation the authors' analysis used; with n "
            "against n replications it cannot go below 0.0039 at n = 6, 1.6e-4 at 10, 6.9e-18 at 50).")


def table(results: dict[str, dict], paper: dict[str, tuple[int, int]] | None = None) -> list[str]:
    """Markdown: final median [quartiles] per variant, task and metric, the p-values against
    Deep-Grid, and the run's wall time (search + metrics)."""
    lines = ["## Final values", "",
             "Median [first quartile, third quartile] over replications at the last metric point. " + P_VALUES
             + " Time: the run's search and metrics, wall minutes (summed over "
             "the parts of a run split by replications). A run sent to Ray (`--sweep ray`) has one core; "
             "one run at a time here has the whole machine (the hexapod's native backend uses every core).", ""]
    for task, runs in results.items():
        reference = runs.get("deep-grid")
        header = "| variant | evaluations | reps | " + " | ".join(LABELS[m] for m in PAPER_METRICS) + " | time (min) |"
        reduced = caveat(task, runs, paper)
        lines += [f"### {task}", ""] + ([f"Reduced protocol: {reduced}.", ""] if reduced else [])
        lines += [header, "|" + "---|" * (len(PAPER_METRICS) + 4)]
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


def claim_checks(task: str, runs: dict[str, dict]) -> list[tuple[str, str, bool | None]]:
    """``(claim and its rule, our numbers, holds)`` for each claim of the paper's results
    section that the runs of ``task`` can test (holds: None when a variant it needs is
    missing). Every claim is judged on final medians unless its rule says otherwise."""
    checks = []
    need = lambda *names: all(n in runs for n in names)  # noqa: E731
    if need(*NOISY):
        beaten = [f"{m}: " + ", ".join(f"{v} {format_value(final_median(runs[v], m))}" for v in NOISY)
                  for m in PAPER_METRICS]
        others = [v for v in NOISY if v != "deep-grid"]
        holds = all(final_median(runs["deep-grid"], m) > max(final_median(runs[v], m) for v in others)
                    for m in PAPER_METRICS)
        checks.append(("Deep-Grid gets the highest score of the (noisy) algorithms on each metric",
                       "; ".join(beaten), holds))
    if need("map-elites"):
        share = final_median(runs["map-elites"], "correct_bd") / max(_filled(runs["map-elites"]), 1)
        checks.append(("MAP-Elites: fewer than 20 % of its elites are correctly placed (rule: correct BD over "
                       "filled cells < 20 %)", f"{share:.1%} of its filled cells have a correct BD", share < 0.20))
    if need("deep-grid"):
        low, high = MISEVALUATED
        wrong = 1 - final_median(runs["deep-grid"], "correct_bd") / max(_filled(runs["deep-grid"]), 1)
        checks.append((f"Deep-Grid mis-evaluates only about 20 % of its cells (rule: {low:.0%}-{high:.0%} of its "
                       "filled cells with an incorrect BD)", f"{wrong:.1%} of its filled cells have an incorrect BD",
                       low <= wrong <= high))
    if need("adaptive", "map-elites"):
        parts = [f"{m}: {format_value(final_median(runs['adaptive'], m))} vs "
                 f"{format_value(final_median(runs['map-elites'], m))}" for m in PAPER_METRICS]
        holds = all(final_median(runs["adaptive"], m) < final_median(runs["map-elites"], m) for m in PAPER_METRICS)
        checks.append(("Adaptive sampling (no drift) does worse than MAP-Elites", "; ".join(parts), holds))
    if need("adaptive-drift", "naive-50"):
        checks += _drift_against_naive(runs["adaptive-drift"], runs["naive-50"])
    if need(*NOISY):
        checks.append(_significance(runs))
    return checks


def _significance(runs: dict[str, dict]) -> tuple[str, str, bool | None]:
    """The paper's claim that every noisy variant differs from Deep-Grid, judged by the
    paper's test; the exact test's largest p beside it."""
    ps = [rank_sum_ps(runs[v], runs["deep-grid"], m) for v in NOISY if v != "deep-grid" for m in PAPER_METRICS]
    known = [p for p in ps if p is not None]
    claim = (f"All differences with Deep-Grid are significant (each noisy variant against Deep-Grid only, "
             f"rule: the paper's test, p < {SIGNIFICANCE})")
    if not known:
        return claim, "too few replications", None
    reps = min(len(final_values(runs[v], PAPER_METRICS[0])) for v in NOISY)
    floor = paper_rank_sum_p(np.arange(reps), np.arange(reps, 2 * reps))
    evidence = (f"largest p over {len(known)} tests: normal (the paper's) {max(p[1] for p in known):.2g}, exact "
                f"{max(p[0] for p in known):.2g}; the paper's test cannot go below {floor:.2g} with {reps} "
                "replications a side")
    return claim, evidence, max(p[1] for p in known) < SIGNIFICANCE


def leads(first: dict, second: dict, metric: str, names: tuple[str, str]) -> list[tuple[int, str]]:
    """At each metric point both runs have, which leads on ``metric``'s median (a name of
    ``names``, or "tie")."""
    steps = sorted(set(first["points"]) & set(second["points"]))
    leaders = []
    for step in steps:
        a, b = (np.median([v for v in run["points"][step][metric] if v is not None]) for run in (first, second))
        leaders.append((step, names[0] if a > b else names[1] if b > a else "tie"))
    return leaders


def describe_leads(leaders: list[tuple[int, str]]) -> str:
    """"adaptive-drift leads 4e5-2.4e6, naive-50 2.8e6-2e7": the runs of one leader."""
    segments: list[list] = []
    for step, leader in leaders:
        if segments and segments[-1][0] == leader:
            segments[-1][2] = step
        else:
            segments.append([leader, step, step])
    return ", ".join(f"{leader} {short(start)}" + (f"-{short(end)}" if end != start else "")
                     for leader, start, end in segments)


def _drift_against_naive(drift: dict, naive: dict) -> list[tuple[str, str, bool]]:
    similar, faster = [], []
    for m in PAPER_METRICS:
        a, b = final_median(drift, m), final_median(naive, m)
        similar.append((abs(a - b) <= SIMILAR * max(abs(a), abs(b)), f"{m}: {format_value(a)} vs {format_value(b)}"))
        leaders = leads(drift, naive, m, ("adaptive-drift", "naive-50"))
        first = next((leader for _, leader in leaders if leader != "tie"), None)
        faster.append((first == "adaptive-drift", f"{m}: {describe_leads(leaders)}"))
    return [
        (f"Adaptive-drift and naive-50 reach similar performance (final medians within {SIMILAR:.0%})",
         "; ".join(text for _, text in similar), all(ok for ok, _ in similar)),
        ("Adaptive-drift reaches it faster (rule, on the curves: adaptive-drift's median leads at the first "
         "metric point where they differ; the row names the leader at every point)",
         "; ".join(text for _, text in faster), all(ok for ok, _ in faster)),
    ]


def claims(results: dict[str, dict], paper: dict[str, tuple[int, int]] | None = None) -> list[str]:
    """Markdown: each claim per task with its rule, our numbers (after the budget caveat of
    a reduced protocol), and whether it holds."""
    lines = ["## The paper's claims, checked", "",
             "Each claim with the rule it is judged by; comparisons are of final medians unless the rule says "
             "otherwise, and the significance claim compares each noisy variant with Deep-Grid only (not the "
             "other pairs).", "",
             "| task | claim | ours | holds |", "|---|---|---|---|"]
    verdict = {True: "yes", False: "**no**", None: "-"}
    for task, runs in results.items():
        reduced = caveat(task, runs, paper)
        for claim, evidence, holds in claim_checks(task, runs):
            shown = f"*{reduced}*: {evidence}" if reduced else evidence
            lines.append(f"| {task} | {claim} | {shown} | {verdict[holds]} |")
    return lines
