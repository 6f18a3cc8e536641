"""Write files and folders so that a crash never leaves them half-written.

Files go through a temporary file in the same folder and ``os.replace``; folders are built
under a temporary sibling name and renamed into place. Temporary names carry the writer's
process id (``.NAME.PID-XXXXXXXX.tmp``, ``.NAME.PID-XXXXXXXX.partial``), so that what a killed
process left behind can be told from what a running one is writing
(:func:`remove_stale_temporaries`). Both end with the permissions a plain
``open`` or ``mkdir`` would give them under the process's umask (the temporary names are
private while they are written), so saved sessions and results stay readable by the
engineers who review them.
"""

from __future__ import annotations

import glob
import json
import logging
import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_dir", "process_runs", "remove_stale_temporaries", "restore_interrupted",
           "write_bytes_atomic", "write_json_atomic", "write_text_atomic"]

log = logging.getLogger(__name__)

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
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.{os.getpid()}-", suffix=".tmp", dir=p.parent)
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
    _sync_folder(p.parent)
    return p


def _sync_folder(folder: Path) -> None:
    """fsync a folder, so that a rename in it survives a power loss (POSIX; best effort: some
    file systems refuse it, and the file itself is already on disk)."""
    if os.name != "posix":
        return
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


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


def process_runs(pid: int) -> bool:
    """Whether a process ``pid`` may be running on this machine (signal 0 checks, sends
    nothing); True when it cannot be told (not POSIX: there ``os.kill`` would end it)."""
    if pid == os.getpid() or os.name != "posix":
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (OSError, OverflowError):  # not ours to signal, or a pid out of range
        return True
    return True


def process_start_ticks(pid: int) -> int | None:
    """When process ``pid`` started, in clock ticks since boot (Linux ``/proc/PID/stat``); None
    when it cannot be told (no such process, not Linux). With the boot id it names one process
    for good: a process id alone may be given to another process later."""
    try:
        stat = Path(f"/proc/{int(pid)}/stat").read_text(encoding="ascii", errors="replace")
    except (OSError, ValueError):
        return None
    # "pid (comm) state ppid ...": comm may hold spaces and parentheses; starttime is the
    # 22nd field, the 20th after the last ")"
    fields = stat[stat.rfind(")") + 1:].split()
    try:
        return int(fields[19])
    except (IndexError, ValueError):
        return None


def pid_namespace() -> int | None:
    """This process's pid namespace (Linux: the inode of ``/proc/self/ns/pid``), or None when
    it cannot be told, or when ``/proc`` shows another namespace's processes (a container
    without its own ``/proc``): process ids, and their start times, mean something only
    within one namespace."""
    try:
        if int(Path("/proc/self/stat").read_text(encoding="ascii", errors="replace")
               .split()[0]) != os.getpid():
            return None
        return os.stat("/proc/self/ns/pid").st_ino
    except (OSError, ValueError, IndexError):
        return None


_TEMPORARY = re.compile(r"^\..+\.(\d+)-[^.]+\.(tmp|partial)$")


def remove_stale_temporaries(folder: str | os.PathLike, *, min_age_s: float = 600.0) -> int:
    """Remove the temporary files and folders that writers killed mid-write left in
    ``folder`` (a training checkpoint's can be 150 MB); returns the bytes freed.

    Only this module's temporary names are touched, and only those whose process is no
    longer running and that were last written ``min_age_s`` or more ago (a writer on another
    machine sharing the folder has a process id that means nothing here). A good file is never
    removed: a temporary name was never renamed into place.
    """
    root = Path(folder)
    if not root.is_dir():
        return 0
    freed = 0
    now = time.time()
    for entry in root.iterdir():
        m = _TEMPORARY.match(entry.name)
        if m is None or process_runs(int(m.group(1))):
            continue
        try:
            st = entry.lstat()
            if now - st.st_mtime < min_age_s:
                continue
            if m.group(2) == "tmp" and entry.is_file():
                entry.unlink()
                freed += st.st_size
            elif m.group(2) == "partial" and entry.is_dir() and not entry.is_symlink():
                size = sum(f.stat().st_size for f in entry.rglob("*") if f.is_file())
                shutil.rmtree(entry)
                freed += size
        except OSError:  # gone meanwhile, or not ours to remove: left as it is
            continue
    if freed:
        log.info("removed %.1f MB of temporary files that interrupted writes left in %s",
                 freed / 1e6, root)
    return freed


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
        if old.is_dir() and pid.isdigit() and not process_runs(int(pid)):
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
    remove_stale_temporaries(final.parent)
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final} already exists")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.{os.getpid()}-", suffix=".partial",
                                dir=final.parent))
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
        _sync_folder(final.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.exists() and not final.exists():
            os.replace(old, final)  # the new folder never arrived: the old one stays
        raise
