"""Forward-kinematics cost of the arm task: pytorch-kinematics used plainly, used well, and the
closed form, measured in one run. ``python -m benchmarks.arm_bench [--threads 1] [--sizes ...]``.

Each figure is microseconds per configuration, the best of a few timed blocks (the machine is
shared, so the minimum is the figure least disturbed by other work); ratios are to the closed
form at the same batch size. Nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import pytorch_kinematics as pk
import torch

from tasks.arm import ArmTask, _fk_backend

# What a paper-configuration arm replication asks of FK (see docs/arm.md): 2e7 evaluations
# in generations of 100, plus the metric re-evaluations, 50 per filled cell of the 10062-cell
# grid every 4000 generations (50 times), in large batches.
LOOP_EVALS, LOOP_BATCH = 20_000_000, 100
METRIC_EVALS = 50 * 10062 * 50
FASTEST = "pk tensor API + compile, 4x4 fused, 4096-chunks"
CLOSED = "closed form: cumsum, cos, sin (baseline)"


def planar_fk(angles: torch.Tensor, lengths) -> torch.Tensor:
    """Closed-form planar FK: ``(B, n)`` relative angles -> ``(B, 2)`` end position."""
    lengths = torch.as_tensor(lengths, dtype=angles.dtype, device=angles.device)
    heading = torch.cumsum(angles, dim=1)
    return torch.stack([(lengths * torch.cos(heading)).sum(1), (lengths * torch.sin(heading)).sum(1)], 1)


def time_per_config(fn, x: torch.Tensor, block_s: float) -> float:
    """Mean time of ``fn(x)`` per row of ``x`` over one block of >= ``block_s`` s, in us."""
    calls, start = 0, time.perf_counter()
    while True:
        fn(x)
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= block_s and calls >= 2:
            return elapsed / calls / x.shape[0] * 1e6


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: one core)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 4096, 65536])
    parser.add_argument("--rounds", type=int, default=5,
                        help="timed rounds; each times every row once, a figure is its best round")
    parser.add_argument("--no-default-compile", action="store_true",
                        help="skip the torch.compile row with inductor's defaults (saves its compile)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    eager = ArmTask()
    rows, compile_s = candidates(eager, with_default_compile=not args.no_default_compile)
    print(f"torch {torch.__version__}, pytorch-kinematics {_version()}, {args.threads} thread(s), "
          f"{_cpu()}, float32")
    print("compile time: " + ", ".join(f"{k} {v:.1f} s" for k, v in compile_s.items()))
    inputs = {n: (torch.rand(n, 8) * 2 - 1) * math.pi for n in args.sizes}
    table = time_rows(rows, inputs, args.rounds)
    report(rows, table, inputs, eager.link_lengths, args.sizes)


def candidates(eager: ArmTask, with_default_compile: bool) -> tuple[list, dict[str, float]]:
    """The FK forms to time, as (label, function of ``(B, 8)`` angles), and the compile
    time of each compiled one."""
    compiled = ArmTask(compile_fk=True)
    lengths = eager.link_lengths
    kin = eager._kinematics_for(torch.device("cpu"), torch.float32)
    chain, end_index, end = kin.chain, kin.end_index, eager.end_link

    def plain(th):  # the README way: Transform3d of the end frame
        return chain.forward_kinematics(th).get_matrix()[:, :3, 3]

    def tensor_api(th):
        with torch.no_grad():
            return chain.forward_kinematics_tensor(th)[end_index, :, :3, 3]

    def rebuilt(th):  # what not caching the chain costs
        return pk.build_serial_chain_from_urdf(eager.urdf, end).forward_kinematics(th).get_matrix()[:, :3, 3]

    def compiled_fk(fn, backend):
        graph = torch.compile(fn, dynamic=False, fullgraph=True, backend=backend)

        def run(th):  # batch size symbolic: one graph for all sizes
            torch._dynamo.mark_dynamic(th, 0)
            return graph(th)
        start = time.perf_counter()
        run(torch.zeros(4, 8))
        return run, time.perf_counter() - start

    rows = [
        ("pk: chain rebuilt from URDF every call", rebuilt),
        ("pk: forward_kinematics -> Transform3d (plain)", plain),
        ("pk: forward_kinematics_tensor, no_grad", tensor_api),
    ]
    compile_s = {}
    if with_default_compile:
        fn, compile_s["inductor defaults"] = compiled_fk(tensor_api, "inductor")
        rows.append(("pk tensor API + torch.compile (inductor defaults)", fn))
    fused, compile_s["4x4 matmuls fused"] = compiled_fk(tensor_api, _fk_backend)

    def fused_chunks(th):  # chunks keep the per-frame intermediates in cache
        return torch.cat([fused(chunk.clone()) for chunk in th.split(4096)])
    rows.append((FASTEST, fused_chunks))
    start = time.perf_counter()
    compiled.evaluate(torch.zeros(4, 8))
    compile_s["ArmTask(compile_fk=True)"] = time.perf_counter() - start
    rows += [
        ("ArmTask.evaluate (FK + fitness + descriptor), eager", eager.evaluate),
        ("ArmTask.evaluate, compile_fk=True", compiled.evaluate),
        (CLOSED, lambda th: planar_fk(th, lengths)),
    ]
    return rows, compile_s


def time_rows(rows: list, inputs: dict[int, torch.Tensor], rounds: int) -> dict[str, list[float]]:
    """Each row's best time per configuration (us) at each batch size, over ``rounds``."""
    # Rounds interleave the rows, so that a burst of other work on the shared machine slows
    # one round of every row rather than all rounds of one row.
    for label, fn in rows:
        for x in inputs.values():
            fn(x)  # warm-up
    table = {label: [math.inf] * len(inputs) for label, _ in rows}
    for _ in range(rounds):
        for label, fn in rows:
            for i, x in enumerate(inputs.values()):
                table[label][i] = min(table[label][i], time_per_config(fn, x, 0.04))
    return table


def report(rows: list, table: dict[str, list[float]], inputs: dict[int, torch.Tensor], lengths,
           sizes: list[int]) -> None:
    """Print the table (ratios to the closed form, errors against float64), the speed-up of
    the fastest pytorch-kinematics path and a paper replication's FK time per form."""
    reference = {n: planar_fk(x.double(), lengths) for n, x in inputs.items()}
    base = table[CLOSED]
    plain_row = table["pk: forward_kinematics -> Transform3d (plain)"]
    width = max(len(label) for label, _ in rows)
    header = "  ".join(f"B={n:<6d} us  xCF" for n in sizes)
    print("\nFK cost per configuration (us) and ratio to the closed form (xCF)")
    print(f"{'':{width}}  {header}  max |err|")
    for label, fn in rows:
        cells = "  ".join(f"{t:8.3f} {t / b:5.1f}" for t, b in zip(table[label], base))
        out = fn(inputs[sizes[0]])
        out = out.descriptors * 2 - 1 if hasattr(out, "descriptors") else out[:, :2]
        err = (out.double() - reference[sizes[0]]).abs().max().item()
        print(f"{label:{width}}  {cells}  {err:.1e}")

    print("\nspeed-up of the fastest pytorch-kinematics path over the plain one: "
          + ", ".join(f"B={n}: {p / c:.1f}x" for n, p, c in zip(sizes, plain_row, table[FASTEST])))
    small, large = min(sizes), max(sizes)
    print(f"\nFK time of one paper-configuration replication ({LOOP_EVALS:.0e} evaluations at B={LOOP_BATCH} "
          f"timed as B={small}, {METRIC_EVALS:.1e} metric evaluations timed as B={large}):")
    for label in ("pk: forward_kinematics -> Transform3d (plain)",
                  "ArmTask.evaluate (FK + fitness + descriptor), eager",
                  "ArmTask.evaluate, compile_fk=True", CLOSED):
        t = table[label]
        total = (LOOP_EVALS * t[0] + METRIC_EVALS * t[-1]) * 1e-6
        print(f"  {label:{width}}  {total:6.0f} s")


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version() -> str:
    try:
        from importlib.metadata import version
        return version("pytorch-kinematics")
    except Exception:
        return "?"


if __name__ == "__main__":
    main()
