"""The bench's result store: append-only files keyed by every setting that produced them, and a lock.

A group (case, plant, method, setting) is keyed by the full settings that produced it: cycles,
seed, budget, the solver settings, the reference's and the model's SHA-256, the case's MPC
configuration, the package versions and the code's commit. Its files carry the key's hash in their names, so a rerun
with other settings writes new files beside the old ones (nothing is deleted or overwritten) and
resume reuses a file only when its key matches. The NMPC reference of a (case, plant) is keyed the
same way. One writer at a time: ``DIR/.hcci-mpc.lock``, an OS lock (``flock``) naming the writer's pid.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import json
import os
import sys
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from hcci_mpc.exceptions import HcciMpcError
from hcci_mpc.io import write_json

LOCK_NAME = ".hcci-mpc.lock"
T = TypeVar("T")
#: What reading a damaged result file raises (truncated, garbage, wrong type, missing fields).
DAMAGE = (ValueError, LookupError, TypeError, OSError, EOFError, zipfile.BadZipFile)


class OutputBusyError(HcciMpcError, RuntimeError):
    """Another live process writes into the same results folder."""


class OutputOwnedError(HcciMpcError, ValueError):
    """The results folder holds another command's results (or a closed-loop run of other settings)."""


OWNER_NAME = ".hcci-mpc.json"


def _found_command(out: Path) -> str | None:
    """What wrote the folder, read from its files when it has no owner file (folders of earlier versions)."""
    try:
        doc = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        doc = None
    if isinstance(doc, dict) and isinstance(doc.get("header"), dict):
        return "sweep" if doc["header"].get("kind") == "sweep" else "bench"
    if any(out.glob("case*_*.json")) and not (out / "groups").exists():
        return "closed-loop"
    if (out / "identification.json").is_file():
        return "identify"
    if (out / "test_set.json").is_file() and (out / "problems").is_dir():
        return "qp-export"
    return None


def claim(out: Path, command: str, settings: dict[str, Any] | None = None, fresh: bool = False) -> None:
    """Mark ``out`` as ``command``'s results folder (``DIR/.hcci-mpc.json``), or refuse it: it holds another
    command's results, or (with ``settings``: a command whose file names do not carry its settings) a run of other
    settings, whose files this one would replace; with ``fresh``, any folder that is neither new, empty nor marked as
    this command's (a reader of the folder takes every file in it as its own). Nothing is written before the check."""
    path = out / OWNER_NAME
    owner: dict[str, Any] | None = None
    try:
        doc = json.loads(path.read_text())
        owner = doc if isinstance(doc, dict) else None
    except (OSError, ValueError):
        pass
    found = owner.get("command") if owner else _found_command(out) if out.is_dir() else None
    if found is not None and found != command:
        raise OutputOwnedError(f"{out} holds the results of 'hcci-mpc {found}'; choose another --out for 'hcci-mpc {command}'")
    if owner and settings is not None and owner.get("settings") != json.loads(json.dumps(settings, default=_default)):
        theirs = owner.get("settings") or {}
        moved = ", ".join(f"{k} {theirs.get(k)!r} there, {v!r} here" for k, v in settings.items() if theirs.get(k) != v)
        raise OutputOwnedError(
            f"{out} holds a '{command}' run with other settings ({moved}); its files would be replaced: choose another --out"
        )
    if owner is None and fresh and out.is_dir() and any(out.iterdir()):
        raise OutputOwnedError(f"{out} is not empty and not marked as an 'hcci-mpc {command}' folder; choose a new or empty folder")
    if owner is None:
        out.mkdir(parents=True, exist_ok=True)
        write_json(path, {"command": command, "settings": settings})


def digest(obj: Any) -> str:
    """A short, stable hash of a JSON-able object (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=_default).encode()).hexdigest()[:12]


def array_digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a, dtype=float).tobytes()).hexdigest()[:16]


def reuse(path: Path, load: Callable[[Path], T], valid: Callable[[T], bool] = lambda _: True) -> T | None:
    """A finished result at ``path`` to resume from, or None to compute it again: missing, or damaged (it does
    not load, or is not what this run would have written). A damaged file is kept beside it as
    ``<name>.damaged`` (never deleted) and said on stderr."""
    if not path.exists():
        return None
    try:
        doc = load(path)
        if valid(doc):
            return doc
        why = "not the result of these settings"
    except DAMAGE as exc:
        why = f"{type(exc).__name__}: {exc}"
    kept = path.with_name(path.name + ".damaged")
    n = 1
    while kept.exists():
        n += 1
        kept = path.with_name(f"{path.name}.damaged-{n}")
    path.rename(kept)
    print(f"hcci-mpc: {path} is damaged ({why}); computed again, the damaged file kept as {kept.name}", file=sys.stderr)
    return None


def load_json(path: Path) -> Any:
    return json.loads(path.read_text())


def load_csv(path: Path) -> list[list[str]]:
    """A result CSV's data rows; a file with no data rows, or a row whose field count is not the header's, raises."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if len(rows) < 2 or any(len(r) != len(rows[0]) for r in rows[1:]):
        raise ValueError(f"{path.name}: not a whole CSV table ({len(rows)} lines)")
    return rows[1:]


def load_table(path: Path) -> list[dict[str, str]]:
    """A result CSV's data rows by column name (whole, as :func:`load_csv` checks)."""
    rows = load_csv(path)
    with open(path, newline="") as fh:
        header = next(csv.reader(fh))
    return [dict(zip(header, r)) for r in rows]


def load_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def _default(o: Any) -> Any:
    if isinstance(o, (np.integer, np.floating)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _holder(fd: int) -> str:
    """The pid the lock file names (its holder writes it once it holds the lock)."""
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 32).decode(errors="replace").strip()
    return f"pid {text}" if text else "its pid not yet written"


def _acquire(path: Path, out: Path) -> int:
    """An open descriptor of ``path`` holding its exclusive lock (an OS lock: a dead holder's is released by the
    system, so there is no stale lock to judge); a live holder is an error naming its pid."""
    while True:
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            who = _holder(fd)
            os.close(fd)
            raise OutputBusyError(
                f"{out} is being written by another hcci-mpc process ({who}); wait for it, or choose another --out"
            ) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)  # its previous holder removed the file after we opened it: take the new one


@contextlib.contextmanager
def locked(out: Path) -> Iterator[None]:
    """Hold ``out``'s writer lock (``DIR/.hcci-mpc.lock``, naming the holder's pid) for the block."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_NAME
    fd = _acquire(path, out)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield
    finally:
        path.unlink(missing_ok=True)  # while still holding it: a waiter that opened it retries on the new file
        os.close(fd)
