"""Offset-free prediction: an output-disturbance observer on the ELM, with stated gains.

Model: z(k) = x(k) + d(k), x(k+1) = f(x(k), u(k)), d(k+1) = d(k) (an integrating output disturbance
that absorbs the model's bias on the plant). Per cycle, with the innovation
e = z(k) - f(x^(k-1), u(k-1)) - d^(k-1):

    x^(k) = f(x^(k-1), u(k-1)) + Lx e,      d^(k) = d^(k-1) + Ld e,

and the controller linearizes at x^(k) (filtered, not a raw noisy sample) and predicts x + d^ over its
horizon. Lx < 1 filters the measurement noise; Ld sets how fast a bias is learnt. The innovation's
spread (an exponentially weighted variance, weight ``VAR_WEIGHT``) sizes the constraint back-off.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hcci_mpc.model.elm import ELM

VAR_WEIGHT = 0.05  # weight of the newest squared innovation in its running variance (about 20 cycles)


def innovation_update(x_pred: Any, z: Any, d: Any, var: Any, state_gain: float, disturbance_gain: float) -> tuple[Any, Any, Any]:
    """One observer correction, written once for numpy arrays and CasADi SX (the generated ``observer``):
    (x^, d^, innovation variance) from the prediction f(x^(k-1), u(k-1)) and the measurement z(k)."""
    e = z - x_pred - d
    return x_pred + state_gain * e, d + disturbance_gain * e, (1.0 - VAR_WEIGHT) * var + VAR_WEIGHT * e * e


class OutputDisturbanceObserver:
    """x^ and d^ of the model above; ``reset`` starts from the first measurement with d^ = 0."""

    def __init__(self, model: ELM, state_gain: float, disturbance_gain: float) -> None:
        self.model = model
        self.state_gain, self.disturbance_gain = state_gain, disturbance_gain
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None
        self.d = np.zeros(self.model.n_outputs_)
        self.var = np.zeros(self.model.n_outputs_)

    def update(self, z: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The estimates (x^(k), d^(k)) after the measurement z(k); u_prev is u(k-1)."""
        if self.x is None:
            self.x = z.copy()
            return self.x, self.d
        self.x, self.d, self.var = innovation_update(
            self.model.f(self.x, u_prev), z, self.d, self.var, self.state_gain, self.disturbance_gain
        )
        return self.x, self.d

    @property
    def innovation_std(self) -> np.ndarray:
        return np.sqrt(self.var)
