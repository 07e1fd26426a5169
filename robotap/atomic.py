"""Atomic file writes: a crash never leaves a half-written demo, plan, checkpoint or result
under its final name. Write to a temporary file in the same folder, flush it to disk, rename."""

from __future__ import annotations

import os
import re
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

# Temporary files are `.<final name>.tmp-<random><suffix>`: a writer killed mid-write leaves
# one, never a torn file under the final name; `remove_stale_temporaries` clears them.
TEMP_MARK = ".tmp-"
_TEMP = re.compile(r"^\..+\.tmp-[A-Za-z0-9_]{8}")


def remove_stale_temporaries(folder: str | os.PathLike[str], older_than_s: float = 600.0
                             ) -> list[Path]:
    """Delete the temporary files of killed atomic writes in `folder` (not its subfolders)
    last modified more than `older_than_s` ago (younger ones may be a live writer's). Returns
    what it removed; a missing folder is nothing to clean."""
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    now = time.time()
    for p in folder.iterdir():
        if _TEMP.match(p.name) and p.is_file():
            try:
                if now - p.stat().st_mtime > older_than_s:
                    p.unlink()
                    removed.append(p)
            except OSError:
                pass  # gone already, or not ours to remove
    return removed


@contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside `path` to write to; when the block ends without an error it is
    synced and renamed to `path`, otherwise removed. `suffix`: for writers that go by the
    extension (OpenCV's ".mp4")."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}{TEMP_MARK}", suffix=suffix)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private; these are ordinary files
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def _fsync_dir(folder: Path) -> None:
    """Make the rename itself durable: without it a power cut can bring back the old name
    (or none) even though the file's bytes were synced."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return  # a folder that cannot be opened (Windows): the rename is as durable as it gets
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems do not sync directories; the data itself was synced
    finally:
        os.close(fd)


def write_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write `data` to `path` atomically; returns the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path
