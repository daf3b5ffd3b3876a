"""Smoke test of the built wheel, run by .ci/run in a fresh venv holding only torch, numpy
and the wheel, as ``python -I wheel_smoke.py`` from a temporary folder (so the checkout is
not on the path).

It checks that dgtorch is the installed copy, that the harness's packages are absent (the
library must not need them), and runs (a) a container loop by hand and (b) an ask/tell
loop on closed-form toy tasks.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
import sysconfig
from pathlib import Path

import torch

import dgtorch
from dgtorch import CartesianGrid, DeepGrid, polynomial_mutation
from dgtorch.kernels import native_available


def check_installed() -> None:
    site = Path(sysconfig.get_paths()["purelib"]).resolve()
    where = Path(dgtorch.__file__).resolve()
    assert where.is_relative_to(site), f"dgtorch imported from {where}, not from the venv's {site}"
    assert Path(sys.prefix).resolve() != Path(sys.base_prefix).resolve(), "not running in a venv"
    for name in ("tensorboard", "matplotlib", "pytorch_kinematics", "scipy", "tasks"):
        assert importlib.util.find_spec(name) is None, f"{name} is importable: the smoke venv is not bare"
    sources = sorted(p.name for p in (where.parent / "native").glob("*.[ch]"))
    assert "containers.c" in sources and "grid.h" in sources, f"native sources missing from the wheel: {sources}"
    print(f"dgtorch {dgtorch.__version__} from {where.parent}; torch {torch.__version__}; "
          f"native sources {sources}")


def toy_evaluate(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, G) genotypes in [0, 1] -> fitness (B,) in [-1, 0] and descriptors (B, 2) in [0, 1]."""
    fitness = -((x - 0.5) ** 2).mean(dim=1) * 4
    half = x.shape[1] // 2
    descriptors = torch.stack([x[:, :half].mean(dim=1), x[:, half:].mean(dim=1)], dim=1)
    return fitness, descriptors


def container_loop() -> None:
    g = torch.Generator().manual_seed(0)
    archive = DeepGrid(CartesianGrid((20, 20)), depth=8, genotype_dim=6)
    x = torch.rand(100, 6, generator=g)
    archive.add(x, *toy_evaluate(x), generator=g)
    filled = [int(archive.filled().sum())]
    for _ in range(30):
        parents = archive.sample(64, generator=g)
        children = polynomial_mutation(parents.genotypes, rate=0.2, generator=g)
        archive.add(children, *toy_evaluate(children), generator=g)
        filled.append(int(archive.filled().sum()))
    assert filled[0] > 0 and filled[-1] > filled[0], f"filled cells did not grow: {filled}"
    assert all(b >= a for a, b in zip(filled, filled[1:])), f"a Deep-Grid cell emptied: {filled}"
    best = archive.best_fitness()
    assert torch.isfinite(best[archive.filled()]).all() and bool((best[archive.filled()] <= 0).all())
    native = native_available()
    assert native or shutil.which("cc") is None, "a C compiler is here but the native kernels did not build"
    print(f"(a) container loop: filled cells {filled[0]} -> {filled[-1]} of 400 (native kernels: {native})")


class ToyTask:
    """A task for ask/tell: no ``evaluate``, the caller evaluates."""

    name = "toy"
    genotype_dim = 6
    descriptor_dim = 2
    fitness_range = (-1.0, 0.0)
    grid = CartesianGrid((20, 20))

    def phenotype(self, genotypes: torch.Tensor) -> torch.Tensor:
        return genotypes


def ask_tell_loop() -> None:
    from dgtorch import AskTell, build_loop

    driver = AskTell(build_loop("deep-grid", ToyTask(), batch_size=32))
    told, filled = 0, []
    for _ in range(20):
        genotypes = driver.ask()
        assert genotypes.ndim == 2 and genotypes.shape[1] == ToyTask.genotype_dim and genotypes.shape[0] > 0
        assert bool(((genotypes >= 0) & (genotypes <= 1)).all())
        fitness, descriptors = toy_evaluate(genotypes)
        driver.tell(fitness, descriptors)
        told += genotypes.shape[0]
        filled.append(int(driver.container.filled().sum()))
    evaluations = driver.evaluations
    assert evaluations.dtype == torch.long and evaluations.shape == (1,), evaluations
    assert int(evaluations.sum()) == told, f"evaluations {evaluations.tolist()} != {told} rows told"
    assert filled[-1] > filled[0] > 0, f"filled cells did not grow: {filled}"
    # invalid rows are rejected, not inserted
    genotypes = driver.ask()
    fitness, descriptors = toy_evaluate(genotypes)
    driver.tell(fitness, descriptors, valid=torch.zeros(genotypes.shape[0], dtype=torch.bool))
    assert int(driver.container.filled().sum()) == filled[-1]
    print(f"(b) ask/tell: {told:,} evaluations, filled cells {filled[0]} -> {filled[-1]} of 400")


def main() -> int:
    torch.set_num_threads(1)
    check_installed()
    container_loop()
    ask_tell_loop()
    print("wheel smoke: OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
