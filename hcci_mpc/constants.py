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

#: Measurement-noise variances observed on the real engine (paper section V-B): IMEP [bar^2],
#: CA50 [deg^2]. They are the *total* cycle-to-cycle variability at the nominal point.
PAPER_NOISE_VAR = {"IMEP": 0.0012, "CA50": 1.76}

#: One engine cycle at 2500 rpm [ms]: the controller's whole budget per cycle.
CYCLE_BUDGET_MS = 48.0

#: Ringing limit of the paper's case 2: Rmax <= 3.5 bar/deg.
RMAX_LIMIT = 3.5
#: The same noise as standard deviations [bar], [deg].
PAPER_NOISE_STD = {k: float(np.sqrt(v)) for k, v in PAPER_NOISE_VAR.items()}

IMEP, CA50, PMAX, RMAX, TORQUE, LAMBDA = range(N_OUTPUTS)
FM, EVC, SOI = range(N_INPUTS)
