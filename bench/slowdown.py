"""The CI's proof that its timing check can fail: ``HCCI_MPC_SLOWDOWN="name=factor[,name=factor]"`` makes the named
QP solvers ``factor`` times slower for one bench run (a busy-wait after each solve, its solve time scaled), so that
``hcci-mpc bench --check`` must report a timing regression. Benchmark code only: the solvers know nothing of it."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from collections.abc import Callable, Iterator
from typing import Any

from hcci_mpc import solvers
from hcci_mpc.exceptions import InputRangeError

VARIABLE = "HCCI_MPC_SLOWDOWN"
MAX_FACTOR = 100.0  # the CI injects 2; a larger factor only makes the busy-wait longer (inf would never end)


def parse(text: str) -> dict[str, float]:
    """``name=factor[,name=factor]`` with each factor in [1, MAX_FACTOR]; a malformed part is a clear error."""
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, factor = part.partition("=")
        try:
            value = float(factor)
        except ValueError:
            value = float("nan")
        if not (1.0 <= value <= MAX_FACTOR) or not name.strip():
            raise InputRangeError(f"{VARIABLE}: expected name=factor with a factor in [1, {MAX_FACTOR:g}], got {part!r}")
        out[name.strip()] = value
    return out


def environment_factors() -> dict[str, float]:
    """``HCCI_MPC_SLOWDOWN`` read and checked (each factor in range, each name a registered QP solver); {} if unset."""
    factors = parse(os.environ.get(VARIABLE, ""))
    unknown = sorted(set(factors) - set(solvers.registry().names()))
    if unknown:
        raise InputRangeError(f"{VARIABLE}: unknown solver(s) {unknown}; available: {', '.join(solvers.available())}")
    return factors


def _slowed(fn: Callable[..., Any], factor: float) -> Callable[..., Any]:
    def slow(*args: Any, **kwargs: Any) -> Any:
        sol = fn(*args, **kwargs)
        if sol is not None:
            end = time.perf_counter() + (factor - 1.0) * sol.solve_time
            while time.perf_counter() < end:  # busy-wait so the solve takes `factor` times as long
                pass
            sol.solve_time *= factor
        return sol

    return slow


def _slowed_session(cls: Callable[..., Any], factor: float) -> Callable[..., Any]:
    def make(**settings: Any) -> Any:
        inner = cls(**settings)
        inner.solve = _slowed(inner.solve, factor)
        return inner

    return make


@contextlib.contextmanager
def from_environment() -> Iterator[dict[str, float]]:
    """For a ``with`` block: the solvers named in ``HCCI_MPC_SLOWDOWN`` replaced by slowed copies (none if unset)."""
    factors = environment_factors()
    reg = solvers.registry()
    with contextlib.ExitStack() as stack:
        for name, factor in factors.items():
            b = solvers.get(name)
            slowed = dataclasses.replace(
                b,
                solve_fn=_slowed(b.solve_fn, factor),
                session_cls=None if b.session_cls is None else _slowed_session(b.session_cls, factor),
            )
            stack.enter_context(reg.swapped(name, slowed))
        yield factors
