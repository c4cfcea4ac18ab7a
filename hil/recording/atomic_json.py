"""The JSON files of a run (``run.json``, ``summary.json``; ``hil learn`` uses it too), written
atomically: :func:`write_json_atomic`, a thin wrapper over :func:`crpi._io.atomic_write`."""

from __future__ import annotations

import json
import os
from typing import Any


def _json_default(obj: Any) -> Any:
    """numpy scalars and arrays (anything with ``tolist``) and paths; else TypeError."""
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serializable: {obj!r}")


def write_json_atomic(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` so that readers see the old file or the new one.

    The text goes to a temporary file in the same folder, is fsynced, and replaces ``path``
    with ``os.replace``; the folder is fsynced after. numpy scalars and arrays are written as
    numbers and lists. Raises TypeError (before touching the disk) for anything else that JSON
    cannot hold.
    """
    from crpi._io import atomic_write

    data = (json.dumps(obj, indent=2, default=_json_default) + "\n").encode("utf-8")
    atomic_write(path, lambda fh: fh.write(data), mode=0o644, sync_folder=True)
