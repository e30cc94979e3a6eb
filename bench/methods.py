"""The methods the bench compares and their accuracy ladders (settings pass through unchanged).

Each method has a ``default`` setting (the solver's own defaults) and a ladder of named
settings. Dual methods climb iteration budgets; first-order and interior-point solvers climb
tolerances; active-set solvers are exact and run at their defaults only; NMPC climbs IPOPT
tolerances. ``quick`` keeps a subset.
"""

from __future__ import annotations

from hcci_mpc import solvers

from hcci_mpc.exceptions import InputRangeError

NMPC = "nmpc-ipopt"
BUDGETS = (5, 10, 20, 50, 100, 200, 500, 1000)
EPSILONS = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)
IPOPT_TOLS = (1e-4, 1e-6, 1e-8)
QUICK_BUDGETS = (10, 50, 200)
QUICK_EPSILONS = (1e-3, 1e-6)
QUICK_IPOPT_TOLS = (1e-6,)


def _eps_settings(solver: str, eps: float) -> dict:
    if "osqp" in solver:
        return {"eps_abs": eps, "eps_rel": eps}
    if "clarabel" in solver:
        return {"tol_gap_abs": eps, "tol_gap_rel": eps, "tol_feas": eps}
    if "proxqp" in solver:
        return {"eps_abs": eps}
    if "piqp" in solver:
        return {"eps_abs": eps, "eps_rel": eps}
    raise KeyError(solver)


def ladder(method: str, quick: bool = False) -> dict[str, dict]:
    """Setting name -> solver settings for one method (``default`` first)."""
    out: dict[str, dict] = {"default": {}}
    budgets = QUICK_BUDGETS if quick else BUDGETS
    eps = QUICK_EPSILONS if quick else EPSILONS
    if method in ("dual-gradient-paper", "dual-gradient-fast"):
        # an iteration budget: stop at the tolerance or after k iterations, whichever comes first
        out.update({f"iter{k}": {"max_iter": k} for k in budgets})
    elif method == NMPC:
        out.update({f"tol{t:.0e}": {"tol": t} for t in (QUICK_IPOPT_TOLS if quick else IPOPT_TOLS)})
    elif any(s in method for s in ("osqp", "clarabel", "proxqp", "piqp")):
        out.update({f"eps{e:.0e}": _eps_settings(method, e) for e in eps})
    return out


def all_methods() -> list[str]:
    """Every method that can run here: the QP solvers, then NMPC."""
    return list(solvers.available()) + [NMPC]


def parse_methods(text: str | None) -> list[str]:
    """A comma-separated list of method names; unknown names list the allowed ones."""
    known = all_methods()
    if not text:
        return known
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in known]
    if bad:
        raise InputRangeError(f"unknown method(s) {bad}; allowed: {', '.join(known)}")
    return names
