"""``TorchHexapodSimulator(compile=True)``: the step's own functions through torch.compile.

The seam between the eager and the compiled step: ``CompiledStep`` wraps the functions of
``torch_step.HexapodStep`` (the one formulation of the step, batch-last) with torch.compile and
pads the batch; nothing of the model is written here. Each function is compiled once and
called many times (``front``: dynamics, unconstrained step, constraint rows and the first
active-set pass's set-up; ``sweep``: one Gauss-Seidel sweep; ``gather``/``pass_setup``/
``pass_finish``: a later active-set pass; ``warm_start``: DART's rule's second solve;
``integrate``), with the batch dimension symbolic: one compilation serves every batch size.
Batches are padded to a multiple of 16, at least 32, so that the batch never equals one of
the model's sizes (at most 24) nor meets dynamo's 0/1 specialisation. Inductor's on-disk
caches (under ``TORCHINDUCTOR_CACHE_DIR``, default ``/tmp/torchinductor_$USER``) serve later
processes.
"""

from __future__ import annotations

import torch

MIN_BATCH = 32     # above every model size, so that a dimension >= 32 is a batch dimension
BATCH_ALIGN = 16   # one AVX-512 float32 vector


class CompiledStep:
    """``HexapodStep``'s kernels (``front``, ``pass_setup``, ``pass_finish``, ``sweep``,
    ``gather``, ``warm_start``, ``integrate``) compiled, with ``padded``/``pad_rows`` for the
    batch sizes they accept."""

    def __init__(self, step):
        self.front, self.pass_setup = _compiled(step.front), _compiled(step.pass_setup)
        self.pass_finish, self.sweep = _compiled(step.pass_finish), _compiled(step.sweep)
        self.integrate, self.warm_start = _compiled(step.integrate), _compiled(step.warm_start)
        # ``gather`` has two batch sizes, which dynamo would tie together if a call were
        # traced where they happen to be equal: always marked.
        self.gather = _compiled(step.gather, always_mark=True)

    @staticmethod
    def padded(batch: int) -> int:
        """The batch size a batch of ``batch`` controllers is padded to."""
        return max(MIN_BATCH, -(-batch // BATCH_ALIGN) * BATCH_ALIGN)

    def pad_rows(self, rows: torch.Tensor) -> torch.Tensor:
        """Row indices (n,) padded to ``padded(n)`` by repeating the last one."""
        count = rows.numel()
        extra = self.padded(count) - count
        return torch.cat([rows, rows[-1:].expand(extra)]) if extra else rows


def _compiled(fn, always_mark: bool = False):
    """``fn`` through torch.compile, its batch dimensions marked dynamic for the first call of
    each variant (the one that is traced; the variants are told apart by the Python
    scalars among the arguments); later calls hit its guards whatever their batch."""
    compiled = torch.compile(fn, fullgraph=True, dynamic=False)
    traced = set()

    def call(*args):
        variant = tuple(a for a in args if isinstance(a, (bool, int, float)))
        if always_mark or variant not in traced:
            _mark_batch(args)
            traced.add(variant)
        return compiled(*args)
    return call


def _mark_batch(args) -> None:
    """Marks every batch dimension dynamic: those of size >= ``MIN_BATCH`` (padded batches
    are >= 32, the model's own sizes at most 24)."""
    for x in args:
        if isinstance(x, torch.Tensor):
            for dim, size in enumerate(x.shape):
                if size >= MIN_BATCH:
                    torch._dynamo.mark_dynamic(x, dim)
        elif isinstance(x, (tuple, list)):
            _mark_batch(x)
