"""Accuracy ladders: the named settings along which the bench climbs a method's accuracy.

Every ladder starts with ``default`` (the solver's own defaults, no setting changed). Dual
gradient methods climb iteration budgets, first-order and interior-point solvers climb
tolerances, active-set solvers are exact and have no ladder; ``quick`` keeps a subset.
A solver declares its ladder where it is registered (``solvers/__init__.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

Settings = dict[str, Any]

BUDGETS = (5, 10, 20, 50, 100, 200, 500, 1000)  # iterations
QUICK_BUDGETS = (10, 50, 200)
EPSILONS = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)  # solver tolerances
QUICK_EPSILONS = (1e-3, 1e-6)


@dataclass(frozen=True)
class Ladder:
    """Named settings, loose to tight, and the names the quick bench keeps."""

    steps: tuple[tuple[str, Settings], ...] = ()
    quick: tuple[str, ...] = ()

    def settings(self, quick: bool = False) -> dict[str, Settings]:
        """Setting name -> solver settings, ``default`` first."""
        keep = set(self.quick) if quick else {name for name, _ in self.steps}
        return {"default": {}, **{name: dict(s) for name, s in self.steps if name in keep}}

    def order(self) -> list[str]:
        """All setting names along the ladder (``default`` first)."""
        return ["default"] + [name for name, _ in self.steps]


EXACT = Ladder()  # active-set solvers: default settings only


def iteration_ladder(param: str = "max_iter") -> Ladder:
    """An iteration budget: stop at the tolerance or after k iterations, whichever comes first."""
    return Ladder(tuple((f"iter{k}", {param: k}) for k in BUDGETS), tuple(f"iter{k}" for k in QUICK_BUDGETS))


def tolerance_ladder(
    settings_for: Callable[[float], Settings],
    tolerances: tuple[float, ...] = EPSILONS,
    quick: tuple[float, ...] = QUICK_EPSILONS,
    prefix: str = "eps",
) -> Ladder:
    """A tolerance ladder; ``settings_for(eps)`` names the solver's own tolerance settings."""
    return Ladder(tuple((f"{prefix}{e:.0e}", settings_for(e)) for e in tolerances), tuple(f"{prefix}{e:.0e}" for e in quick))
