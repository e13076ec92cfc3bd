"""Checked, atomic output writes: a file is written under a unique temporary name beside its
destination, flushed to disk and renamed over it, so a crash or a kill mid-write never leaves a
truncated file under the real name, and two writers never share a temporary. A writer that fails
or reports failure (Open3D's ``write_*`` return False) becomes an :class:`OutputError` naming the
file and the reason, and the old file, if any, stays as it was."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Callable

from .errors import OutputError

__all__ = ["atomic_write", "write_text", "write_json", "ensure_dir"]


def ensure_dir(path, what: str = "output folder") -> Path:
    """``path`` as an existing, writable folder (created with its parents), or an OutputError."""
    p = Path(path).expanduser()
    for q in [p, *p.parents]:
        if q.exists() and not q.is_dir():
            raise OutputError(f"{p}: cannot use it as the {what}: {q} is a file, not a folder")
        if q.exists():
            break
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{p}: cannot create the {what} ({e.strerror or e})") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"{p}: the {what} is not writable (read-only disk or permissions)")
    return p


def atomic_write(path, write: Callable[[Path], object], what: str = "file") -> Path:
    """Write ``path`` by calling ``write(tmp)`` on a temporary path with the same suffix (format
    detection by extension keeps working), then fsync and rename. ``write`` returning ``False``
    counts as a failure. Returns ``path``."""
    path = Path(path).expanduser()
    if path.is_dir():
        raise OutputError(f"{path}: cannot write the {what}: a folder of that name is in the way")
    parent = ensure_dir(path.parent, f"folder of the {what}")
    fd, name = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    # mkstemp makes the file private (0600); outputs get the mode any new file would
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)
    tmp = Path(name)
    try:
        ok = write(tmp)
        if ok is False:
            raise OutputError(f"{path}: writing the {what} failed (the writer reported failure)")
        if not tmp.is_file():
            raise OutputError(f"{path}: writing the {what} produced no file")
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OutputError:
        tmp.unlink(missing_ok=True)
        raise
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"{path}: cannot write the {what} ({e.strerror or e})") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:  # the rename itself survives a power cut only once the folder is flushed
        dfd = os.open(parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return path


def write_text(path, text: str, what: str = "file") -> Path:
    return atomic_write(path, lambda p: p.write_text(text), what)


def write_json(path, obj, what: str = "JSON file", **kw) -> Path:
    kw.setdefault("indent", 2)
    return write_text(path, json.dumps(obj, **kw) + "\n", what)
