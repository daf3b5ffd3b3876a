"""How much memory a device has free, and refusing sizes that cannot fit before allocating.

The checks compare a lower bound of what an allocation needs with the memory that is
free now (``MemAvailable`` and the cgroup's limit on Linux, ``torch.cuda.mem_get_info``
on CUDA), so a request that cannot fit (``--batch-size 1e9``, a million replications)
fails at once with a ``MemoryError`` that names the setting, instead of growing until
the operating system kills the process. A size that passes may still fail later: the
bounds leave out what the task allocates.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

GIB = 1 << 30


def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cgroup_available() -> int | None:
    """What the process's cgroup (v2) still allows, when it sets a limit."""
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit == "max":
            return None
        used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
        return max(0, int(limit) - used)
    except (OSError, ValueError):
        return None


def available_memory_bytes(device: torch.device | str) -> int | None:
    """Bytes that ``device`` can still allocate: for the CPU the smaller of the kernel's
    ``MemAvailable`` and the cgroup's remaining limit (the physical RAM where neither is
    known), for CUDA the GPU's free memory; None where it is not known."""
    device = torch.device(device)
    if device.type == "cpu":
        known = [value for value in (_meminfo_available(), _cgroup_available()) if value is not None]
        if known:
            return min(known)
        try:
            return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
        except (AttributeError, OSError, ValueError):  # not a POSIX system
            return None
    if device.type == "cuda":
        try:
            return torch.cuda.mem_get_info(device)[0]
        except (AssertionError, RuntimeError):  # no CUDA: the allocation raises its own error
            return None
    return None


def check_fits(needed: int, device: torch.device | str, what: str, advice: str) -> None:
    """Raise ``MemoryError`` when ``needed`` bytes exceed what ``device`` has free.

    Args:
        needed: a lower bound of the allocation's bytes.
        what: the allocation, as the message's subject ("a generation of 1e9 offspring").
        advice: what to change.
    """
    free = available_memory_bytes(device)
    if free is None or needed <= free:
        return
    raise MemoryError(f"{what} needs at least {needed / GIB:.2f} GiB, more than the {free / GIB:.2f} GiB "
                      f"free on {torch.device(device)}: {advice}")


def evaluation_rows_bytes(rows: int, genotype_dim: int, descriptor_dim: int, dtype: torch.dtype) -> int:
    """A lower bound of the bytes a batch of ``rows`` evaluations holds at once: four
    genotype-sized tensors (parents, offspring, the mutation's draws, the phenotypes) and
    the mutation's mask, fitness, descriptors, validity and the int64 indices that route
    them. The task's own buffers come on top (a noisy Rastrigin generation of a million
    rows peaks at about twice this bound)."""
    item = dtype.itemsize
    return rows * (4 * genotype_dim * item + genotype_dim + (1 + descriptor_dim) * item + 1 + 2 * 8)


__all__ = ["available_memory_bytes", "check_fits", "evaluation_rows_bytes"]
