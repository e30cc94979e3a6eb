"""CI timing-regression check: ``hcci-mpc bench --check BASELINE`` / ``--update-baseline BASELINE``.

The baseline stores, per (method, setting), the **timing ratio** median(solve_us) /
median(kernel_us) (for the methods whose declared timing is a controller step, ``Capabilities.timing`` of
``step`` or ``feedback``, median(step_us) / median(kernel_us): their cost is the code around the solve), where the calibration kernel
(a fixed small solve of the QP's size) is timed
in the same loop, cycle by cycle, interleaved with the solver; the ratio is the geometric mean
over the quick bench's cases. It also stores the deterministic counters per (case, plant,
method, setting): median iterations, status counts and the median QP suboptimality.

``--check`` reruns the quick bench, prints what moved and fails when a timing ratio grew by more
than ``TIMING_TOLERANCE`` (exit 3; a timing failure is retried once first: a real regression
fails twice, a noisy neighbour rarely does) or a counter changed beyond its tolerance (exit 4).
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.exceptions import DataFileError
from hcci_mpc.io import atomic_write_text
from hcci_mpc.model.identify import load_default_model

from .methods import capabilities_of
from .run import BenchSettings, run_bench

#: A ratio may grow by this factor before it counts as a regression. Chosen from repeated quick
#: runs on this 2-core machine (README, "CI timing check"): the tree against the committed baseline
#: moved the per-method ratios by 0.97x-1.08x, and an injected 2x slowdown moves its method by 2x.
TIMING_TOLERANCE = 1.5
ITER_TOL_REL, ITER_TOL_ABS = 0.2, 2  # median iterations
STATUS_TOL = 0.02  # share of cycles whose status may change
SUBOPT_TOL_ABS, SUBOPT_TOL_REL = 1e-6, 0.5  # median QP suboptimality
TIMING_FAIL, COUNTER_FAIL = 3, 4


def extract(summary: dict) -> dict:
    """Timing ratios per method/setting and counters per case/plant/method/setting."""
    ratios: dict[str, list] = {}
    counters = {}
    for r in summary["rows"]:
        key = f"{r['method']}|{r['setting']}"
        ratio = r.get("step_ratio") if capabilities_of(r).controller_timed else r.get("solve_ratio")
        if ratio:
            ratios.setdefault(key, []).append(ratio)
        counters[f"case{r['case']}|{r['plant']}|{key}"] = {
            "iterations_median": r["iterations"]["median"],
            "status_counts": r["status_counts"],
            "subopt_qp_median": r["subopt_qp"]["median"],
            "n_cycles": r["n_cycles"],
        }
    timing = {k: float(np.exp(np.mean(np.log(v)))) for k, v in ratios.items()}
    return {"timing_ratio": timing, "counters": counters}


def compare(base: dict, cur: dict) -> tuple[list[dict], bool, bool]:
    """Rows of what moved, and whether timing / counters failed."""
    moved, t_fail, c_fail = [], False, False
    for k, b in base["timing_ratio"].items():
        c = cur["timing_ratio"].get(k)
        if c is None:
            moved.append({"what": k, "kind": "timing", "baseline": b, "now": None, "change": None, "fail": True})
            c_fail = True
            continue
        change = c / b
        fail = change > TIMING_TOLERANCE
        t_fail |= fail
        if fail or abs(math.log(change)) > math.log(1.15):
            moved.append({"what": k, "kind": "timing ratio", "baseline": b, "now": c, "change": change, "fail": fail})
    for k, b in base["counters"].items():
        c = cur["counters"].get(k)
        if c is None:
            moved.append({"what": k, "kind": "counters", "baseline": "present", "now": "missing", "change": None, "fail": True})
            c_fail = True
            continue
        bi, ci = b["iterations_median"], c["iterations_median"]
        if bi is not None and ci is not None and abs(ci - bi) > max(ITER_TOL_ABS, ITER_TOL_REL * abs(bi)):
            moved.append({"what": k, "kind": "iterations", "baseline": bi, "now": ci, "change": ci - bi, "fail": True})
            c_fail = True
        n = max(1, b["n_cycles"])
        keys = set(b["status_counts"]) | set(c["status_counts"])
        diff = sum(abs(b["status_counts"].get(s, 0) - c["status_counts"].get(s, 0)) for s in keys) / 2
        if diff > STATUS_TOL * n:
            moved.append(
                {
                    "what": k,
                    "kind": "status counts",
                    "baseline": b["status_counts"],
                    "now": c["status_counts"],
                    "change": diff,
                    "fail": True,
                }
            )
            c_fail = True
        bs, cs = b["subopt_qp_median"], c["subopt_qp_median"]
        if bs is not None and cs is not None and abs(cs - bs) > SUBOPT_TOL_ABS + SUBOPT_TOL_REL * abs(bs):
            moved.append({"what": k, "kind": "subopt_qp median", "baseline": bs, "now": cs, "change": cs - bs, "fail": True})
            c_fail = True
    return moved, t_fail, c_fail


def print_table(moved: list[dict]) -> None:
    if not moved:
        print("nothing moved beyond 15 % (timing) or the counter tolerances")
        return
    print(f"{'what':58s} {'kind':18s} {'baseline':>12s} {'now':>12s} {'change':>9s}  verdict")
    for m in moved:
        fmt = lambda v: f"{v:12.4g}" if isinstance(v, (int, float)) else f"{str(v)[:12]:>12s}"  # noqa: E731
        ch = f"{m['change']:9.3g}" if isinstance(m["change"], (int, float)) else f"{'-':>9s}"
        print(f"{m['what'][:58]:58s} {m['kind']:18s} {fmt(m['baseline'])} {fmt(m['now'])} {ch}  {'FAIL' if m['fail'] else 'ok'}")


def load_baseline(path: Path) -> dict[str, Any]:
    """A baseline written by ``--update-baseline``; anything else is a clear error (before any run)."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataFileError(f"cannot read baseline {path}: {exc}") from None
    if not (
        isinstance(doc, dict)
        and doc.get("format") == "hcci-mpc/bench-baseline"
        and isinstance(doc.get("timing_ratio"), dict)
        and isinstance(doc.get("counters"), dict)
    ):
        raise DataFileError(f"{path} is not an hcci-mpc bench baseline (write one with --update-baseline)")
    return doc


def _quick_run(st: BenchSettings, out: Path | None, quiet: bool) -> dict[str, Any]:
    """A fresh measurement: into ``out`` if given (it must be new or empty: a check measures afresh and
    never deletes anything), else into a temporary folder of its own that it removes afterwards."""
    if out is not None:
        if Path(out).is_dir() and any(Path(out).iterdir()):
            raise DataFileError(f"--out {out} is not empty; a check measures afresh into a new or empty folder")
        return run_bench(load_default_model(), Path(out), st, quiet=quiet)
    with tempfile.TemporaryDirectory(prefix="hcci_mpc_check_") as tmp:
        return run_bench(load_default_model(), Path(tmp), st, quiet=quiet)


def run_check(
    st: BenchSettings, baseline: Path | None, update: Path | None, out: Path | None = None, quiet: bool = False, retries: int = 1
) -> int:
    """Update or check a baseline; returns the process exit code."""
    base = load_baseline(baseline) if update is None and baseline is not None else None
    if update is None and base is None:
        raise DataFileError("--check needs a baseline file")
    cur = extract(_quick_run(st, out, quiet))
    if update is not None:
        doc = {
            "format": "hcci-mpc/bench-baseline",
            "format_version": 1,
            "tolerances": {
                "timing_ratio_growth": TIMING_TOLERANCE,
                "iterations": [ITER_TOL_ABS, ITER_TOL_REL],
                "status_share": STATUS_TOL,
                "subopt_qp": [SUBOPT_TOL_ABS, SUBOPT_TOL_REL],
            },
            "settings": {
                "cases": list(st.cases),
                "plants": list(st.plants),
                "methods": list(st.methods),
                "cycles": st.cycles,
                "seed": st.seed,
            },
            **cur,
        }
        atomic_write_text(update, json.dumps(doc, indent=1))
        print(f"baseline written: {update} ({len(cur['timing_ratio'])} timing ratios, {len(cur['counters'])} counter sets)")
        return 0
    assert base is not None
    attempt = 0
    while True:
        moved, t_fail, c_fail = compare(base, cur)
        print_table(moved)
        if c_fail:
            print("counter regression (deterministic figures changed beyond their tolerance)")
            return COUNTER_FAIL
        if not t_fail:
            print(f"timing check passed (tolerance: a ratio may grow {TIMING_TOLERANCE}x)")
            return 0
        if attempt >= retries:
            print(f"timing regression: a ratio grew beyond {TIMING_TOLERANCE}x, twice in a row")
            return TIMING_FAIL
        attempt += 1
        print("timing ratio beyond tolerance; retrying once (a noisy neighbour rarely fails twice)")
        cur = extract(_quick_run(st, None, quiet))
