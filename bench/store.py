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
import fcntl
import hashlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.exceptions import HcciMpcError

LOCK_NAME = ".hcci-mpc.lock"


class OutputBusyError(HcciMpcError, RuntimeError):
    """Another live process writes into the same results folder."""


def digest(obj: Any) -> str:
    """A short, stable hash of a JSON-able object (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=_default).encode()).hexdigest()[:12]


def array_digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a, dtype=float).tobytes()).hexdigest()[:16]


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
