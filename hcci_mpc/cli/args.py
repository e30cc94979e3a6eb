"""Command-line arguments checked at the edge: every value and path before any work is done.

Each ``argparse`` type below raises ``argparse.ArgumentTypeError`` with the allowed range, so a bad
value exits 2 with one line naming the flag (argparse adds it); checks that involve two flags raise
:class:`UsageError`, which the CLI reports the same way. Nothing is written before these pass.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Any

from hcci_mpc.constants import CYCLE_BUDGET_MS
from hcci_mpc.exceptions import HcciMpcError
from hcci_mpc.io import output_file_problem

SEED_LIMIT = 2**32  # numpy's SeedSequence takes any non-negative int; the bench records 32-bit seeds


class UsageError(HcciMpcError, ValueError):
    """A combination of command-line arguments that cannot work (the message names the flags)."""


def seed(value: str) -> int:
    """A seed in [0, 2^32)."""
    try:
        n = int(value)
    except ValueError:
        n = -1
    if not 0 <= n < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"expected an integer seed in [0, {SEED_LIMIT - 1}], got {value!r}")
    return n


def int_at_least(low: int, high: int | None = None):  # noqa: ANN201 - an argparse type factory
    def parse(value: str) -> int:
        try:
            n = int(value)
        except ValueError:
            n = low - 1
        if n < low or (high is not None and n > high):
            allowed = f">= {low}" if high is None else f"in [{low}, {high:,}]"
            raise argparse.ArgumentTypeError(f"expected an integer {allowed}, got {value!r}")
        return n

    parse.__name__ = f"integer >= {low}" if high is None else f"integer in [{low}, {high}]"
    return parse


#: The most cycles one command keeps in memory (each cycle's record is about 1 kB: 200,000 cycles ~ 200 MB);
#: longer loops are the soak benchmark's, which keeps windows, not cycles.
MAX_CYCLES = 200_000


def cycles(low: int):  # noqa: ANN201 - an argparse type factory
    """A cycle count in [low, MAX_CYCLES]."""
    return int_at_least(low, MAX_CYCLES)


positive_int = int_at_least(1)

#: LocalCluster processes a sweep may start: each loads the model and CasADi (about 150 MB); past 4x the cores they
#: only queue for the CPU.
MAX_WORKERS = 4 * (os.cpu_count() or 1)


def workers(value: str) -> int:
    """0 (serial) up to MAX_WORKERS processes."""
    n = int_at_least(0)(value)
    if n > MAX_WORKERS:
        raise argparse.ArgumentTypeError(f"expected 0 (serial) to {MAX_WORKERS} (4 x the {os.cpu_count()} cores), got {value!r}")
    return n


#: The most noise seeds one sweep runs (each seed is cases x plants x methods x disturbances closed loops).
MAX_SEEDS = 10_000


def scheduler_address(value: str) -> str:
    """A Dask scheduler's address such as tcp://host:8786: not empty, no spaces (whether one answers is probed)."""
    if not value or value != value.strip() or any(c.isspace() for c in value):
        raise argparse.ArgumentTypeError(f"expected a Dask scheduler address such as tcp://host:8786, got {value!r}")
    return value


def _number(value: str) -> float:
    """The number written, or NaN for text that is none (every caller then refuses it with its own range)."""
    try:
        return float(value)
    except ValueError:
        return math.nan


def budget_ms(value: str) -> float:
    """An embedded deadline [ms]: finite, > 0, and not the 48 ms cycle budget (reported anyway)."""
    b = _number(value)
    if not (math.isfinite(b) and b > 0):
        raise argparse.ArgumentTypeError(f"expected a finite deadline > 0 ms, got {value!r}")
    if b == CYCLE_BUDGET_MS:
        raise argparse.ArgumentTypeError(
            f"{value} ms is the cycle budget, which every report shows already; choose another embedded deadline"
        )
    return b


def non_negative(value: str) -> float:
    v = _number(value)
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {value!r}")
    return v


def on_off(value: str) -> bool:
    v = value.lower()
    if v in ("on", "true", "1", "yes"):
        return True
    if v in ("off", "false", "0", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected on or off, got {value!r}")


#: The longest horizon the bench accepts [cycles] (the dense condensed QP has Nu m variables and 2 Ny ns rows per bound).
MAX_HORIZON = 200


def horizons(value: str) -> tuple[int, ...]:
    """``3,6,12``: increasing prediction horizons, each in [1, MAX_HORIZON]."""
    try:
        n = tuple(int(p) for p in value.split(","))
    except ValueError:
        n = ()
    if not n or any(not 1 <= k <= MAX_HORIZON for k in n) or list(n) != sorted(set(n)):
        raise argparse.ArgumentTypeError(f"expected increasing distinct integers in [1, {MAX_HORIZON}] such as 3,6,12,24,48, got {value!r}")
    return n


def sizes(value: str) -> dict[str, int]:
    parts = value.split(",")
    try:
        n = [int(p) for p in parts]
    except ValueError:
        n = []
    if len(n) != 3:
        raise argparse.ArgumentTypeError(f"expected three integers TRAIN,TEST,MSAP, got {value!r}")
    return dict(zip(("train", "test", "msap"), n))


def _writable_parent(path: Path) -> None:
    parent = path.resolve().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{path}: cannot write there ({parent} is not a writable folder)")


def given_path(value: str) -> Path:
    """A path written out: an empty one (``--out=``) would silently mean the current folder."""
    if not value.strip():
        raise argparse.ArgumentTypeError(f"expected a path, got {value!r} (an empty path would mean the current folder; write . for it)")
    return Path(value)


def out_dir(value: str) -> Path:
    """A results folder: new, or an existing writable folder (never a file)."""
    path = given_path(value)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{value} is a file; expected a folder")
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"{value}: the folder is not writable")
    else:
        _writable_parent(path)
    return path


def out_file(value: str) -> Path:
    """An output file: new or an existing file (never a folder), in a writable folder."""
    path = given_path(value)
    problem = output_file_problem(path)
    if problem is not None:
        raise argparse.ArgumentTypeError(problem)
    return path


def in_file(value: str) -> Path:
    """An existing, readable file."""
    path = Path(value)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{value}: no such file")
    if not os.access(path, os.R_OK):
        raise argparse.ArgumentTypeError(f"{value}: the file is not readable")
    return path


def in_dir(value: str) -> Path:
    """An existing folder."""
    path = Path(value)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{value}: no such folder")
    return path


def distinct(values: tuple[Any, ...] | list[Any], flag: str) -> tuple[Any, ...]:
    """``values`` when no value is given twice; a repeated value would run (and be counted) twice, so it is refused."""
    seen: set[Any] = set()
    for v in values:
        if v in seen:
            raise UsageError(f"{flag}: {v} is given more than once (each value runs once; list it once)")
        seen.add(v)
    return tuple(values)
