"""Checkpoint files: atomic writes, verified loads, the previous good one kept.

A checkpoint is a dict of tensors, numbers, strings, lists and dicts, saved with
``torch.save`` and read back with ``torch.load(weights_only=True)``, which cannot run
code from the file. It is written to a temporary file in the same folder, flushed to
disk, then renamed over the target (``dgtorch.run_folder.write_atomic``), so a crash
mid-write leaves the previous checkpoint intact; the checkpoint it replaces is kept as
``checkpoint.prev.pt``.

``torch.load`` does not check the CRC-32 that its zip format stores for every record,
so damaged tensor bytes would load as wrong numbers: ``read_checkpoint`` checks every
record's CRC first, and when the latest checkpoint is missing or damaged it falls back
to the previous one and says so.
"""

from __future__ import annotations

import os
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, BinaryIO, cast

import torch

from dgtorch.run_folder import file_identity, make_folder, write_atomic

if TYPE_CHECKING:
    from torch.serialization import MAP_LOCATION  # what torch.load's map_location takes
    from typing_extensions import Buffer

FORMAT = "dgtorch-checkpoint"
VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"
PREVIOUS_NAME = "checkpoint.prev.pt"


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, corrupt, foreign or mismatched."""


class CheckpointWarning(UserWarning):
    """A damaged or missing latest checkpoint was passed over for the previous one."""


@dataclass(frozen=True)
class LoadedCheckpoint:
    """A checkpoint's state, the file it came from, and why newer files were passed over."""

    state: dict
    path: Path
    passed_over: tuple[str, ...] = ()
    # file_identity of the folder's checkpoint.pt just before it was read: a later change
    # means another process wrote there
    latest_identity: tuple[int, int, int, int] | None = None


def previous_checkpoint(path: str | os.PathLike[str]) -> Path:
    """Where the checkpoint that ``path`` replaces is kept."""
    path = Path(path)
    if path.name == CHECKPOINT_NAME:
        return path.with_name(PREVIOUS_NAME)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def save_checkpoint(path: str | os.PathLike[str], state: dict, keep_previous: bool = True) -> Path:
    """Write ``state`` atomically to ``path`` (the file it replaces kept as
    ``previous_checkpoint(path)`` unless ``keep_previous`` is false); returns the path.

    Raises ``OSError`` naming the file when it cannot be written (a full disk: the
    previous checkpoint is then untouched).
    """
    path = Path(path)
    make_folder(path.parent)
    payload = {"format": FORMAT, "version": VERSION, "state": state}

    def write(handle: BinaryIO) -> None:
        writer = _RecordingWriter(handle)
        try:
            torch.save(payload, cast(IO[bytes], writer))  # torch takes any object with write(); its stub: IO
        except RuntimeError as error:  # torch reports a failed write (a full disk) as its own error
            if writer.error is not None:
                raise OSError(writer.error.errno, writer.error.strerror, str(path)) from error
            raise

    return write_atomic(path, write, keep_previous=previous_checkpoint(path) if keep_previous else None)


class _RecordingWriter:
    """A file handle's ``write`` that keeps the OSError it raised (torch replaces it by a
    RuntimeError that does not say "No space left on device")."""

    def __init__(self, handle: BinaryIO) -> None:
        self.handle = handle
        self.error: OSError | None = None

    def write(self, data: Buffer) -> int:  # torch.save writes memoryviews
        try:
            return self.handle.write(data)
        except OSError as error:
            self.error = error
            raise

    def flush(self) -> None:
        self.handle.flush()


def verify_checkpoint_file(path: Path) -> None:
    """Check that ``path`` is a whole zip archive whose every record matches its CRC-32;
    ``CheckpointError`` naming the file and the damage otherwise."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except Exception as error:  # noqa: BLE001 -- zipfile raises several types for a damaged archive
        raise CheckpointError(f"checkpoint {path} is damaged or not a checkpoint "
                              f"({type(error).__name__}: {error})") from None
    if bad is not None:
        raise CheckpointError(f"checkpoint {path} is damaged: its record {bad!r} does not match its CRC-32")


def _read_file(path: Path, map_location: MAP_LOCATION) -> dict:
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    verify_checkpoint_file(path)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises several types for damaged files
        raise CheckpointError(f"checkpoint {path} is corrupt or not a dgtorch checkpoint "
                              f"({type(error).__name__}: {error})") from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a dgtorch checkpoint")
    if payload.get("version") != VERSION:
        raise _NewerFormat(f"checkpoint {path} has format version {payload.get('version')}, "
                           f"this dgtorch reads version {VERSION}")
    state = payload.get("state")
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} has no state")
    return state


class _NewerFormat(CheckpointError):
    """A whole checkpoint of another format version: no reason to pass it over."""


def read_checkpoint(path: str | os.PathLike[str], map_location: MAP_LOCATION = "cpu") -> LoadedCheckpoint:
    """Read the checkpoint at ``path`` (a file, or a run folder's ``checkpoint.pt``), its
    records' CRCs checked first. If it is missing or damaged and the previous one
    (``checkpoint.prev.pt``) is whole, that one is read instead and ``passed_over`` says
    why. Raises ``CheckpointError`` naming the files and the problems."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    candidates = [path]
    if path.name == CHECKPOINT_NAME:
        candidates.append(previous_checkpoint(path))
    problems: list[str] = []
    seen = file_identity(path)
    for candidate in candidates:
        if candidate != path and not candidate.exists():
            break
        try:
            return LoadedCheckpoint(_read_file(candidate, map_location), candidate, tuple(problems), seen)
        except _NewerFormat:
            raise
        except CheckpointError as error:
            problems.append(str(error))
    if len(problems) == 1:
        raise CheckpointError(problems[0])
    raise CheckpointError("no usable checkpoint: " + "; ".join(problems))


def load_checkpoint(path: str | os.PathLike[str], map_location: MAP_LOCATION = "cpu") -> dict:
    """``read_checkpoint(path).state``; a fallback to the previous checkpoint is reported
    as a ``CheckpointWarning``."""
    loaded = read_checkpoint(path, map_location)
    for problem in loaded.passed_over:
        warnings.warn(f"{problem}; using the previous checkpoint {loaded.path}", CheckpointWarning, stacklevel=2)
    return loaded.state
