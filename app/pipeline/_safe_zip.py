"""Extract a zip archive of DICOM files without trusting anything in it.

The archive is treated as hostile: member names may try to escape the destination (absolute
paths, ``..``, drive letters), members may be symlinks, encrypted, or decompress to far more
than their headers declare (a zip bomb). :func:`extract_zip_safely` refuses all of these with a
:class:`~app.pipeline.volume.CTLoadError` and counts the bytes it actually writes instead of
believing the sizes in the headers.

On refusal, files already written stay in ``dest``; callers extract into a temporary folder
that they remove afterwards (as :func:`app.pipeline._ct_loaders.load_ct_any` does).
"""

from __future__ import annotations

import os
import stat
import zipfile
from pathlib import Path, PurePosixPath

from app.pipeline.volume import CTLoadError

__all__ = ["extract_zip_safely"]

GIB = 1 << 30
_CHUNK = 1 << 20


def _member_target(zip_path: Path, dest: Path, name: str) -> Path:
    """Where member ``name`` goes inside the resolved ``dest``; refuse names escaping it."""
    if "\x00" in name:
        raise CTLoadError(zip_path, f"zip member name {name!r} contains a NUL character")
    # Zips written on Windows sometimes use backslashes; treat them as separators so that a
    # name like "..\\..\\evil" cannot slip through as a single odd file name.
    posix = name.replace("\\", "/")
    if posix.startswith("/") or (len(posix) >= 2 and posix[1] == ":"):
        raise CTLoadError(zip_path, f"zip member {name!r} has an absolute path")
    parts = [p for p in PurePosixPath(posix).parts if p not in ("", ".")]
    depth = 0
    for part in parts:
        depth = depth - 1 if part == ".." else depth + 1
        if depth < 0:
            raise CTLoadError(zip_path, f"zip member {name!r} escapes the extraction folder")
    target = dest.joinpath(*parts) if parts else dest
    resolved = Path(os.path.normpath(target))
    if resolved != dest and dest not in resolved.parents:
        raise CTLoadError(zip_path, f"zip member {name!r} escapes the extraction folder")
    return resolved


def _check_member(zip_path: Path, info: zipfile.ZipInfo) -> None:
    """Refuse encrypted and symlink members."""
    if info.flag_bits & 0x1:
        raise CTLoadError(zip_path, f"zip member {info.filename!r} is encrypted")
    mode = info.external_attr >> 16
    if stat.S_ISLNK(mode):
        raise CTLoadError(zip_path, f"zip member {info.filename!r} is a symbolic link")


def extract_zip_safely(
    zip_path: str | os.PathLike[str],
    dest: str | os.PathLike[str],
    *,
    max_total_bytes: int = 4 * GIB,
    max_files: int = 20000,
) -> Path:
    """Extract ``zip_path`` into the existing folder ``dest`` after checking every member.

    Parameters
    ----------
    zip_path : path-like
        The archive.
    dest : path-like
        An existing folder (normally a fresh temporary one) that receives the members.
    max_total_bytes : int, optional
        Most uncompressed bytes allowed, both as declared by the headers and as actually
        written while streaming (default 4 GiB).
    max_files : int, optional
        Most members (files and folders) allowed (default 20000).

    Returns
    -------
    Path
        The resolved ``dest``.

    Raises
    ------
    CTLoadError
        Not a zip or a corrupt one (bad CRC included), absolute or escaping member names,
        symlink or encrypted members, too many members, too many bytes, unsupported
        compression.
    """
    zpath = Path(zip_path)
    out = Path(os.path.realpath(dest))
    if not out.is_dir():
        raise CTLoadError(out, "extraction folder does not exist")
    if not zpath.is_file():
        raise CTLoadError(zpath, "no such zip file")
    try:
        archive = zipfile.ZipFile(zpath)
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise CTLoadError(zpath, f"not a zip file or a corrupt zip ({exc})") from exc
    with archive:
        infos = archive.infolist()
        if len(infos) > max_files:
            raise CTLoadError(
                zpath, f"zip has {len(infos)} members, more than the limit of {max_files}"
            )
        declared = sum(i.file_size for i in infos)
        if declared > max_total_bytes:
            raise CTLoadError(
                zpath,
                f"zip declares {declared} uncompressed bytes, more than the limit of "
                f"{max_total_bytes}",
            )
        targets = []
        for info in infos:
            _check_member(zpath, info)
            targets.append(_member_target(zpath, out, info.filename))
        written = 0
        for info, target in zip(infos, targets, strict=True):
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            written = _extract_one(zpath, archive, info, target, written, max_total_bytes)
    return out


def _extract_one(
    zpath: Path,
    archive: zipfile.ZipFile,
    info: zipfile.ZipInfo,
    target: Path,
    written: int,
    max_total_bytes: int,
) -> int:
    """Stream one member to ``target``; return the running total of bytes written."""
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        with archive.open(info) as src, open(target, "wb") as dst:
            while True:
                chunk = src.read(_CHUNK)
                if not chunk:
                    break
                written += len(chunk)
                if written > max_total_bytes:
                    raise CTLoadError(
                        zpath,
                        f"zip expands to more than the limit of {max_total_bytes} bytes "
                        f"(while extracting {info.filename!r})",
                    )
                dst.write(chunk)
    except CTLoadError:
        raise
    except NotImplementedError as exc:
        raise CTLoadError(
            zpath, f"zip member {info.filename!r} uses an unsupported compression ({exc})"
        ) from exc
    except RuntimeError as exc:  # zipfile raises this for encrypted members
        raise CTLoadError(zpath, f"zip member {info.filename!r} cannot be read ({exc})") from exc
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise CTLoadError(
            zpath, f"corrupt zip: member {info.filename!r} cannot be extracted ({exc})"
        ) from exc
    return written
