"""File output that never leaves a half-written file: atomic writes (temporary file + rename)."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write bytes to ``path`` through a temporary file and a rename (readable as the umask allows)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except OSError as exc:  # a full disk: the error names the file it could not write
        Path(tmp).unlink(missing_ok=True)
        if exc.filename is None:
            raise OSError(exc.errno, f"cannot write {path}: {exc.strerror}") from exc
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def output_file_problem(path: Path | str) -> str | None:
    """Why ``path`` cannot be written as an output file (a folder, an unwritable file, no writable folder to put it
    in), or None: what every command and benchmark script checks before any work."""
    path = Path(path)
    if str(path).strip() in ("", ".") or path.is_dir() or str(path).endswith(os.sep):
        return f"{path} is a folder; expected a file name"
    if path.exists() and not os.access(path, os.W_OK):
        return f"{path}: the file is not writable"
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        return f"{path}: cannot write there ({parent} is not a writable folder)"
    return None


@contextlib.contextmanager
def undone_on_failure(path: Path | str) -> Iterator[None]:
    """What the block creates at ``path`` (a file or a folder) is removed again if the block raises (a full disk, an
    interrupt): the folders it created on the way (the topmost one that did not exist, whole), or inside an existing
    folder the entries that were not there before. What existed before is never touched."""
    path = Path(path).absolute()
    top = None
    while not path.exists() and path != path.parent:
        top, path = path, path.parent
    before = None if top is not None or not path.is_dir() else set(path.rglob("*"))
    try:
        yield
    except BaseException:
        if top is not None and top.is_dir():
            shutil.rmtree(top, ignore_errors=True)
        elif top is not None:
            top.unlink(missing_ok=True)
        elif before is not None:
            for p in sorted(set(path.rglob("*")) - before, key=lambda q: len(q.parts), reverse=True):
                with contextlib.suppress(OSError):
                    if p.is_dir() and not p.is_symlink():
                        p.rmdir()
                    else:
                        p.unlink()
        raise


def atomic_write_text(path: Path | str, text: str) -> None:
    """Write text to ``path`` through a temporary file and a rename."""
    atomic_write_bytes(Path(path), text.encode())


def read_text(path: Path | str, what: str, error: type[Exception]) -> str:
    """The text of a user's file; an unreadable file raises ``error`` naming what it is and why."""
    try:
        return Path(path).read_text()
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror or exc}") from exc


def atomic_write_npz(path: Path | str, arrays: dict[str, np.ndarray], compressed: bool = False) -> None:
    """Write arrays as an NPZ file, atomically."""
    buf = io.BytesIO()
    if compressed:
        np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]  # numpy's stub types the kwargs as bool
    else:
        np.savez(buf, **arrays)  # type: ignore[arg-type]
    atomic_write_bytes(Path(path), buf.getvalue())


def write_json(path: Path | str, obj: Any) -> None:
    """JSON with NaN and inf written as null (valid JSON for any reader), atomically."""
    atomic_write_text(path, json.dumps(finite(obj), indent=1, default=_json_default))


def finite(o: Any) -> Any:
    """A copy of a JSON-like object with non-finite floats replaced by None."""
    if isinstance(o, dict):
        return {k: finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [finite(v) for v in o]
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    return o


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return finite(o.tolist())
    raise TypeError(type(o))
