"""Offset-free prediction: an output-disturbance observer on the ELM, with stated gains, behind a measurement gate.

Model: z(k) = x(k) + d(k), x(k+1) = f(x(k), u(k)), d(k+1) = d(k) (an integrating output disturbance
that absorbs the model's bias on the plant). Per cycle, with the innovation
e = z(k) - f(x^(k-1), u(k-1)) - d^(k-1):

    x^(k) = f(x^(k-1), u(k-1)) + Lx e,      d^(k) = d^(k-1) + Ld e,

and the controller linearizes at x^(k) (filtered, not a raw noisy sample) and predicts x + d^ over its
horizon. Lx < 1 filters the measurement noise; Ld sets how fast a bias is learnt. The innovation's
spread (an exponentially weighted variance, weight ``VAR_WEIGHT``) sizes the constraint back-off.

The measurement gate (:class:`GateRule`) decides first whether z(k) is taken in at all:

* **plausibility**: every output inside the model's identification envelope [z_min, z_max] widened by
  ``gate_margin`` times its span on each side (``MPCConfig.gate_margin``, default 0.5);
* **innovation test** (with the observer): every |e_i| <= ``gate_sigmas`` * max(innovation spread_i,
  ``gate_floor`` * span_i) (defaults 6 spreads, floor 1 % of the span). The test starts after the observer's
  first ``WARMUP`` samples (the spread's memory, 1 / ``VAR_WEIGHT`` = 20 cycles: before, the spread is still
  learning the noise and would reject it); after ``gate_max_in_row`` rejections in a row the next plausible
  sample is taken in whatever its innovation (a lasting change of the plant is not a glitch).

A sample that fails is not taken into x^, d^ or the spread: the controller predicts x^(k) = f(x^(k-1), u(k-1))
from its model instead, and the step reports it (``info["measurement"]`` and the ``measurement_rejected``
counter). The rule is written once (:func:`gated_update`) for numpy and CasADi SX (the generated observer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.assembly import NUMPY

VAR_WEIGHT = 0.05  # weight of the newest squared innovation in its running variance (about 20 cycles)
WARMUP = round(1 / VAR_WEIGHT)  # samples taken in before the innovation test starts
#: ``info["measurement"]`` values: taken in; outside the plausible range; innovation too large.
ACCEPTED, IMPLAUSIBLE, INNOVATION = "accepted", "implausible", "innovation"


def innovation_update(x_pred: Any, z: Any, d: Any, var: Any, state_gain: float, disturbance_gain: float) -> tuple[Any, Any, Any]:
    """One observer correction, written once for numpy arrays and CasADi SX (the generated ``observer``):
    (x^, d^, innovation variance) from the prediction f(x^(k-1), u(k-1)) and the measurement z(k)."""
    e = z - x_pred - d
    return x_pred + state_gain * e, d + disturbance_gain * e, (1.0 - VAR_WEIGHT) * var + VAR_WEIGHT * e * e


@dataclass(frozen=True)
class GateRule:
    """The gate's numbers for one model and configuration (units of z: bar, deg, bar/deg, Nm, -)."""

    lo: np.ndarray  # (6,) lowest plausible z
    hi: np.ndarray  # (6,) highest plausible z
    floor2: np.ndarray  # (6,) the squared floor of the innovation spread
    sigmas: float  # innovation test in spreads (inf: no test)
    max_in_row: int  # rejections for innovation in a row before a plausible sample is taken in anyway

    @classmethod
    def of(cls, model: ELM, config: Any) -> GateRule:
        z_min, z_max = np.asarray(model.z_min_, float), np.asarray(model.z_max_, float)
        span = z_max - z_min
        widen = config.gate_margin * span if math.isfinite(config.gate_margin) else np.full_like(span, np.inf)
        return cls(z_min - widen, z_max + widen, (config.gate_floor * span) ** 2, float(config.gate_sigmas), int(config.gate_max_in_row))

    def plausible(self, z: np.ndarray) -> bool:
        """Every output finite and inside [lo, hi]."""
        return bool(np.all(z >= self.lo) and np.all(z <= self.hi))

    def describe(self) -> str:
        return f"z in [{self.lo.round(3).tolist()}, {self.hi.round(3).tolist()}], |innovation| <= {self.sigmas} spreads"


def gated_update(
    ops: Any, rule: GateRule, x_pred: Any, z: Any, d: Any, var: Any, gains: tuple[float, float], forced: Any
) -> tuple[Any, ...]:
    """The gate and the observer's correction, written once for ``ops`` = :data:`~hcci_mpc.problem.assembly.NUMPY`
    or ``CASADI``: (x^, d^, var, plausible, accepted); a rejected sample leaves d^ and var and gives x^ = x_pred.
    ``forced``: the rejections in a row reached ``max_in_row`` (a plausible sample is taken in)."""
    plausible = ops.all_true(ops.within(z, rule.lo, rule.hi))
    e = z - x_pred - d
    if math.isfinite(rule.sigmas):
        small = ops.all_true(ops.le(e * e, (rule.sigmas**2) * ops.fmax(var, rule.floor2)))
        accepted = ops.logic_and(plausible, ops.logic_or(small, forced))
    else:
        accepted = plausible
    x_new, d_new, var_new = innovation_update(x_pred, z, d, var, *gains)
    return (ops.where(accepted, x_new, x_pred), ops.where(accepted, d_new, d), ops.where(accepted, var_new, var), plausible, accepted)


class OutputDisturbanceObserver:
    """x^ and d^ of the model above behind the gate; ``reset`` starts from the first plausible measurement, d^ = 0."""

    def __init__(self, model: ELM, state_gain: float, disturbance_gain: float, rule: GateRule) -> None:
        self.model = model
        self.state_gain, self.disturbance_gain = state_gain, disturbance_gain
        self.rule = rule
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None
        self.d = np.zeros(self.model.n_outputs_)
        self.var = np.zeros(self.model.n_outputs_)
        self.in_row = 0  # samples rejected for their innovation in a row
        self.n_taken = 0  # samples taken in since the reset

    def update(self, z: np.ndarray, u_prev: np.ndarray) -> str:
        """Take the measurement z(k) (u_prev is u(k-1)) through the gate into (x^(k), d^(k)); returns the verdict
        (:data:`ACCEPTED`, :data:`IMPLAUSIBLE`, :data:`INNOVATION`). Before a first plausible sample x stays None."""
        if self.x is None:
            if self.rule.plausible(z):
                self.x = z.copy()
                self.n_taken = 1
                return ACCEPTED
            return IMPLAUSIBLE
        gains = (self.state_gain, self.disturbance_gain)
        x_pred = self.model.f(self.x, u_prev)
        self.x, self.d, self.var, plausible, accepted = gated_update(NUMPY, self.rule, x_pred, z, self.d, self.var, gains, self.forced)
        return self.commit(bool(plausible), bool(accepted))

    @property
    def forced(self) -> bool:
        """The next plausible sample is taken in whatever its innovation (warm-up, or rejections in a row)."""
        return self.n_taken < WARMUP or self.in_row >= self.rule.max_in_row

    def commit(self, plausible: bool, accepted: bool) -> str:
        """Count a verdict of the gate (also the generated observer's); returns it."""
        if accepted:
            self.in_row = 0
            self.n_taken += 1
            return ACCEPTED
        if not plausible:
            return IMPLAUSIBLE
        self.in_row += 1
        return INNOVATION

    @property
    def innovation_std(self) -> np.ndarray:
        return np.sqrt(self.var)
