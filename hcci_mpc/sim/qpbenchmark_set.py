"""The closed-loop QPs as a qpbenchmark test set (``hcci-mpc qp-export --format qpbenchmark --out DIR``).

Writes, for the chosen (case, mode) pairs:

* ``DIR/problems/HCCI_C<case>_<mode>_<plant>.npz``: the K QPs of that closed loop in qpsolvers' form, the moves'
  and slacks' bounds as ``lb``/``ub`` (the rows of G that are one variable's bound become the box), the other rows
  in G, h; no equalities; ``names`` (``HCCI_C<case>_<mode>_<plant>_<cycle>``), ``x_star`` (the exact solution,
  DAQP cross-checked; NaN where infeasible), ``status_star`` and ``objective_star`` (J* without the constant);
* ``DIR/hcci_mpc_qps.py``: a test-set module after qpbenchmark's convention (module ``hcci_mpc_qps``, class
  ``HcciMpcQps``, a ``__main__`` calling ``qpbenchmark.main``), so that ``python DIR/hcci_mpc_qps.py run`` and
  ``... report`` work with qpbenchmark installed and nothing else (this package is not imported there);
* ``DIR/test_set.json``: what was exported (cases, modes, plant, seed, cycles, disturbance, the configurations).

Every file is NPZ or JSON (no pickle); nothing in DIR is removed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.io import atomic_write_npz, atomic_write_text, write_json
from hcci_mpc.qp import QP

from .qp_set import QPCase

MODULE = "hcci_mpc_qps"  # qpbenchmark loads class HcciMpcQps from module hcci_mpc_qps


def box_form(qp: QP) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(G, h, lb, ub): the rows that bound one variable each (the moves' du_max / du_min rows, the slacks' own rows)
    as the box, the rest as rows. Checked: a row moved to the box has exactly one nonzero, +-1."""
    lb, ub = np.full(qp.n, -np.inf), np.full(qp.n, np.inf)
    keep = np.ones(qp.m, dtype=bool)
    for blk in qp.blocks:
        if blk.name not in ("du_max", "du_min", "slack"):
            continue
        for r in range(blk.start, blk.stop):
            nz = np.flatnonzero(qp.G[r])
            if len(nz) != 1 or abs(qp.G[r, nz[0]]) != 1.0:
                raise InputRangeError(f"row {r} of block {blk.name} is not a bound of one variable")
            j, s = int(nz[0]), float(qp.G[r, nz[0]])
            if s > 0:
                ub[j] = min(ub[j], qp.h[r])
            else:
                lb[j] = max(lb[j], -qp.h[r])
            keep[r] = False
    return qp.G[keep], qp.h[keep], lb, ub


def _arrays(cases: list[QPCase], prefix: str) -> dict[str, np.ndarray]:
    forms = [box_form(c.qp) for c in cases]
    nan = np.full(cases[0].qp.n, np.nan)
    return {
        "names": np.array([f"{prefix}_{k:04d}" for k in range(len(cases))]),
        "P": np.stack([c.qp.P for c in cases]),
        "q": np.stack([c.qp.q for c in cases]),
        "G": np.stack([f[0] for f in forms]),
        "h": np.stack([f[1] for f in forms]),
        "lb": np.stack([f[2] for f in forms]),
        "ub": np.stack([f[3] for f in forms]),
        "x_star": np.stack([nan if c.x_star is None else c.x_star for c in cases]),
        "status_star": np.array([c.status_star for c in cases]),
        "objective_star": np.array([np.nan if c.x_star is None else c.qp.objective(c.x_star) - c.qp.const for c in cases]),
    }


def write_test_set(sets: dict[tuple[int, str], list[QPCase]], out: Path, plant: str, meta: dict[str, Any]) -> int:
    """Write the test set (see the module docstring) for {(case, mode): its QPs}; returns the number of problems."""
    out = Path(out)
    total = 0
    for (case, mode), cases in sets.items():
        if not cases:
            raise InputRangeError(f"no QPs for case {case}, mode {mode}")
        prefix = f"HCCI_C{case}_{mode}_{plant}"
        atomic_write_npz(out / "problems" / f"{prefix}.npz", _arrays(cases, prefix), compressed=True)
        total += len(cases)
    atomic_write_text(out / f"{MODULE}.py", TEST_SET_MODULE)
    (out / "results").mkdir(exist_ok=True)  # where qpbenchmark writes its results CSV and report
    write_json(out / "test_set.json", {**meta, "problems": total, "module": f"{MODULE}.py", "class": "HcciMpcQps"})
    return total


TEST_SET_MODULE = '''"""HCCI MPC closed-loop QPs: a qpbenchmark test set (written by ``hcci-mpc qp-export --format qpbenchmark``).

The condensed QPs of the paper's linearized MPC met along closed loops of a gasoline HCCI engine model (one file per
case, constraint mode and plant in ``problems/``; ``test_set.json`` says how they were made). Run with qpbenchmark
installed (nothing else needed): ``python hcci_mpc_qps.py run``, then ``python hcci_mpc_qps.py report``. The exact
solution of every problem is stored beside it (``x_star``, ``objective_star``) for outside checks.
"""

import glob
import os

import numpy as np
import qpbenchmark
from qpbenchmark.benchmark import main

HERE = os.path.dirname(os.path.abspath(__file__))


class HcciMpcQps(qpbenchmark.TestSet):
    """Closed-loop QPs of the HCCI engine MPC (dense, small: 9 to 18 variables)."""

    @property
    def description(self) -> str:
        return "Condensed MPC QPs met along closed loops of a gasoline HCCI engine (Janakiraman et al.'s ELM MPC)."

    @property
    def title(self) -> str:
        return "HCCI MPC closed-loop test set"

    @property
    def sparse_only(self) -> bool:
        return False

    def __iter__(self):
        for path in sorted(glob.glob(os.path.join(HERE, "problems", "*.npz"))):
            with np.load(path, allow_pickle=False) as f:
                for i, name in enumerate(f["names"]):
                    P, q, G, h, lb, ub = (f[k][i] for k in ("P", "q", "G", "h", "lb", "ub"))
                    yield qpbenchmark.Problem(P, q, G, h, None, None, lb, ub, name=str(name))


if __name__ == "__main__":
    main(test_set_path=os.path.abspath(__file__), results_path=os.path.join(HERE, "results", "hcci_mpc_qps.csv"))
'''


__all__ = ["box_form", "write_test_set"]
