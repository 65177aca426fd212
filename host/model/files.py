"""Writing output files: atomically, and with a clear error when a file cannot be written.

Every file armloop writes for the user (CSV, PNG, TOML, Markdown) is written to a
temporary file beside it and renamed over it only once complete (``os.replace``), so a
reader never sees half a file and a failed write leaves the old file as it was. The new
file gets the permissions a plain ``open()`` would give it (or keeps the old file's).
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from armloop.host.model.errors import ArmloopError


def default_mode(folder: bool = False) -> int:
    """The permissions a plain ``open()`` (or ``mkdir()``) gives a new file (folder)."""
    mask = os.umask(0)
    os.umask(mask)
    return (0o777 if folder else 0o666) & ~mask


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write into; it replaces ``path`` when the block
    ends without an error and is removed otherwise. An :class:`OSError` (a missing or
    read-only folder, a full disk) becomes an :class:`ArmloopError` naming ``path``."""
    path = Path(path)
    if not path.parent.is_dir():
        raise ArmloopError(f"cannot write {path}: folder {path.parent} does not exist")
    try:
        mode = stat.S_IMODE(path.stat().st_mode) if path.is_file() else default_mode()
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp",
                                    dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise ArmloopError(f"cannot write {path}: {exc.strerror}") from None
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except OSError as exc:
        raise ArmloopError(f"cannot write {path}: {exc.strerror}") from None
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically; the path."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
    return Path(path)
