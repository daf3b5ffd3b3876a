"""Building, caching and loading the native kernels, and the switch that turns them off.

The C sources beside this file are compiled on first use with ``$CC`` (else ``cc``) into
``$DGTORCH_CACHE`` (default ``~/.cache/dgtorch``), one shared library per source hash,
and loaded with ``ctypes`` (``build_shared``; other native code, e.g. the hexapod's native
step, builds its own library with it). A build that fails (no compiler, read-only disk)
warns once; the callers then take the torch path.

The library names are predictable (the hash is of public sources), so the cache trusts
nothing it did not write: the folder and every file must be ours and not writable by group
or others, files are opened without following links, and a library loads only when its
bytes match the sha256 recorded beside it at build time; the verified bytes themselves are
what is loaded (a private copy), so nothing can be swapped in between. Anything refused is
rebuilt (in the cache, or privately when the folder is refused) with one warning.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import os
import platform
import shutil
import stat
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Iterator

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
def switched(enabled: bool) -> Iterator[None]:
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


class _Refused(Exception):
    """A cache folder or file that someone else could have written; the message names it and why."""


def _untrusted(info: os.stat_result) -> str | None:
    """Why a folder or file with this status could hold another user's code (None: only we,
    or root, could have written it)."""
    if info.st_uid != os.geteuid():
        return f"owned by uid {info.st_uid}, not you (uid {os.geteuid()})"
    if info.st_mode & 0o022:
        return f"writable by group or others (mode {stat.S_IMODE(info.st_mode):#o})"
    return None


def _cache_folder() -> Path:
    """The cache folder, created (mode 0700) if missing. A shared sticky folder (a 1777
    like /tmp, where others cannot move our entries) holds our own ``dgtorch-<uid>``
    subfolder instead of our files; any other folder must be ours and not writable by group
    or others, else _Refused. Links in the path are resolved once: we use what we checked."""
    root = Path(os.path.realpath(_cache_dir()))
    root.mkdir(mode=0o700, parents=True, exist_ok=True)
    info = os.stat(root)
    if info.st_mode & stat.S_ISVTX and info.st_mode & 0o022:
        root = root / f"dgtorch-{os.geteuid()}"
        with contextlib.suppress(FileExistsError):
            os.mkdir(root, 0o700)
        info = os.lstat(root)
    if not stat.S_ISDIR(info.st_mode):
        raise _Refused(f"{root}: not a folder (a link or a file)")
    reason = _untrusted(info)
    if reason:
        raise _Refused(f"{root}: {reason}")
    return root


def _read_trusted(path: Path) -> bytes:
    """The bytes of a cache file that only we could have written, checked on the opened
    file itself (no link followed, no gap between check and read); _Refused otherwise,
    FileNotFoundError when there is none."""
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as error:
        if error.errno in (errno.ELOOP, errno.EMLINK):  # O_NOFOLLOW met a link (Linux, BSD)
            raise _Refused(f"{path}: a symbolic link") from None
        raise
    with os.fdopen(fd, "rb") as file:
        info = os.fstat(file.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise _Refused(f"{path}: not a regular file")
        reason = _untrusted(info)
        if reason:
            raise _Refused(f"{path}: {reason}")
        return file.read()


def _record(library: Path) -> Path:
    """Where the sha256 of a library's bytes is recorded (``sha256sum -c`` reads it)."""
    return library.with_name(library.name + ".sha256")


def _cached(library: Path) -> bytes | None:
    """The cached library's bytes when they match the digest recorded at build time; None
    when none is cached. A truncated, damaged or planted file is _Refused, never loaded."""
    try:
        data = _read_trusted(library)
    except FileNotFoundError:
        return None
    record = _record(library)
    try:
        recorded = _read_trusted(record).decode("ascii", "replace").split()[:1]
    except FileNotFoundError:
        raise _Refused(f"{library}: no digest record ({record.name})") from None
    if recorded != [hashlib.sha256(data).hexdigest()]:
        raise _Refused(f"{library}: its sha256 does not match its record {record.name} "
                       f"(truncated, damaged or replaced)")
    return data


def _write_atomic(path: Path, data: bytes, mode: int) -> None:
    """Write a cache file under a unique temporary name, then rename it into place: readers
    see the old file or the new one, never part of one."""
    fd, partial = tempfile.mkstemp(prefix=f".{path.name}-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
            os.fchmod(file.fileno(), mode)  # exact mode, whatever the umask
        os.replace(partial, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(partial)
        raise


def _publish(library: Path, data: bytes) -> None:
    """Cache a library we built: its record first, so a process starting meanwhile finds no
    library (and builds) rather than a library without its record (and warns)."""
    _write_atomic(_record(library), f"{hashlib.sha256(data).hexdigest()}  {library.name}\n".encode(), 0o644)
    _write_atomic(library, data, 0o755)


def _compile(compiler: str, flags: list[str], folder: Path, sources: list[str], workdir: Path) -> bytes:
    """Compile ``sources`` into a fresh private (0700) folder under ``workdir`` and return
    the library's bytes; nobody else can touch the output between the compiler and us."""
    with tempfile.TemporaryDirectory(prefix=".dgtorch-build-", dir=workdir) as private:
        output = os.path.join(private, "library.so")
        result = subprocess.run([compiler, *flags, *(str(folder / file) for file in sources),
                                 "-o", output, "-lm"],
                                check=False, capture_output=True, text=True, timeout=120)
        if result.returncode != 0:
            raise RuntimeError(f"{compiler} failed: {result.stderr.strip()[:500]}")
        with open(output, "rb") as file:
            return file.read()


def _load(data: bytes, workdir: Path) -> ctypes.CDLL:
    """Load exactly these (verified) bytes: written to a new file (O_EXCL) in a fresh private
    folder under ``workdir``, loaded, then removed (the loaded library stays mapped), so no
    file can be swapped in between our check and the dynamic loader."""
    with tempfile.TemporaryDirectory(prefix=".dgtorch-load-", dir=workdir) as private:
        path = os.path.join(private, "library.so")
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o700)
        with os.fdopen(fd, "wb") as file:
            file.write(data)
        return ctypes.CDLL(path)


def _build_privately(compiler: str, flags: list[str], folder: Path, sources: list[str],
                     refused: _Refused) -> ctypes.CDLL:
    """Build and load in a fresh private temporary folder, removed afterwards, when the
    cache folder is refused: nothing is cached, nothing untrusted is read."""
    try:
        with tempfile.TemporaryDirectory(prefix="dgtorch-") as private:
            lib = _load(_compile(compiler, flags, folder, sources, Path(private)), Path(private))
    except (OSError, RuntimeError, subprocess.SubprocessError) as error:
        raise RuntimeError(f"refused the cache folder {refused}, and a private build failed: {error}") from error
    warnings.warn(f"dgtorch: refusing native cache folder {refused}; built the library privately "
                  f"for this process (not cached)", RuntimeWarning, stacklevel=3)
    return lib


def _rebuild(compiler: str, flags: list[str], folder: Path, sources: list[str], library: Path,
             refused: _Refused | None) -> bytes:
    """Build a library into the cache, over a refused one if any; a failure after a refusal
    says both (the caller warns once)."""
    try:
        data = _compile(compiler, flags, folder, sources, library.parent)
        _publish(library, data)
    except (OSError, RuntimeError, subprocess.SubprocessError) as error:
        if refused is None:
            raise
        raise RuntimeError(f"refused the cached library {refused}, and rebuilding failed: {error}") from error
    return data


def build_shared(name: str, folder: Path, sources: list[str], headers: list[str], flags: list[str]) -> ctypes.CDLL:
    """Compile ``sources`` (and the ``headers`` they include, both in ``folder``) into one
    shared library ``<name>-<hash>.so`` in the cache folder, unless a build of the same
    sources, flags, compiler and machine is already there, and load it. The file name
    carries a hash of everything that goes into the build, so a stale build is never
    loaded; the hash is no secret, so a cached library is loaded only when the folder and
    file are ours and its bytes match their record (``_cached``), else it is rebuilt with
    one RuntimeWarning. Builds are renamed into place (processes building at once never
    load a half file). Raises RuntimeError (no compiler, compiler error) or OSError
    (cache not writable)."""
    compiler = os.environ.get("CC", "cc")
    if shutil.which(compiler) is None:
        raise RuntimeError(f"no C compiler ({compiler!r} is not on PATH)")
    folder = Path(folder)
    source = b"".join((folder / file).read_bytes() for file in [*sources, *headers])
    key = hashlib.sha256(source + " ".join([compiler, *flags, platform.machine()]).encode()).hexdigest()[:16]
    try:
        cache = _cache_folder()
    except _Refused as error:
        return _build_privately(compiler, flags, folder, sources, error)
    library = cache / f"{name}-{key}.so"
    refused = None
    try:
        data = _cached(library)
    except _Refused as error:
        data, refused = None, error
    if data is None:
        data = _rebuild(compiler, flags, folder, sources, library, refused)
    lib = _load(data, cache)
    if refused is not None:
        warnings.warn(f"dgtorch: refusing cached native library {refused}; rebuilt it",
                      RuntimeWarning, stacklevel=2)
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
    "draw_filled": (True, "iii" + "p" * 5, False),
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
    for t in tensors:
        if not t.is_cpu or (t.is_floating_point() and t.dtype not in SUFFIX):
            return False
    return library() is not None



SUFFIX = {torch.float32: "f32", torch.float64: "f64"}


def ptr(tensor: torch.Tensor | None) -> int | None:
    """A tensor's data address for a kernel argument (None: a NULL pointer)."""
    return None if tensor is None else tensor.data_ptr()


def require(condition: bool, what: str) -> None:
    if not condition:
        raise ValueError(f"native kernel: {what}")
