"""The native-kernel cache trusts nothing it did not write (``dgtorch/native/loader.py``).

A cached library is loaded only when its folder and file are ours, not writable by group or
others, and its bytes match the sha256 recorded at build time; anything else is rebuilt
(in the cache, or privately when the folder is refused) with one RuntimeWarning. Each test
points ``DGTORCH_CACHE`` at its own tmp_path and builds a one-function probe library with
``build_shared`` (fast), with real files, real compilers and, where a bad load would kill
or compromise the process (a truncated library, a planted constructor), a real subprocess.
"""

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from dgtorch.native import loader

ROOT = Path(__file__).resolve().parents[1]
needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc) on PATH")
needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="chown to another uid needs root")
OTHER_UID = 12345
PROBE = "long probe_answer(void) { return 42; }\n"
PLANTED = """#include <stdio.h>
__attribute__((constructor)) static void planted(void) {
    FILE *f = fopen(MARKER, "w");
    if (f) { fputs("constructor ran", f); fclose(f); }
}
long probe_answer(void) { return 666; }
"""
# The subprocess's build: prints the probe's answer; warnings go to stderr.
LOAD = ("import ctypes, sys; from pathlib import Path; from dgtorch.native import loader; "
        "lib = loader.build_shared('probe', Path(sys.argv[1]), ['probe.c'], [], loader.FLAGS); "
        "lib.probe_answer.restype = ctypes.c_long; print(lib.probe_answer())")


@pytest.fixture
def cache(monkeypatch, tmp_path) -> Path:
    """This test's cache folder (not created: the loader makes it), and the default cc."""
    folder = Path(os.path.realpath(tmp_path)) / "cache"  # as the loader names it: links resolved
    monkeypatch.setenv("DGTORCH_CACHE", str(folder))
    monkeypatch.delenv("CC", raising=False)
    return folder


@pytest.fixture
def sources(tmp_path) -> Path:
    folder = tmp_path / "src"
    folder.mkdir()
    (folder / "probe.c").write_text(PROBE)
    return folder


@pytest.fixture
def counting_cc(monkeypatch, tmp_path) -> Path:
    """``CC`` set to a wrapper of cc that counts its calls (lines of the returned file) and
    fails, as a broken compiler, while ``$PROBE_CC_FAIL`` is set."""
    calls = tmp_path / "cc-calls"
    wrapper = tmp_path / "counting-cc"
    wrapper.write_text(f'#!/bin/sh\necho call >> "{calls}"\n'
                       f'if [ -n "$PROBE_CC_FAIL" ]; then echo "broken compiler" >&2; exit 1; fi\n'
                       f'exec cc "$@"\n')
    wrapper.chmod(0o755)
    monkeypatch.setenv("CC", str(wrapper))
    return calls


def build(sources: Path) -> ctypes.CDLL:
    return loader.build_shared("probe", sources, ["probe.c"], [], loader.FLAGS)


def answer(lib: ctypes.CDLL) -> int:
    lib.probe_answer.restype = ctypes.c_long
    return lib.probe_answer()


def quietly_built(sources: Path) -> tuple[int, list[str]]:
    """The probe's answer and the RuntimeWarnings its build gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = answer(build(sources))
    return result, [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]


def cached_files(folder: Path) -> tuple[Path, Path]:
    """The one cached probe library in ``folder`` and its record."""
    (library,) = folder.glob("probe-*.so")
    return library, library.with_name(library.name + ".sha256")


def load_in_subprocess(sources: Path) -> subprocess.CompletedProcess:
    """Run the probe's build_shared in a fresh Python (same environment, so same cache)."""
    return subprocess.run([sys.executable, "-W", "always::RuntimeWarning", "-c", LOAD, str(sources)],
                          check=False, capture_output=True, text=True, cwd=ROOT, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def planted_library(tmp_path: Path) -> tuple[Path, Path]:
    """A library whose constructor writes a marker file when loaded (and the marker's path),
    checked once by loading it on purpose in a subprocess: the marker appears."""
    marker = tmp_path / "constructor-ran"
    source = tmp_path / "planted.c"
    source.write_text(PLANTED)
    planted = tmp_path / "planted.so"
    subprocess.run(["cc", "-shared", "-fPIC", f'-DMARKER="{marker}"', str(source), "-o", str(planted)],
                   check=True, timeout=120)
    subprocess.run([sys.executable, "-c", f"import ctypes; ctypes.CDLL({str(planted)!r})"], check=True, timeout=60)
    assert marker.exists(), "the planted constructor does not run even when loaded on purpose"
    marker.unlink()
    return planted, marker


def assert_rebuilt(library: Path, record: Path, good: bytes) -> None:
    """The cached library is our build again, matching its record, ours and not loose."""
    assert library.read_bytes() == good
    assert record.read_text().split()[0] == hashlib.sha256(good).hexdigest()
    info = library.lstat()
    assert info.st_uid == os.geteuid() and not info.st_mode & 0o022


@needs_cc
def test_build_is_recorded_then_loaded_from_the_cache_without_compiling(cache, sources, counting_cc):
    assert quietly_built(sources) == (42, [])
    library, record = cached_files(cache)
    assert sorted(p.name for p in cache.iterdir()) == [library.name, record.name]  # no leftovers
    assert (cache.stat().st_mode & 0o777) == 0o700
    assert record.read_text() == f"{hashlib.sha256(library.read_bytes()).hexdigest()}  {library.name}\n"
    direct = cache.parent / "direct.so"  # the same flags by hand: the cache changes no bit
    subprocess.run(["cc", *loader.FLAGS, str(sources / "probe.c"), "-o", str(direct), "-lm"], check=True, timeout=120)
    assert library.read_bytes() == direct.read_bytes()
    assert quietly_built(sources) == (42, [])
    assert len(counting_cc.read_text().splitlines()) == 1  # the second build_shared compiled nothing


@needs_cc
@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
def test_a_damaged_cached_library_is_rebuilt_never_loaded(cache, sources, damage):
    build(sources)
    library, record = cached_files(cache)
    good = library.read_bytes()
    library.write_bytes({"truncated": good[: len(good) // 2], "garbage": os.urandom(len(good)), "empty": b""}[damage])
    done = load_in_subprocess(sources)  # a load of a truncated library would SIGBUS it
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["42"]
    assert "refusing cached native library" in done.stderr and "does not match its record" in done.stderr
    assert done.stderr.count("RuntimeWarning") == 1
    assert_rebuilt(library, record, good)


@needs_cc
@pytest.mark.parametrize("record_kind", ["missing", "stale", "garbage"])
def test_a_planted_library_never_runs_its_constructor(cache, sources, tmp_path, record_kind):
    build(sources)
    library, record = cached_files(cache)
    good = library.read_bytes()
    planted, marker = planted_library(tmp_path)
    shutil.copyfile(planted, library)  # under the predicted name, ours (a same-owner plant)
    if record_kind == "missing":
        record.unlink()
    elif record_kind == "garbage":
        record.write_text("not a digest\n")
    done = load_in_subprocess(sources)
    assert done.returncode == 0, done.stderr
    assert not marker.exists(), "the planted library was loaded"
    assert done.stdout.split() == ["42"] and "refusing cached native library" in done.stderr
    assert ("no digest record" if record_kind == "missing" else "does not match its record") in done.stderr
    assert_rebuilt(library, record, good)


@needs_cc
@needs_root
def test_a_library_planted_by_another_user_with_a_matching_record_is_refused(cache, sources, tmp_path):
    """The attack the names invite: the hash is public, so another user can plant a library
    and a correct record under the predicted names; their owner gives them away."""
    build(sources)
    library, record = cached_files(cache)
    good = library.read_bytes()
    planted, marker = planted_library(tmp_path)
    shutil.copyfile(planted, library)
    record.write_text(f"{hashlib.sha256(planted.read_bytes()).hexdigest()}  {library.name}\n")
    os.chown(library, OTHER_UID, OTHER_UID)
    os.chown(record, OTHER_UID, OTHER_UID)
    done = load_in_subprocess(sources)
    assert done.returncode == 0, done.stderr
    assert not marker.exists(), "the planted library was loaded"
    assert done.stdout.split() == ["42"]
    assert f"owned by uid {OTHER_UID}, not you" in done.stderr and str(library) in done.stderr
    assert_rebuilt(library, record, good)


@needs_cc
@needs_root
@pytest.mark.parametrize("which", ["library", "record"])
def test_a_cache_file_owned_by_another_user_is_refused(cache, sources, which):
    build(sources)
    library, record = cached_files(cache)
    good = library.read_bytes()
    culprit = library if which == "library" else record
    os.chown(culprit, OTHER_UID, OTHER_UID)
    result, caught = quietly_built(sources)
    assert result == 42 and len(caught) == 1
    assert f"refusing cached native library {culprit}: owned by uid {OTHER_UID}, not you" in caught[0]
    assert_rebuilt(library, record, good)
    assert record.stat().st_uid == os.geteuid()


@needs_cc
@pytest.mark.parametrize("which", ["library", "record"])
def test_a_loose_or_linked_cache_file_is_refused(cache, sources, tmp_path, which):
    build(sources)
    library, record = cached_files(cache)
    good = library.read_bytes()
    culprit = library if which == "library" else record
    culprit.chmod(0o666)
    result, caught = quietly_built(sources)
    assert result == 42 and len(caught) == 1 and f"{culprit}: writable by group or others (mode 0o666)" in caught[0]
    assert_rebuilt(library, record, good)
    elsewhere = tmp_path / "elsewhere"  # a link to good bytes is still a link
    shutil.copyfile(culprit, elsewhere)
    culprit.unlink()
    culprit.symlink_to(elsewhere)
    result, caught = quietly_built(sources)
    assert result == 42 and len(caught) == 1 and f"{culprit}: a symbolic link" in caught[0]
    assert not culprit.is_symlink()
    assert_rebuilt(library, record, good)


@needs_cc
@needs_root
def test_a_cache_folder_owned_by_another_user_is_refused(cache, sources):
    cache.mkdir(mode=0o755)
    os.chown(cache, OTHER_UID, OTHER_UID)
    result, caught = quietly_built(sources)
    assert result == 42 and len(caught) == 1
    assert f"refusing native cache folder {cache}: owned by uid {OTHER_UID}, not you" in caught[0]
    assert "built the library privately" in caught[0]
    assert list(cache.iterdir()) == []  # nothing read or written there


@needs_cc
@pytest.mark.parametrize("mode", [0o777, 0o775], ids=["0o777", "0o775"])
def test_a_writable_cache_folder_is_refused_for_a_private_build(cache, sources, mode):
    cache.mkdir()
    cache.chmod(mode)
    result, caught = quietly_built(sources)
    assert result == 42 and len(caught) == 1
    assert f"refusing native cache folder {cache}: writable by group or others (mode {mode:#o})" in caught[0]
    assert list(cache.iterdir()) == []


@needs_cc
def test_a_shared_sticky_folder_holds_a_private_subfolder(cache, sources, counting_cc):
    cache.mkdir()
    cache.chmod(0o1777)  # like /tmp: others may write, but not move our entries
    assert quietly_built(sources) == (42, [])
    private = cache / f"dgtorch-{os.geteuid()}"
    assert list(cache.iterdir()) == [private]  # nothing of ours directly in the shared folder
    assert private.lstat().st_uid == os.geteuid() and (private.lstat().st_mode & 0o777) == 0o700
    cached_files(private)
    assert quietly_built(sources) == (42, [])
    assert len(counting_cc.read_text().splitlines()) == 1  # cached there


@needs_cc
@needs_root
def test_a_private_subfolder_planted_in_a_sticky_folder_is_refused(cache, sources):
    cache.mkdir()
    cache.chmod(0o1777)
    planted = cache / f"dgtorch-{os.geteuid()}"
    planted.mkdir(mode=0o755)
    os.chown(planted, OTHER_UID, OTHER_UID)
    result, caught = quietly_built(sources)
    assert result == 42 and len(caught) == 1
    assert f"refusing native cache folder {planted}: owned by uid {OTHER_UID}, not you" in caught[0]
    assert list(planted.iterdir()) == []


@pytest.fixture
def fresh_kernels(monkeypatch):
    """dgtorch's kernels as if this process had not tried to build them yet."""
    monkeypatch.setattr(loader, "_library", None)
    monkeypatch.setattr(loader, "_failure", None)
    monkeypatch.setattr(loader, "_enabled", True)


def unavailable_warnings() -> tuple[object, list[str]]:
    """library() twice (tried once) and the RuntimeWarnings it gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        first = loader.library()
        assert loader.library() is first
    return first, [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]


def test_no_compiler_gives_the_torch_path_with_one_warning(cache, monkeypatch, fresh_kernels):
    monkeypatch.setenv("CC", "no-such-compiler-dgtorch")
    lib, caught = unavailable_warnings()
    assert lib is None and len(caught) == 1
    assert "native CPU kernels unavailable" in caught[0] and "no-such-compiler-dgtorch" in caught[0]


@needs_cc
def test_a_refused_library_that_cannot_be_rebuilt_gives_one_warning(cache, monkeypatch, counting_cc, fresh_kernels):
    assert loader.library() is not None  # the real kernels, built with the counting cc
    (library,) = cache.glob("kernels-*.so")
    library.write_bytes(library.read_bytes()[:4096])
    monkeypatch.setattr(loader, "_library", None)
    monkeypatch.setenv("PROBE_CC_FAIL", "1")  # same compiler name, so the same cached library
    lib, caught = unavailable_warnings()
    assert lib is None and len(caught) == 1
    assert "native CPU kernels unavailable" in caught[0] and "broken compiler" in caught[0]
    assert f"refused the cached library {library}: its sha256 does not match" in caught[0]
