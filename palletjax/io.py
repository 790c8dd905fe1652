"""Atomic file writes: a crash or a kill leaves either the old file or the new one, never half of one."""

from __future__ import annotations

import errno
import json
import os
import secrets
from typing import Any

TEMPORARY_PREFIX = ".tmp-"  # a kill between writing and renaming leaves such a file behind, nothing else


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write `data` to a temporary file in the same folder, fsync it, rename it over `path`, fsync the folder.

    The temporary file is created with mode 0o666 less the process's umask (a new file's usual mode),
    without changing the umask; the folder's fsync makes the rename itself survive a power loss.
    """
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    temporary = os.path.join(directory, f"{TEMPORARY_PREFIX}{secrets.token_hex(8)}-{os.path.basename(path)}")
    try:
        handle = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(handle, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.remove(temporary)
        raise
    try:
        folder = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
    except OSError as error:  # some file systems (FUSE, network mounts) cannot fsync a folder: the rename stands
        if error.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF, errno.EACCES, errno.EISDIR):
            raise


def json_bytes(payload: Any) -> bytes:
    """`payload` as indented JSON with sorted keys, the form `atomic_write_json` writes (raises
    TypeError or ValueError for what JSON cannot hold)."""
    return (json.dumps(payload, indent=2, sort_keys=True) + "\n").encode()


def atomic_write_json(path: str, payload: Any) -> None:
    """JSON-encode `payload` (`json_bytes`) and write it atomically."""
    atomic_write_bytes(path, json_bytes(payload))


def as_tuples(value: Any) -> Any:
    """JSON's lists back into the tuples a frozen config holds (nested ones too); other values as they are."""
    return tuple(as_tuples(v) for v in value) if isinstance(value, list) else value
