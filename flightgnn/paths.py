"""Files a command reads and writes: checked before the work starts, written atomically.

A long run should never end by losing its result to a bad output path, nor start on a missing input:
`check_input_path` and `check_output_path` raise `PathError` (a ValueError, so the CLI prints one line
and exits 2) naming the path and the problem, and import nothing heavy (no torch). `atomic_path` and
`write_atomic` write through a temp file beside the target and rename it into place; on any failure the
temp file is removed, so neither a half file nor a temp file is ever left behind.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import tempfile
import zipfile
from pathlib import Path
from typing import Iterator


class PathError(ValueError):
    """An input or output path cannot be used; the message names the path and why."""


def check_input_path(path: str | Path, *, what: str) -> Path:
    """`path` as a Path when it is a non-empty readable file; a `.pt` file must also be the zip archive
    torch.save writes (so a wrong or truncated checkpoint is reported before torch is imported)."""
    path = Path(path)
    if not path.exists():
        raise PathError(f"{what} {path}: not found")
    if not path.is_file():
        raise PathError(f"{what} {path}: is a folder, not a file")
    if not os.access(path, os.R_OK):
        raise PathError(f"{what} {path}: not readable")
    if path.stat().st_size == 0:
        raise PathError(f"{what} {path}: is empty (0 bytes): an interrupted write?")
    if path.suffix == ".pt" and not zipfile.is_zipfile(path):
        raise PathError(f"{what} {path}: truncated or corrupt, or not a checkpoint "
                        f"(not the zip archive torch.save writes)")
    return path


def check_output_path(path: str | Path, *, what: str, make_parents: bool, directory: bool = False) -> Path:
    """`path` as a Path when a file (or, with `directory`, a folder) can be written there.

    Missing folders on the way are allowed only with `make_parents` (for the commands that document that
    they create them; the writer does), else they are an error. Nothing is created: writing is tried with
    a probe file, removed again, in the nearest existing folder.
    """
    path = Path(path)
    if directory:
        if path.exists() and not path.is_dir():
            raise PathError(f"{what} {path}: is a file, not a folder")
        folder = path
    else:
        if path.is_dir():
            raise PathError(f"{what} {path}: is a folder; give a file name")
        folder = path.parent
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise PathError(f"{what} {path}: {existing} is a file, not a folder")
    if existing != folder and not make_parents:
        raise PathError(f"{what} {path}: folder {folder} does not exist")
    try:  # where the file (or the first missing folder) will be created
        fd, probe = tempfile.mkstemp(prefix=".flightgnn-probe-", dir=existing)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise PathError(f"{what} {path}: cannot write in {existing}: {e.strerror}") from None
    return path


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A fresh temp path beside `path` (same suffix, so writers that go by it still work) for the block
    to write; fsynced and renamed over `path` when the block succeeds, removed when anything fails."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{secrets.token_hex(4)}.tmp{path.suffix}")
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def write_atomic(path: str | Path, data: str | bytes) -> Path:
    """Write `data` (text as UTF-8) to `path` atomically; the folder must exist."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def shown(path: str | Path) -> str:
    """`path` as a user would type it: relative to the working directory when inside it (so a path under the
    repository reads the same on every machine), else as given."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)
