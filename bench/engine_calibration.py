"""Calibration table of the virtual engine against the targets of issue 2.

Run: ``python -m hcci_mpc.bench.engine_calibration [--out results/engine_calibration.json]``.
Seeded; the same numbers come back on every run.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from hcci_mpc.constants import CA50, IMEP, OUTPUT_NAMES, PAPER_NOISE_STD, RMAX, RMAX_LIMIT, U_MAX, U_MIN, U_NOMINAL
from hcci_mpc.engine.virtual import VirtualEngine, steady_state
from hcci_mpc.io import atomic_write_text
from hcci_mpc.model.experiments import aprbs


def calibration(seed: int = 0) -> dict:
    """Nominal point, steady-state sensitivities, A-PRBS ranges and noise at the nominal point."""
    z0 = steady_state(U_NOMINAL)
    sens = {}
    for name, du in (("FM +1 mg", [1.0, 0, 0]), ("EVC +1 deg", [0, 1.0, 0]), ("SOI +1 deg", [0, 0, 1.0])):
        step = np.array(du) * (10.0 if name.startswith("SOI") else 1.0)
        dz = (steady_state(U_NOMINAL + step) - z0) / (10.0 if name.startswith("SOI") else 1.0)
        sens[name] = dict(zip(OUTPUT_NAMES, map(float, dz)))
    rng = np.random.default_rng(seed)
    B, K = 8, 2000
    U = aprbs(B * K, U_MIN, U_MAX, 5, 25, rng).reshape(K, B, 3)
    eng = VirtualEngine(batch=B, seed=seed)
    steps, partial = [], 0
    for u in U:
        steps.append(eng.step(u))
        partial += int(eng.last_info["partial"].sum())
    Z = np.array(steps).reshape(-1, 6)
    p5, p95 = np.percentile(Z, [5, 95], axis=0)
    eng = VirtualEngine(seed=seed + 1)
    Zn = np.array([eng.step(U_NOMINAL) for _ in range(4000)])[200:]
    proc = VirtualEngine(seed=seed + 1, measurement_noise=False)
    Zp = np.array([proc.step(U_NOMINAL) for _ in range(4000)])[200:]
    return {
        "nominal_point": dict(zip(OUTPUT_NAMES, map(float, z0))),
        "sensitivities_per_unit": sens,
        "aprbs_full_box": {
            "cycles": B * K,
            "p5": dict(zip(OUTPUT_NAMES, map(float, p5))),
            "p95": dict(zip(OUTPUT_NAMES, map(float, p95))),
            "share_rmax_above_3.5": float(np.mean(Z[:, RMAX] > RMAX_LIMIT)),
            "share_partial_burns": partial / (B * K),
        },
        "noise_at_nominal": {
            "std_total": {"IMEP": float(Zn[:, IMEP].std()), "CA50": float(Zn[:, CA50].std())},
            "std_process_only": {"IMEP": float(Zp[:, IMEP].std()), "CA50": float(Zp[:, CA50].std())},
            "paper_std": PAPER_NOISE_STD,
            "lag1_autocorrelation_CA50": float(np.corrcoef(Zn[1:, CA50], Zn[:-1, CA50])[0, 1]),
        },
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    c = calibration(args.seed)
    n = c["nominal_point"]
    print("nominal: " + ", ".join(f"{k} {v:.3f}" for k, v in n.items()))
    for k, v in c["sensitivities_per_unit"].items():
        print(f"d/d({k}): " + ", ".join(f"{kk} {vv:+.4f}" for kk, vv in v.items()))
    a = c["aprbs_full_box"]
    print("A-PRBS 5-95 %: " + ", ".join(f"{k} {a['p5'][k]:.2f}..{a['p95'][k]:.2f}" for k in OUTPUT_NAMES))
    print(f"Rmax > 3.5: {a['share_rmax_above_3.5']:.1%} of cycles; partial burns {a['share_partial_burns']:.1%}")
    s = c["noise_at_nominal"]
    print(
        f"noise at nominal: std IMEP {s['std_total']['IMEP']:.4f} bar (paper {s['paper_std']['IMEP']:.4f}), "
        f"CA50 {s['std_total']['CA50']:.3f} deg (paper {s['paper_std']['CA50']:.3f}); process only "
        f"{s['std_process_only']['IMEP']:.4f} / {s['std_process_only']['CA50']:.3f}"
    )
    if args.out:
        atomic_write_text(args.out, json.dumps(c, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
