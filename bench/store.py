"""The bench's result store: append-only files keyed by every setting that produced them, and a lock.

A group (case, plant, method, setting) is keyed by the full settings that produced it: cycles,
seed, budget, the solver settings, the reference's and the model's SHA-256, the case's MPC
configuration, the package versions and the code's commit. Its files carry the key's hash in their names, so a rerun
with other settings writes new files beside the old ones (nothing is deleted or overwritten) and
resume reuses a file only when its key matches. The NMPC reference of a (case, plant) is keyed the
same way. One writer at a time: ``DIR/.hcci-mpc.lock`` holds the writer's pid.
"""

from __future__ import annotations

import contextlib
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


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


@contextlib.contextmanager
def locked(out: Path) -> Iterator[None]:
    """Hold ``out``'s writer lock; a live holder is an error naming its pid, a stale lock is taken over."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_NAME
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(path.read_text().strip() or "0")
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and _alive(pid):
                raise OutputBusyError(
                    f"{out} is being written by another hcci-mpc process (pid {pid}); wait for it, or choose another --out"
                ) from None
            path.unlink(missing_ok=True)  # stale: its writer is gone
            continue
        with os.fdopen(fd, "w") as fh:
            fh.write(str(os.getpid()))
        break
    try:
        yield
    finally:
        path.unlink(missing_ok=True)
