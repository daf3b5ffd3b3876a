"""Benchmarks: speed of the library and of the tasks, each printed as ratios against a
baseline timed in the same run (``python -m benchmarks.bench``, ``benchmarks.arm_bench``,
``benchmarks.hexapod_bench``, ``benchmarks.ray_bench``) and the prepared GPU check
(``benchmarks.gpu_check``). Committed outputs are in ``benchmarks/results/``; what they
measured, on which machine, is in the docs (docs/performance.md, docs/hexapod_performance.md)."""
