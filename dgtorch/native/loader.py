"""Building, caching and loading the native kernels, and the switch that turns them off.

The C sources beside this file are compiled on first use with ``$CC`` (else ``cc``) into
``$DGTORCH_CACHE`` (default ``~/.cache/dgtorch``), one shared library per source hash,
and loaded with ``ctypes`` (``build_shared``; other native code, e.g. the hexapod's native
step, builds its own library with it). A build that fails (no compiler, read-only disk)
warns once; the callers then take the torch path.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch

from dgtorch.keys import SAMPLE_BITS

_FOLDER = Path(__file__).parent
_SOURCES = ["containers.c", "adaptive.c", "drift.c", "noise.c"]  # one library
_HEADERS = ["adaptive.h", "grid.h", "hash.h"]  # shared by the sources
FLAGS = ["-O3", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-shared"]

# Constants the C sources share with Python, defined once (here, or in the module named)
# and passed to the compiler as -D flags; the C side stops with #error without them.
TABLE_BLOCK = 8  # the sample table's slots per block (adaptive.h; native/adaptive.py)
DEFINES = {"DGTORCH_SAMPLE_BITS": SAMPLE_BITS,  # sample-number bits of a noise key (dgtorch.keys)
           "DGTORCH_TABLE_BLOCK": TABLE_BLOCK}

_library = None  # the loaded ctypes library, once built
_failure: str | None = None  # why it could not be built, once tried
_enabled = os.environ.get("DGTORCH_NATIVE", "1").strip().lower() not in ("0", "off", "false", "no")


def set_enabled(enabled: bool) -> None:
    """Turn the native kernels on or off for this process (tests compare both paths)."""
    global _enabled
    _enabled = bool(enabled)


@contextlib.contextmanager
def switched(enabled: bool):
    """``with switched(False): ...`` runs a block with the kernels off (or on), then
    restores the previous setting; benchmarks and tests time or compare both paths."""
    before = _enabled
    set_enabled(enabled)
    try:
        yield
    finally:
        set_enabled(before)


def _cache_dir() -> Path:
    root = os.environ.get("DGTORCH_CACHE")
    if root:
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dgtorch"


def build_shared(name: str, folder: Path, sources: list[str], headers: list[str], flags: list[str]) -> ctypes.CDLL:
    """Compile ``sources`` (and the ``headers`` they include, both in ``folder``) into one
    shared library ``<name>-<hash>.so`` in the cache folder, unless a build of the same
    sources, flags, compiler and machine is already there, and load it. The build goes to
    a temporary file renamed into place (processes building at once never load a half
    file). The file name carries a hash of everything that goes into the build, so a
    stale build is never loaded. Raises RuntimeError (no compiler, compiler error) or
    OSError (cache not writable)."""
    compiler = os.environ.get("CC", "cc")
    if shutil.which(compiler) is None:
        raise RuntimeError(f"no C compiler ({compiler!r} is not on PATH)")
    folder = Path(folder)
    source = b"".join((folder / file).read_bytes() for file in [*sources, *headers])
    key = hashlib.sha256(source + " ".join([compiler, *flags, platform.machine()]).encode()).hexdigest()[:16]
    cache = _cache_dir()
    library = cache / f"{name}-{key}.so"
    if not library.exists():
        cache.mkdir(parents=True, exist_ok=True)
        # Build beside the target and rename: processes building at once never load a half file.
        fd, partial = tempfile.mkstemp(suffix=".so", dir=cache)
        os.close(fd)
        try:
            result = subprocess.run([compiler, *flags, *(str(folder / file) for file in sources),
                                     "-o", partial, "-lm"],
                                    capture_output=True, text=True, timeout=120)
            if result.returncode != 0:
                raise RuntimeError(f"{compiler} failed: {result.stderr.strip()[:500]}")
            os.replace(partial, library)
        finally:
            if os.path.exists(partial):
                os.unlink(partial)
    lib = ctypes.CDLL(str(library))
    return lib


def _build() -> ctypes.CDLL:
    defines = [f"-D{name}={value}" for name, value in DEFINES.items()]
    lib = build_shared("kernels", _FOLDER, _SOURCES, _HEADERS, FLAGS + defines)
    kinds = {"i": ctypes.c_int64, "p": ctypes.c_void_p, "d": ctypes.c_double, "f": FETCH}
    for name, (returns, signature, typed) in _SIGNATURES.items():
        for function_name in [f"{name}_{suffix}" for suffix in SUFFIX.values()] if typed else [name]:
            function = getattr(lib, function_name)
            function.restype = ctypes.c_int64 if returns else None
            # Declared argument types let calls pass plain ints (pointers included), which
            # ctypes converts faster than wrapper objects: calls come every generation.
            function.argtypes = [kinds[k] for k in signature]
    return lib


# Argument kinds of each kernel, as in the C sources: i = int64, p = pointer, d = double,
# f = FETCH callback.
# (returns int64, argument kinds, one version per float dtype) of each kernel.
_SIGNATURES = {
    "deep_grid_insert": (True, "iiiii" + "p" * 16, True),
    "map_elites_insert": (True, "iiii" + "p" * 14, True),
    "roulette": (False, "ii" + "p" * 6, True),
    "cartesian_index": (False, "ii" + "p" * 4 + "i" + "p", True),
    "adaptive_advance": (True, "iiiiii" + "p" * 24 + "i" + "p" * 4 + "i" + "p" * 11, True),
    "sample_table_insert": (True, "iiii" + "p" * 12, True),
    "running_sums": (True, "ii" + "p" * 6, True),
    "keyed_box_muller_inputs": (False, "iipdpp", False),
    "adaptive_drift_run": (True, "i" * 10 + "p" * 21 + "pi" + "p" * 5 + "pipp" + "f" + "p" * 6 + "ipp", True),
}
FETCH = ctypes.CFUNCTYPE(ctypes.c_int64, ctypes.c_int64)  # the drift kernel's sample callback


def library() -> ctypes.CDLL | None:
    """The loaded kernels, building them on first call; None when disabled or unbuildable."""
    global _library, _failure
    if not _enabled:
        return None
    if _library is None and _failure is None:
        try:
            _library = _build()
        except (OSError, RuntimeError, subprocess.SubprocessError) as error:
            _failure = str(error)
            warnings.warn(f"dgtorch: native CPU kernels unavailable ({_failure}); using the torch "
                          f"path, which gives the same results more slowly", RuntimeWarning, stacklevel=3)
    return _library


def usable(*tensors: torch.Tensor) -> bool:
    """Whether the kernels can serve these tensors: on the CPU, float32/float64 where
    floating point, kernels built (other dtypes and devices take the torch path)."""
    return all(t.device.type == "cpu" and (not t.is_floating_point() or t.dtype in SUFFIX)
               for t in tensors) and library() is not None



SUFFIX = {torch.float32: "f32", torch.float64: "f64"}


def ptr(tensor: torch.Tensor | None) -> int | None:
    """A tensor's data address for a kernel argument (None: a NULL pointer)."""
    return None if tensor is None else tensor.data_ptr()


def require(condition: bool, what: str) -> None:
    if not condition:
        raise ValueError(f"native kernel: {what}")
