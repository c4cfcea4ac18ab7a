"""Safe ``.npz`` I/O: atomic writes and pickle-free reads with one-line errors."""

from __future__ import annotations

import math
import os
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

from crpi.errors import PolicyFileError

__all__ = ["MAX_MAGNITUDE", "MAX_NPZ_BYTES", "atomic_savez", "load_npz"]

_ZIP_MAGIC = b"PK\x03\x04"
_NPY_MAGIC = b"\x93NUMPY"

#: The largest absolute value accepted in a samples or policy file. States, rewards and
#: weights far beyond any physical quantity only overflow later (squared distances pass
#: 1.8e308 from |x| ~ 1e154 on), so they are refused at the edge, with the file's name.
MAX_MAGNITUDE = 1e100

#: The most bytes the arrays of one ``.npz`` may hold once uncompressed (4 GiB). A member
#: whose header claims more than its zip entry holds is damaged; a zip bomb is refused before
#: anything is allocated.
MAX_NPZ_BYTES = 4 << 30


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(
    path: str | os.PathLike[str],
    write: Callable[[BinaryIO], object],
    *,
    mode: int | None = None,
    sync_folder: bool = True,
) -> Path:
    """Write a file so that readers see the old file or the new one, never half of one: the
    project's one atomic writer (policies, samples, summary.json, run.json, learn.json).

    ``write(fh)`` writes the content to a temporary file in the same folder (named
    ``.<name>.<random>.tmp``, hidden). It is flushed and fsynced, given ``mode`` (default:
    what a plain ``open()`` would give under the umask), and renamed over ``path`` with
    ``os.replace``. Then the folder is fsynced (``sync_folder``, on by default), which keeps
    the rename over a power loss: after a power cut the file is the old one or the new one,
    never empty (a killed process needs only the rename). Whatever fails, the temporary file
    is removed and the error raised unchanged. ``path`` is used exactly as given.
    """
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        # mkstemp makes the file owner-only; give it the mode a plain open() would.
        os.chmod(tmp, (0o666 & ~_umask()) if mode is None else mode)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if sync_folder:
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    return target


def atomic_savez(path: str | os.PathLike[str], arrays: dict[str, NDArray[Any]]) -> Path:
    """Write ``arrays`` to ``path`` as a compressed npz, atomically (:func:`atomic_write`).
    ``path`` is used exactly as given (numpy's habit of appending ``.npz`` is not copied)."""
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise PolicyFileError(f"cannot write {target}: folder {folder} does not exist")
    if target.is_dir():
        raise PolicyFileError(f"cannot write {target}: it is a folder")
    try:
        return atomic_write(
            target, lambda fh: np.savez_compressed(fh, allow_pickle=False, **arrays)
        )
    except PermissionError as exc:
        raise PolicyFileError(f"cannot write {target}: {exc.strerror or exc}") from None


def load_npz(path: str | os.PathLike[str], what: str) -> dict[str, NDArray[Any]]:
    """Read every array of an npz file without ever unpickling.

    Any failure (missing, empty, not a zip, a bare .npy, truncated, corrupt compressed data,
    an object array) becomes one :class:`PolicyFileError` whose message names the file and
    the reason.
    """
    p = Path(path)
    if not p.exists():
        raise PolicyFileError(f"{what} file {p} does not exist")
    if p.is_dir():
        raise PolicyFileError(f"{what} file {p} is a folder, not a file")
    try:
        with open(p, "rb") as fh:
            magic = fh.read(6)
    except OSError as exc:
        raise PolicyFileError(f"cannot read {what} file {p}: {exc.strerror or exc}") from None
    if not magic:
        raise PolicyFileError(f"{what} file {p} is empty")
    if magic == _NPY_MAGIC:
        raise PolicyFileError(f"{what} file {p} is a bare .npy array, not an .npz archive")
    if not magic.startswith(_ZIP_MAGIC):
        raise PolicyFileError(f"{what} file {p} is not an .npz archive (no zip header)")
    _check_members(p, what)
    try:
        with np.load(p, allow_pickle=False) as npz:
            return {name: npz[name] for name in npz.files}
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise PolicyFileError(
                f"{what} file {p} holds a pickled object; refusing to unpickle it"
            ) from None
        raise PolicyFileError(f"{what} file {p} is not a valid .npz archive: {exc}") from None
    except Exception as exc:
        # zipfile, zlib and numpy's header parser each raise their own types on a damaged
        # file; all mean the same thing to the caller.
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise PolicyFileError(
            f"{what} file {p} is damaged or truncated ({type(exc).__name__}: {reason})"
        ) from None


def _check_members(p: Path, what: str) -> None:
    """Read each member's ``.npy`` header (never its data) and refuse, before numpy allocates
    anything, a member that is not an array, one whose header claims more bytes than the zip
    entry holds, and an archive that would exceed :data:`MAX_NPZ_BYTES` in memory."""
    try:
        with zipfile.ZipFile(p) as zf:
            members = zf.infolist()
            total = sum(m.file_size for m in members)
            if total > MAX_NPZ_BYTES:
                raise PolicyFileError(
                    f"{what} file {p} would take {total / 2**30:.1f} GiB uncompressed; "
                    f"the limit is {MAX_NPZ_BYTES / 2**30:.0f} GiB"
                )
            for m in members:
                if m.is_dir() or not m.filename.endswith(".npy"):
                    continue  # numpy ignores them; so do we
                with zf.open(m) as fh:
                    version = np.lib.format.read_magic(fh)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                    elif version == (2, 0):
                        shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                    else:  # 3.0 (utf-8 field names): numpy's own reader checks it
                        continue
                if dtype.hasobject:
                    raise PolicyFileError(
                        f"{what} file {p} holds a pickled object ({m.filename[:-4]!r} has "
                        f"dtype {dtype}); refusing to unpickle it"
                    )
                claimed = math.prod(shape) * dtype.itemsize
                if claimed > m.file_size:
                    raise PolicyFileError(
                        f"{what} file {p} is damaged: {m.filename[:-4]!r} claims shape "
                        f"{shape} ({claimed} bytes) but holds {m.file_size} bytes"
                    )
    except PolicyFileError:
        raise
    except Exception as exc:
        # zipfile, zlib and numpy's header parser each raise their own types on a damaged
        # file; all mean the same thing to the caller.
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise PolicyFileError(
            f"{what} file {p} is damaged or truncated ({type(exc).__name__}: {reason})"
        ) from None
