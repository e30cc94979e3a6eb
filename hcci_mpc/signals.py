"""Names, units and the actuator box of the engine signals, written down once.

Inputs  u = [FM, EVC, SOI]: fuel mass [mg/cycle], exhaust valve closing [deg aETDC],
start of injection [deg aCTDC].
Outputs z = [IMEP, CA50, Pmax, Rmax, torque, lambda]: [bar], [deg, paper sign:
CA50 = -theta50 so -7.6 means 7.6 deg after TDC], [bar], [bar/deg], [N m], [-].
"""

from __future__ import annotations

import numpy as np

INPUT_NAMES: tuple[str, ...] = ("FM", "EVC", "SOI")
INPUT_UNITS: tuple[str, ...] = ("mg/cycle", "deg aETDC", "deg aCTDC")
OUTPUT_NAMES: tuple[str, ...] = ("IMEP", "CA50", "Pmax", "Rmax", "torque", "lambda")
OUTPUT_UNITS: tuple[str, ...] = ("bar", "deg", "bar", "bar/deg", "N m", "-")

N_INPUTS = len(INPUT_NAMES)
N_OUTPUTS = len(OUTPUT_NAMES)

#: Actuator box of the paper (section V-B).
U_MIN = np.array([19.0, -121.0, 272.0])
U_MAX = np.array([25.0, -100.0, 375.0])
#: Nominal operating point of the design notes.
U_NOMINAL = np.array([22.0, -110.0, 320.0])

#: Measurement-noise standard deviations observed on the real engine (paper
#: variances 0.0012 bar^2 and 1.76 deg^2). They are the *total* variability.
PAPER_NOISE_STD = {"IMEP": float(np.sqrt(0.0012)), "CA50": float(np.sqrt(1.76))}

IMEP, CA50, PMAX, RMAX, TORQUE, LAMBDA = range(N_OUTPUTS)
FM, EVC, SOI = range(N_INPUTS)


def describe_inputs() -> str:
    """Human-readable list of the inputs with units and box."""
    return ", ".join(
        f"{n} [{lo:g}, {hi:g}] {unit}"
        for n, unit, lo, hi in zip(INPUT_NAMES, INPUT_UNITS, U_MIN, U_MAX)
    )
