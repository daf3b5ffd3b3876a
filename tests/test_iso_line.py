"""Iso+line variation (Vassiliades & Mouret 2018) against its definition: with no line step
the offspring are the parents plus N(0, iso^2) per gene, with no isotropic step they lie on
the line to their second parent at a N(0, line^2) distance, the second parents are a
permutation of the batch; tested at fixed seeds with proper tests (Kolmogorov-Smirnov)."""

from __future__ import annotations

import pytest
import torch
from scipy import stats

from dgtorch.variation import IsoLineVariation, iso_line_variation, make_mutation

ALPHA = 1e-3  # each test: a true operator fails one in a thousand seeds


def parents(rows: int = 400, genes: int = 6, seed: int = 0) -> torch.Tensor:
    """Genotypes away from the bounds, where clipping never acts for these sigmas."""
    return 0.3 + 0.4 * torch.rand(rows, genes, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_without_the_line_step_it_adds_isotropic_normals():
    x = parents()
    steps = (iso_line_variation(x, iso_sigma=0.02, line_sigma=0.0, generator=torch.Generator().manual_seed(1)) - x)
    assert stats.kstest((steps / 0.02).reshape(-1).numpy(), "norm").pvalue > ALPHA


def test_without_the_isotropic_step_offspring_lie_on_the_line_to_a_second_parent():
    x = parents(rows=300, seed=2)
    child = iso_line_variation(x, iso_sigma=0.0, line_sigma=0.2, generator=torch.Generator().manual_seed(3))
    # the second parents: the same permutation drawn first from the same generator
    order = torch.randperm(300, generator=torch.Generator().manual_seed(3))
    moved = order != torch.arange(300)  # a row the permutation keeps is its own partner: no line step
    assert torch.equal(child[~moved], x[~moved])
    x, child, y = x[moved], child[moved], x[order][moved]
    t = (child - x) / (y - x)  # one factor per row, the same for every gene
    assert torch.allclose(t, t[:, :1].expand_as(t), atol=1e-9)
    assert stats.kstest((t[:, 0] / 0.2).numpy(), "norm").pvalue > ALPHA


def test_it_stays_in_bounds_is_seeded_and_keeps_dtype_and_shape():
    x = torch.rand(50, 4, generator=torch.Generator().manual_seed(4))
    variation = make_mutation("iso-line", rate=0.1, sigma=0.5)
    assert isinstance(variation, IsoLineVariation) and variation.config() == {"name": "iso-line", "iso_sigma": 0.5,
                                                                              "line_sigma": 0.2}
    a = variation(x, torch.Generator().manual_seed(5))
    b = variation(x, torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and a.dtype == x.dtype and a.shape == x.shape
    assert bool(((a >= 0) & (a <= 1)).all()) and not torch.equal(a, x)
    with pytest.raises(ValueError, match="iso"):
        IsoLineVariation(iso_sigma=-1.0)
    with pytest.raises(ValueError, match="line"):
        iso_line_variation(x, line_sigma=float("nan"))


def test_a_loop_runs_with_it():
    from toy_tasks import ReadOutTask

    from dgtorch.variants import build_loop

    loop = build_loop("deep-grid", ReadOutTask(), mutation="iso-line", sigma=0.05, batch_size=16, init_size=32)
    loop.run(200)
    assert isinstance(loop.mutation, IsoLineVariation) and len(loop.container) > 0
