"""The bench's answer in one look: closed-loop loss vs NMPC against the clean p99 step, the Pareto frontier, and the
best method within each budget (read only from saved summary rows, by :mod:`hcci_mpc.bench.report`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .methods import FAMILIES, NMPC, capabilities_of

#: Closed-loop losses closer than this (a fraction, 1e-4 %) are the same loss on the frontier.
LOSS_TIE = 1e-6
#: The budgets the answer names [us]: one engine cycle at 2500 rpm, a 1 ms and a 100 us slot of an ECU's task.
BUDGETS_US = (("48 ms (one cycle at 2500 rpm)", 48_000.0), ("1 ms", 1_000.0), ("100 us", 100.0))


@dataclass(frozen=True)
class Point:
    """One method at its default settings over all cases and plants."""

    method: str
    family: str
    loss: float  # mean closed-loop loss vs NMPC (fraction)
    p99_us: float  # worst clean p99 step over the cases and plants
    holds: int  # fallbacks of its own closed loops (soft re-solves and holds)
    failures: int = 0  # cycles not solved at the bench's states (a declared budget reached aside)

    @property
    def eligible(self) -> bool:
        """On the frontier and in the answer only if it failed no cycle and its own loops never fell back."""
        return self.holds == 0 and self.failures == 0


def clean_p99(r: dict[str, Any]) -> float:
    """A summary row's p99 step from the clean timing pass (the headline), or the per-state one where a saved
    result predates the clean pass."""
    c = r.get("clean_us") or {}
    return float(c["p99"]) if c.get("p99") is not None else float(r["step_us"]["p99"])


def points(rows: list[dict[str, Any]]) -> list[Point]:
    """Every method with a closed-loop loss at its default settings (NMPC, the reference, included)."""
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        if r["setting"] == "default":
            by.setdefault(r["method"], []).append(r)
    out = []
    for m, rs in by.items():
        loss = [float(r["closed_loop_loss_vs_nmpc"]) for r in rs if r.get("closed_loop_loss_vs_nmpc") is not None]
        if loss:
            caps = capabilities_of(rs[0])
            holds = sum(int(r.get("fallbacks") or 0) for r in rs)
            budget_stop = "max_iterations" if caps.budget else None  # a declared budget reached is no failure
            bad = sum(n for r in rs for st, n in r["status_counts"].items() if st not in ("solved", budget_stop))
            out.append(Point(m, caps.family, float(np.mean(loss)), max(clean_p99(r) for r in rs), holds, bad))
    return out


def pareto(pts: list[Point]) -> set[str]:
    """The eligible methods no other eligible method beats on both loss and p99 step (lower is better on both; losses
    within ``LOSS_TIE`` are equal: twins of one algorithm differ by round-off only)."""
    ok = [p for p in pts if p.eligible]

    def dominated(p: Point) -> bool:
        return any(q.loss <= p.loss + LOSS_TIE and q.p99_us <= p.p99_us and (q.loss < p.loss - LOSS_TIE or q.p99_us < p.p99_us) for q in ok)

    return {p.method for p in ok if not dominated(p)}


def ordered(pts: list[Point]) -> list[Point]:
    """By family (linear MPC, RTI, SQP, NMPC): the frontier first, then the other eligible methods, by p99 step."""
    front = pareto(pts)
    return sorted(pts, key=lambda p: (FAMILIES.index(p.family), p.method not in front, not p.eligible, p.p99_us))


def budget_sentences(pts: list[Point]) -> list[str]:
    """One sentence per budget: the eligible method of lowest closed-loop loss whose clean p99 fits it (NMPC aside,
    the reference), with its figures (the ECU profiles' answer is :mod:`hcci_mpc.bench.ecu_fit`'s)."""
    out = []
    cands = [p for p in pts if p.method != NMPC and p.eligible]
    for name, us in BUDGETS_US:
        fit = [p for p in cands if p.p99_us <= us]
        if not fit:
            out.append(f"- Within {name}: no method's p99 step fits.")
            continue
        least = min(p.loss for p in fit)  # the lowest loss, the fastest of the methods tied with it
        best = min((p for p in fit if p.loss <= least + LOSS_TIE), key=lambda p: p.p99_us)
        out.append(
            f"- Within {name}: **{best.method}** ({best.family}), closed-loop loss vs NMPC {100 * best.loss:+.2f} %, "
            f"p99 step {best.p99_us:,.0f} us on this machine ({len(fit)} of {len(cands)} methods fit)."
        )
    return out


__all__ = ["BUDGETS_US", "Point", "budget_sentences", "clean_p99", "ordered", "pareto", "points"]
