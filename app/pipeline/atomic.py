"""Write files and folders so that a crash never leaves them half-written.

Files go through a temporary file in the same folder and ``os.replace``; folders are built
under a temporary sibling name and renamed into place. Both end with the permissions a plain
``open`` or ``mkdir`` would give them under the process's umask (the temporary names are
private while they are written), so saved sessions and results stay readable by the
engineers who review them.
"""

from __future__ import annotations

import glob
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_dir", "restore_interrupted", "write_bytes_atomic", "write_json_atomic",
           "write_text_atomic"]

# The umask, read once at import (setting it is the only way to read it, and doing that later,
# with the server's threads running, could let another thread create a file meanwhile).
_UMASK = os.umask(0o022)
os.umask(_UMASK)
FILE_MODE = 0o666 & ~_UMASK
DIR_MODE = 0o777 & ~_UMASK


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def _finite(obj: object) -> object:
    """``obj`` with every non-finite float (NaN, +-inf) replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def write_json_atomic(path: str | os.PathLike, obj: object, *, indent: int | None = None) -> Path:
    """Serialise ``obj`` as standard JSON and write it atomically. JSON has no NaN or
    infinity: non-finite floats are written as ``null`` (Python's ``NaN`` and ``Infinity``
    would make a file that strict parsers refuse)."""
    sep = (",", ":") if indent is None else (",", ": ")
    return write_text_atomic(path, json.dumps(_finite(obj), indent=indent, separators=sep,
                                              allow_nan=False))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # it exists but is not ours to signal
        return True
    return True


def restore_interrupted(path: str | os.PathLike) -> bool:
    """Put back a folder that an overwrite by :func:`atomic_dir` had moved aside when its
    process died between its two renames (``path`` missing, ``.NAME.old-PID`` beside it).
    The newest such folder of a process no longer running is restored; it returns whether
    one was. Called by :func:`atomic_dir` itself; readers may call it before they give up."""
    final = Path(path)
    if final.exists() or not final.parent.is_dir():
        return False
    stale = []
    for old in final.parent.glob(f".{glob.escape(final.name)}.old-*"):
        pid = old.name.rsplit("-", 1)[-1]
        if old.is_dir() and pid.isdigit() and not _pid_alive(int(pid)):
            stale.append(old)
    if not stale:
        return False
    os.replace(max(stale, key=lambda p: p.stat().st_mtime), final)
    return True


@contextmanager
def atomic_dir(path: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder that becomes ``path`` only if the block succeeds.

    On any exception the temporary folder is removed and ``path`` is left as it was.
    With ``overwrite`` an existing ``path`` is replaced: it is renamed aside, the new folder
    renamed in, and the old one deleted; should the process die between the two renames, the
    next ``atomic_dir`` (or :func:`restore_interrupted`) on ``path`` puts the old one back.
    Without ``overwrite`` an existing ``path`` is an error.
    """
    final = Path(path)
    restore_interrupted(final)
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final} already exists")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent))
    old: Path | None = None
    try:
        yield tmp
        os.chmod(tmp, DIR_MODE)
        if final.exists():
            old = final.with_name(f".{final.name}.old-{os.getpid()}")
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.exists() and not final.exists():
            os.replace(old, final)  # the new folder never arrived: the old one stays
        raise
