"""Recurrent extreme learning machine (ELM) of the paper, and a linear ARX baseline.

Model (paper eqs. elm_model_actual, ELM_train), for order n0 = 1::

    x(k)     = [u(k), z(k)]                             (n0 > 1: older u, then older z appended)
    x_s      = 2 (x - x_min) / (x_max - x_min) - 1      (training min/max)
    phi      = psi(Wr' x_s + br)                        (psi = sigmoid)
    z(k+1)   = z_min + (z_max - z_min)/2 * (1 + W' phi)

Wr, br are drawn once from U(-1, 1) with ``random_state``; W solves the ridge
problem min ||H W - Y||^2 + ridge ||W||^2 by an SVD least-squares solve of the
augmented system [H; sqrt(ridge) I] W = [Y; 0] (no explicit inverse).

Sequences follow the data convention of :mod:`hcci_mpc.model.experiments`: row k holds
u[k] and the pre-cycle output z[k]; predictions are aligned with ``z[order:]``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc import __version__
from hcci_mpc.exceptions import InputRangeError, ModelFormatError, NotFittedError, ShapeError
from hcci_mpc.io import atomic_write_text, read_text

ACTIVATIONS = ("sigmoid", "tanh")
MODEL_FORMAT = "hcci-mpc/elm"
MODEL_FORMAT_VERSION = 1


def activation(a: Any, kind: str, exp: Callable[[Any], Any] = np.exp, tanh: Callable[[Any], Any] = np.tanh) -> Any:
    """The hidden activation psi(a): sigmoid 1 / (1 + e^-a) or tanh (numpy, or CasADi with ``exp``/``tanh``)."""
    return 1.0 / (1.0 + exp(-a)) if kind == "sigmoid" else tanh(a)


def activation_derivative(phi: np.ndarray, kind: str) -> np.ndarray:
    """psi'(a) from phi = psi(a): phi (1 - phi) for the sigmoid, 1 - phi^2 for tanh."""
    return phi * (1.0 - phi) if kind == "sigmoid" else 1.0 - phi * phi


def features(u: np.ndarray, z: np.ndarray, order: int) -> np.ndarray:
    """Regressors x(k) = [u(k) .. u(k-n0+1), z(k) .. z(k-n0+1)] for k = n0-1 .. K-1."""
    K = u.shape[0]
    cols = [u[order - 1 - i : K - i] for i in range(order)]
    cols += [z[order - 1 - i : K - i] for i in range(order)]
    return np.hstack(cols)


def _check_sequences(u: np.ndarray, z: np.ndarray, order: int, n_u: int | None = None, n_z: int | None = None):
    u = np.asarray(u, dtype=float)
    z = np.asarray(z, dtype=float)
    if u.ndim != 2 or z.ndim != 2 or u.shape[0] != z.shape[0]:
        raise ShapeError(f"u and z must be 2-D with the same number of rows, got {u.shape} and {z.shape}")
    if n_u is not None and u.shape[1] != n_u:
        raise ShapeError(f"u must have {n_u} columns, got {u.shape[1]}")
    if n_z is not None and z.shape[1] != n_z:
        raise ShapeError(f"z must have {n_z} columns, got {z.shape[1]}")
    if u.shape[0] < order + 1:
        raise ShapeError(f"need at least order + 1 = {order + 1} rows, got {u.shape[0]}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(z))):
        raise InputRangeError("u and z must be finite (NaN or inf found)")
    return u, z


def rmse_scaled(z_true: np.ndarray, z_pred: np.ndarray, z_min: np.ndarray, z_max: np.ndarray) -> float:
    """The paper's RMSE (eq. rmse_eqn): outputs scaled to [-1, 1], squared errors summed over outputs."""
    e = (np.asarray(z_true) - np.asarray(z_pred)) * (2.0 / (np.asarray(z_max) - np.asarray(z_min)))
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


class _SequenceModel:
    """Shared scaling, feature and simulation logic of the ELM and the ARX baseline."""

    order: int

    def _fit_scaling(self, u: np.ndarray, z: np.ndarray) -> None:
        self.u_min_ = u.min(axis=0)
        self.u_max_ = u.max(axis=0)
        self.z_min_ = z.min(axis=0)
        self.z_max_ = z.max(axis=0)
        if np.any(self.u_max_ <= self.u_min_) or np.any(self.z_max_ <= self.z_min_):
            raise InputRangeError("every input and output column must vary in the training data")
        self.x_min_ = np.concatenate([self.u_min_] * self.order + [self.z_min_] * self.order)
        self.x_max_ = np.concatenate([self.u_max_] * self.order + [self.z_max_] * self.order)
        self.n_inputs_ = u.shape[1]
        self.n_outputs_ = z.shape[1]

    def _scale_x(self, X: np.ndarray) -> np.ndarray:
        return 2.0 * (X - self.x_min_) / (self.x_max_ - self.x_min_) - 1.0

    def _scale_z(self, Z: np.ndarray) -> np.ndarray:
        return 2.0 * (Z - self.z_min_) / (self.z_max_ - self.z_min_) - 1.0

    def _unscale_z(self, Zs: np.ndarray) -> np.ndarray:
        return self.z_min_ + 0.5 * (self.z_max_ - self.z_min_) * (1.0 + Zs)

    def _check_fitted(self) -> None:
        if not hasattr(self, "z_min_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet: call fit(u, z) or load a model")

    def _forward_scaled(self, Xs: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def predict(self, u: np.ndarray, z: np.ndarray) -> np.ndarray:
        """One-step (series-parallel) predictions of z[order:], from measured u and z."""
        self._check_fitted()
        u, z = _check_sequences(u, z, self.order, self.n_inputs_, self.n_outputs_)
        X = features(u, z, self.order)[:-1]
        return self._unscale_z(self._forward_scaled(self._scale_x(X)))

    def simulate(self, u: np.ndarray, z_init: np.ndarray) -> np.ndarray:
        """Multi-step (parallel) predictions of z[order:len(u)], predictions fed back.

        ``z_init`` (order, n) holds the measured z[0..order-1]; only inputs are used after.
        """
        self._check_fitted()
        u = np.asarray(u, dtype=float)
        z_init = np.atleast_2d(np.asarray(z_init, dtype=float))
        if z_init.shape != (self.order, self.n_outputs_):
            raise ShapeError(f"z_init must have shape ({self.order}, {self.n_outputs_}), got {z_init.shape}")
        if u.ndim != 2 or u.shape[1] != self.n_inputs_ or u.shape[0] <= self.order:
            raise ShapeError(f"u must have shape (K > {self.order}, {self.n_inputs_}), got {u.shape}")
        K, o = u.shape[0], self.order
        us = 2.0 * (u - self.u_min_) / (self.u_max_ - self.u_min_) - 1.0
        zs = list(self._scale_z(z_init))  # most recent last
        out = np.empty((K - o, self.n_outputs_))
        for k in range(o - 1, K - 1):
            x = np.concatenate([us[k - i] for i in range(o)] + [zs[-1 - i] for i in range(o)])
            zn = self._forward_scaled(x[None, :])[0]
            out[k - o + 1] = zn
            zs.append(zn)
        return self._unscale_z(out)

    def score(self, u: np.ndarray, z: np.ndarray) -> float:
        """The paper's scaled RMSE of one-step predictions on (u, z)."""
        zp = self.predict(u, z)
        return rmse_scaled(z[self.order :], zp, self.z_min_, self.z_max_)


class ELM(_SequenceModel):
    """Recurrent extreme learning machine, scikit-learn style.

    Parameters
    ----------
    n_hidden : int
        Hidden units n_h (paper: 20).
    ridge : float
        Ridge coefficient lambda (paper: 1e-3).
    order : int
        System order n0 (paper: 1).
    activation : {"sigmoid", "tanh"}
        Hidden activation psi (paper: sigmoid).
    random_state : int
        Seed of the random input weights Wr and biases br.
    """

    def __init__(
        self,
        n_hidden: int = 20,
        ridge: float = 1e-3,
        order: int = 1,
        activation: str = "sigmoid",
        random_state: int = 0,
    ) -> None:
        self.n_hidden = n_hidden
        self.ridge = ridge
        self.order = order
        self.activation = activation
        self.random_state = random_state

    def get_params(self) -> dict:
        """Hyper-parameters as a dict (scikit-learn convention)."""
        return {
            "n_hidden": self.n_hidden,
            "ridge": self.ridge,
            "order": self.order,
            "activation": self.activation,
            "random_state": self.random_state,
        }

    def _validate_params(self) -> None:
        if not (isinstance(self.n_hidden, (int, np.integer)) and self.n_hidden >= 1):
            raise InputRangeError(f"n_hidden must be an integer >= 1, got {self.n_hidden!r}")
        if not (np.isfinite(self.ridge) and self.ridge >= 0):
            raise InputRangeError(f"ridge must be finite and >= 0, got {self.ridge!r}")
        if not (isinstance(self.order, (int, np.integer)) and self.order >= 1):
            raise InputRangeError(f"order must be an integer >= 1, got {self.order!r}")
        if self.activation not in ACTIVATIONS:
            raise InputRangeError(f"activation must be one of {list(ACTIVATIONS)}, got {self.activation!r}")

    def _hidden(self, Xs: np.ndarray) -> np.ndarray:
        out: np.ndarray = activation(Xs @ self.Wr_ + self.br_, self.activation)
        return out

    def _forward_scaled(self, Xs: np.ndarray) -> np.ndarray:
        return self._hidden(Xs) @ self.W_

    def fit(self, u: np.ndarray, z: np.ndarray, segments: list[tuple[int, int]] | None = None) -> ELM:
        """Fit on sequences u (K, m), z (K, n); ``segments`` (start, stop) rows keep pairs from crossing gaps."""
        self._validate_params()
        u, z = _check_sequences(u, z, self.order)
        self.__dict__.pop("_lin", None)  # cached linearization constants of a previous fit
        self._fit_scaling(u, z)
        X, Y = _pairs(u, z, self.order, segments)
        rng = np.random.default_rng(self.random_state)
        n_in = X.shape[1]
        self.Wr_ = rng.uniform(-1.0, 1.0, size=(n_in, self.n_hidden))
        self.br_ = rng.uniform(-1.0, 1.0, size=self.n_hidden)
        H = self._hidden(self._scale_x(X))
        Ys = self._scale_z(Y)
        self.W_ = ridge_solve(H, Ys, self.ridge)
        self.n_train_pairs_ = int(X.shape[0])
        return self

    @property
    def n_params_(self) -> int:
        """(n+m) n_h + n_h + n_h n for order 1; 320 for the paper's structure."""
        self._check_fitted()
        return int(self.Wr_.size + self.br_.size + self.W_.size)

    # -------------------------------------------------------------- Jacobian
    def jacobian(self, z: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Analytic Jacobian of the paper (sec. IV-A) at (z, u), physical units: A = df/dz, B = df/du.

        df/dx = diag((z_max - z_min)/2) W' diag(psi') Wr' diag(2/(x_max - x_min)).
        """
        self._check_fitted()
        if self.order != 1:
            raise ShapeError("jacobian(z, u) is defined for order 1 (the MPC's state-space form)")
        x = np.concatenate([np.asarray(u, dtype=float), np.asarray(z, dtype=float)])
        phi = activation(self._scale_x(x) @ self.Wr_ + self.br_, self.activation)
        dpsi = activation_derivative(phi, self.activation)
        J = (0.5 * (self.z_max_ - self.z_min_))[:, None] * ((self.W_.T * dpsi) @ self.Wr_.T) * (2.0 / (self.x_max_ - self.x_min_))
        m = self.n_inputs_
        return J[:, m:], J[:, :m]

    def linearize(self, z: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """f(z, u), A = df/dz and B = df/du in one pass (order 1; the MPC's per-cycle call)."""
        c = self.__dict__.get("_lin")
        if c is None:
            self._check_fitted()
            if self.order != 1:
                raise ShapeError("linearize(z, u) is defined for order 1")
            scale = 2.0 / (self.x_max_ - self.x_min_)
            half = 0.5 * (self.z_max_ - self.z_min_)
            c = self._lin = (
                scale,
                -self.x_min_ * scale - 1.0,
                self.Wr_,
                self.br_,
                self.W_ * half,  # output weights with the de-normalisation built in
                self.z_min_ + half,
                self.Wr_.T * scale,
                self.n_inputs_,
            )
        scale, offset, Wr, br, W_half, f0, WrT_scaled, m = c
        xs = np.concatenate((u, z)) * scale + offset
        phi = activation(xs @ Wr + br, self.activation)
        dpsi = activation_derivative(phi, self.activation)
        f = f0 + phi @ W_half
        J = (W_half.T * dpsi) @ WrT_scaled
        return f, J[:, m:], J[:, :m]

    def f(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One model step z(k+1) = f(z(k), u(k)) in physical units (order 1)."""
        self._check_fitted()
        if self.order != 1:
            raise ShapeError("f(z, u) is defined for order 1")
        x = np.concatenate([np.asarray(u, dtype=float), np.asarray(z, dtype=float)])
        return self._unscale_z(self._forward_scaled(self._scale_x(x)[None, :]))[0]

    # ----------------------------------------------------------- CasADi export
    def to_casadi(self, name: str = "elm"):
        """CasADi functions (f, jac): f(z, u) -> z_next and jac(z, u) -> (df/dz, df/du), scaling built in."""
        self._check_fitted()
        if self.order != 1:
            raise ShapeError("to_casadi() exports order-1 models (z, u) -> z_next")
        import casadi as ca

        n, m = self.n_outputs_, self.n_inputs_
        z = ca.SX.sym("z", n)
        u = ca.SX.sym("u", m)
        x = ca.vertcat(u, z)
        xs = 2.0 * (x - ca.DM(self.x_min_)) / ca.DM(self.x_max_ - self.x_min_) - 1.0
        a = ca.mtimes(ca.DM(self.Wr_.T), xs) + ca.DM(self.br_)
        phi = activation(a, self.activation, ca.exp, ca.tanh)
        zn = ca.DM(self.z_min_) + 0.5 * ca.DM(self.z_max_ - self.z_min_) * (1.0 + ca.mtimes(ca.DM(self.W_.T), phi))
        f = ca.Function(name, [z, u], [zn], ["z", "u"], ["z_next"])
        jac = ca.Function(name + "_jacobian", [z, u], [ca.jacobian(zn, z), ca.jacobian(zn, u)], ["z", "u"], ["A", "B"])
        return f, jac

    # ------------------------------------------------------------ save / load
    def to_dict(self, **extra) -> dict:
        """JSON-ready dict of hyper-parameters, scaling and weights (floats round-trip exactly)."""
        self._check_fitted()
        return {
            "format": MODEL_FORMAT,
            "format_version": MODEL_FORMAT_VERSION,
            "package_version": __version__,
            "hyperparameters": self.get_params(),
            "n_inputs": self.n_inputs_,
            "n_outputs": self.n_outputs_,
            "scaling": {
                "u_min": self.u_min_.tolist(),
                "u_max": self.u_max_.tolist(),
                "z_min": self.z_min_.tolist(),
                "z_max": self.z_max_.tolist(),
            },
            "weights": {"Wr": self.Wr_.tolist(), "br": self.br_.tolist(), "W": self.W_.tolist()},
            **extra,
        }

    def save(self, path: Path | str, **extra: Any) -> None:
        """Write the model as JSON (atomically); ``extra`` adds fields such as seeds and data hash."""
        atomic_write_text(path, json.dumps(self.to_dict(**extra), indent=1))

    @classmethod
    def from_dict(cls, d: dict) -> ELM:
        """Rebuild a fitted model from :meth:`to_dict` output, checking format and shapes."""
        if not isinstance(d, dict) or d.get("format") != MODEL_FORMAT:
            raise ModelFormatError(f"not an hcci-mpc ELM model (format={d.get('format') if isinstance(d, dict) else None!r})")
        if d.get("format_version") != MODEL_FORMAT_VERSION:
            raise ModelFormatError(f"unsupported ELM format_version {d.get('format_version')!r}")
        try:
            hp = d["hyperparameters"]
            model = cls(**{k: hp[k] for k in ("n_hidden", "ridge", "order", "activation", "random_state")})
            model._validate_params()
            sc, w = d["scaling"], d["weights"]
            n, m = _count(d, "n_outputs"), _count(d, "n_inputs")
            arrays = {k: np.array(sc[k], dtype=float) for k in ("u_min", "u_max", "z_min", "z_max")}
            Wr, br, W = (np.array(w[k], dtype=float) for k in ("Wr", "br", "W"))
        except ModelFormatError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFormatError(f"ELM model file is incomplete or malformed: {exc!r}") from exc
        nh, o = model.n_hidden, model.order
        expected = {
            "u_min": (m,),
            "u_max": (m,),
            "z_min": (n,),
            "z_max": (n,),
            "Wr": ((n + m) * o, nh),
            "br": (nh,),
            "W": (nh, n),
        }
        got = {**{k: v.shape for k, v in arrays.items()}, "Wr": Wr.shape, "br": br.shape, "W": W.shape}
        for k, shape in expected.items():
            if got[k] != shape:
                raise ModelFormatError(f"ELM model field {k!r} has shape {got[k]}, expected {shape}")
        _check_values({**arrays, "Wr": Wr, "br": br, "W": W})
        if np.any(arrays["u_max"] <= arrays["u_min"]) or np.any(arrays["z_max"] <= arrays["z_min"]):
            raise ModelFormatError("ELM model scaling has max <= min")
        model.n_inputs_, model.n_outputs_ = m, n
        model.u_min_, model.u_max_ = arrays["u_min"], arrays["u_max"]
        model.z_min_, model.z_max_ = arrays["z_min"], arrays["z_max"]
        model.x_min_ = np.concatenate([model.u_min_] * o + [model.z_min_] * o)
        model.x_max_ = np.concatenate([model.u_max_] * o + [model.z_max_] * o)
        model.Wr_, model.br_, model.W_ = Wr, br, W
        return model

    @classmethod
    def load(cls, path: Path | str) -> ELM:
        """Load a JSON model written by :meth:`save`."""
        text = read_text(path, "ELM model", ModelFormatError)
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ModelFormatError(f"ELM model {path} is not valid JSON: {exc}") from exc
        try:
            return cls.from_dict(d)
        except ModelFormatError as exc:
            raise ModelFormatError(f"{path}: {exc}") from None


#: The largest magnitude a model file's weights and scaling bounds may hold: an identified ELM's are O(1) (weights on
#: scaled signals) to O(100) (bounds in physical units); beyond this the predictions and their Jacobians overflow.
MAX_MAGNITUDE = 1e6


def _count(d: dict, key: str) -> int:
    """A model file's integer count (``n_inputs``, ``n_outputs``): a JSON integer >= 1, never a string or a float."""
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ModelFormatError(f"ELM model field {key!r} must be an integer >= 1, got {v!r}")
    return v


def _check_values(arrays: dict[str, np.ndarray]) -> None:
    """A model file's weights and scaling bounds: finite, and within +-MAX_MAGNITUDE (named where not)."""
    if not all(np.all(np.isfinite(v)) for v in arrays.values()):
        raise ModelFormatError("ELM model contains non-finite numbers")
    for k, v in arrays.items():
        if v.size and np.max(np.abs(v)) > MAX_MAGNITUDE:
            raise ModelFormatError(
                f"ELM model field {k!r} holds {np.max(np.abs(v)):.3g}; every weight and bound must be within "
                f"+-{MAX_MAGNITUDE:g} (an identified model's are O(1) to O(100))"
            )


class ARX(_SequenceModel):
    """Linear ARX baseline of the same order: z_s(k+1) = Theta' [x_s(k), 1], ridge least squares."""

    def __init__(self, order: int = 1, ridge: float = 1e-6) -> None:
        self.order = order
        self.ridge = ridge

    def _forward_scaled(self, Xs: np.ndarray) -> np.ndarray:
        return Xs @ self.Theta_[:-1] + self.Theta_[-1]

    def fit(self, u: np.ndarray, z: np.ndarray, segments: list[tuple[int, int]] | None = None) -> ARX:
        """Fit on sequences (same convention as :class:`ELM`)."""
        u, z = _check_sequences(u, z, self.order)
        self._fit_scaling(u, z)
        X, Y = _pairs(u, z, self.order, segments)
        Xs = np.hstack([self._scale_x(X), np.ones((X.shape[0], 1))])
        self.Theta_ = ridge_solve(Xs, self._scale_z(Y), self.ridge)
        return self


def ridge_solve(H: np.ndarray, Y: np.ndarray, ridge: float) -> np.ndarray:
    """argmin ||H W - Y||^2 + ridge ||W||^2 via least squares on the augmented system."""
    k = H.shape[1]
    Ha = np.vstack([H, np.sqrt(ridge) * np.eye(k)]) if ridge > 0 else H
    Ya = np.vstack([Y, np.zeros((k, Y.shape[1]))]) if ridge > 0 else Y
    W, *_ = np.linalg.lstsq(Ha, Ya, rcond=None)
    return W


def _pairs(u, z, order, segments):
    """Training pairs (x(k), z(k+1)) within each segment [start, stop)."""
    segments = segments or [(0, u.shape[0])]
    Xs, Ys = [], []
    for a, b in segments:
        if b - a < order + 1:
            continue
        Xs.append(features(u[a:b], z[a:b], order)[:-1])
        Ys.append(z[a + order : b])
    if not Xs:
        raise ShapeError("no training pairs: segments are shorter than order + 1")
    return np.vstack(Xs), np.vstack(Ys)
