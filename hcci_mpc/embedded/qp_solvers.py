"""The QP solvers of the C step, one row each: what the build compiles and links for it, its C table
(``hcci_qp_solver.h``), its iteration cap and its scratch size.

A new C QP solver is one C file implementing ``hcci_qp_solver.h`` (its ``const hcci_qp_solver`` table) and a module
whose ``register(registry)`` adds its row, named once in ``QP_SOLVER_MODULES`` (or a row added here); a C step's
row (:mod:`hcci_mpc.embedded.steps`) then names it (``tests/recipes/toy_c_step.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hcci_mpc.qp import CERTIFIED_VIOLATION
from hcci_mpc.registry import Registry

PRIMAL_TOL = 1e-6  # DAQP's default, what the Python DAQP sessions verify against
PRIMAL_TOL_SINGLE = 1e-4  # the float build's (about 1e-7 relative on bounds of size 100-400, with margin)


def daqp_arena_reals(n: int, m: int) -> int:
    """DAQP's allocations for a QP of n variables with simple bounds and m rows in all (m - n rows of A), in reals:
    its matrix M (n (m - n)), the factors ((n + 1)(n + 2)), per-row and per-variable vectors (8 m + 12 n) and the
    alignment of some 30 allocations (512). DAQP does not check its allocations, so the bound must hold: tests check
    the measured peak against it (``tests/test_embedded_step.py``)."""
    return n * (m - n) + (n + 1) * (n + 2) + 8 * m + 12 * n + 512


def daqp_cap(nv: int, na: int) -> int:
    """DAQP's iteration cap per QP: twice the QP's two-sided rows (an active-set iteration adds or drops one row),
    84 at the paper's N = 3, where the most measured is 33 (the soft re-solve with every hard row infeasible; 28
    over the stress set's 10,000 cold states: ``python -m hcci_mpc.bench.stress``)."""
    return 2 * (nv + na)


def _daqp_arena(nv: int, na: int, nr: int, real_bytes: int) -> int:
    return daqp_arena_reals(nv, nv + na) * real_bytes


def _dual_arena(nv: int, na: int, nr: int, real_bytes: int) -> int:
    """hcci_qp_dual.c's scratch: the factor and the squarings' matrices, P^-1 G' and the per-row vectors [bytes]."""
    return (2 * nv * nv + 2 * nv + nv * nr + 9 * nr) * real_bytes + 4 * nr + 64


def _no_defines(single: bool) -> dict[str, Any]:
    return {}


def _dual_defines(single: bool) -> dict[str, Any]:
    return {
        "HCCI_DUAL_EPS": f"{PRIMAL_TOL_SINGLE if single else PRIMAL_TOL:.17g}",  # eps_primal = eps_gap
        "HCCI_DUAL_CERTIFIED": f"{CERTIFIED_VIOLATION:.17g}",
    }


@dataclass(frozen=True)
class QPSolverC:
    """One QP solver of the C step. ``sources``: its C files (in ``hcci_mpc/embedded``); ``table``: the
    ``hcci_qp_solver`` it defines; ``vendored``: "daqp" when it links DAQP's sources (downloaded, compiled once);
    ``cap(nv, na)``: the iteration cap per QP ``hcci_init`` sets, for a QP of ``nv`` variables and ``na`` rows of A
    (the step's worst case is bounded by it); ``fixed_mode``: it can run exactly ``max_iter``
    iterations; ``iterative``: it stops at a tolerance that float round-off reaches (a looser float replay);
    ``folder``: where its C files are (default: this package's)."""

    name: str
    sources: tuple[str, ...]
    table: str
    cap: Callable[[int, int], int]
    arena_bytes: Callable[[int, int, int, int], int]
    defines: Callable[[bool], dict[str, Any]] = _no_defines
    vendored: str = ""
    fixed_mode: bool = False
    iterative: bool = False
    description: str = ""
    folder: Path = Path(__file__).parent

    def paths(self) -> list[Path]:
        """Its C files."""
        return [self.folder / name for name in self.sources]


QP_SOLVER_MODULES: tuple[str, ...] = ()  # extension modules, each with register(registry)
QP_SOLVERS: Registry[QPSolverC] = Registry("C QP solver", QP_SOLVER_MODULES)
for _row in (
    QPSolverC(
        "daqp",
        ("hcci_qp_daqp.c",),
        "hcci_qp_solver_daqp",
        cap=daqp_cap,
        arena_bytes=_daqp_arena,
        vendored="daqp",
        description="DAQP (dual active set) from the sources of its pinned release, allocating from an arena",
    ),
    QPSolverC(
        "dual",
        ("hcci_qp_dual.c",),
        "hcci_qp_solver_dual",
        cap=lambda nv, na: 5000,  # dual_gradient_fast's default (the controller's max_iter sets another)
        arena_bytes=_dual_arena,
        defines=_dual_defines,
        fixed_mode=True,
        iterative=True,
        description="the improved dual gradient method (GPAD, restart, Jacobi scaling, the certified step)",
    ),
):
    QP_SOLVERS.register(_row.name, _row)


def qp_solver(name: str) -> QPSolverC:
    """The C QP solver called ``name``; an unknown name is an error listing the known ones."""
    return QP_SOLVERS.get(name)
