"""The paper's MPC configuration as data, in one place, with validation that names the field.

Defaults are the paper's section V: Ny = Nu = 3, Q1 = diag(500, 1) per step on (IMEP, CA50),
Q2 = diag(20, 1, 1) per step on (dFM, dEVC, dSOI), the actuator box, increment limits,
output bounds, the Rmax bound of case 2 and the measurement-noise variances.
Change any of it with keyword arguments (``MPCConfig(n_y=5)``, ``config.replace(mode="soft")``)
or a TOML file (:meth:`MPCConfig.from_toml`). The paper's three cases are registered in
:mod:`hcci_mpc.problem.cases` (``get_case(2).config()`` adds Rmax <= 3.5 bar/deg).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, TypeVar

from hcci_mpc.constants import N_INPUTS, N_OUTPUTS, OUTPUT_NAMES, PAPER_NOISE_VAR, U_MAX, U_MIN
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.io import read_text

T = TypeVar("T")

#: The largest cost weight (q1, q2, soft_l1, soft_l2): the paper's are 1 to 500 and the slack penalty 1e4; past this
#: the condensed Hessian's products (weights times squared sensitivities) lose all precision or overflow.
MAX_WEIGHT = 1e8

CONSTRAINT_MODES = ("hard", "soft")
DISTURBANCE_MODELS = ("none", "output")


@dataclass(frozen=True)
class MPCConfig:
    """Linear MPC of the paper (units: bar, deg, mg/cycle, bar/deg)."""

    n_y: int = 3  # prediction horizon Ny [cycles]
    n_u: int = 3  # control horizon Nu [cycles], 1 <= Nu <= Ny
    q1: tuple[float, ...] = (500.0, 1.0)  # weights per step on the tracked outputs (IMEP, CA50)
    q2: tuple[float, ...] = (20.0, 1.0, 1.0)  # weights per step on (dFM, dEVC, dSOI)
    u_min: tuple[float, ...] = tuple(float(v) for v in U_MIN)  # the paper's actuator box
    u_max: tuple[float, ...] = tuple(float(v) for v in U_MAX)
    du_min: tuple[float, ...] = (-6.0, -22.0, -103.0)
    du_max: tuple[float, ...] = (6.0, 22.0, 103.0)
    tracked: tuple[int, ...] = (0, 1)  # indices of z tracked as y (C selects IMEP and CA50)
    y_min: tuple[float, ...] = (2.1, -14.0)
    y_max: tuple[float, ...] = (3.55, -2.0)
    constrained_states: tuple[int, ...] = ()  # indices of z bounded but not tracked (case 2: (3,) = Rmax)
    x_min: tuple[float, ...] = ()  # bounds of those states (-inf allowed)
    x_max: tuple[float, ...] = ()
    mode: str = "hard"  # "hard" (the paper's) or "soft" (slacks on output and state rows)
    soft_l1: float = 1e4  # exact l1 penalty per unit of slack (per bar, deg, bar/deg)
    soft_l2: float = 10.0  # small quadratic slack term (makes the QP strictly convex in the slacks)
    noise_var: tuple[float, ...] = (PAPER_NOISE_VAR["IMEP"], PAPER_NOISE_VAR["CA50"])  # [bar^2, deg^2] on tracked outputs
    # offset-free prediction (hcci_mpc.control.estimation); the default chosen by measurement (README, "The MPC"):
    disturbance: str = "output"  # "output" (observer, offset-free) or "none" (the paper's: linearize at z(k))
    observer_state_gain: float = 0.5  # share of the innovation taken into the state estimate, (0, 1]
    observer_disturbance_gain: float = 0.1  # share taken into the output-disturbance estimate, (0, 1]
    backoff_kappa: float = 1.0  # with "output": state bounds tightened by kappa innovation spreads
    # the measurement gate (hcci_mpc.control.estimation; inf turns a test off):
    gate_margin: float = 0.5  # plausible z: the identification envelope widened by this share of its span per side
    gate_sigmas: float = 6.0  # with "output": |innovation| at most this many spreads
    gate_floor: float = 0.01  # floor of the spread in the innovation test, as a share of each output's span
    gate_max_in_row: int = 2  # innovation rejections in a row before a plausible sample is taken in anyway

    def __post_init__(self) -> None:
        self._validate()

    # ---------------------------------------------------------------- checks
    def _validate(self) -> None:
        """Every field against its allowed range, in this order (the first violation is the error)."""
        self._validate_horizons()
        self._validate_sizes()
        self._validate_weights_and_bounds()
        self._validate_modes()

    def _bad(self, name: str, why: str) -> None:
        raise InputRangeError(f"MPCConfig.{name}: {why} (got {getattr(self, name)!r})")

    def _validate_horizons(self) -> None:
        for name in ("n_y", "n_u"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not (1 <= v <= 50):
                self._bad(name, "must be an integer in [1, 50]")
        if self.n_u > self.n_y:
            self._bad("n_u", f"must satisfy 1 <= n_u <= n_y = {self.n_y}")

    def _validate_sizes(self) -> None:
        bad = self._bad
        p, m = len(self.tracked), N_INPUTS
        for name, size in (("q2", m), ("u_min", m), ("u_max", m), ("du_min", m), ("du_max", m)):
            if len(getattr(self, name)) != size:
                bad(name, f"must have {size} entries, one per input")
        if not (1 <= p <= N_OUTPUTS) or len(set(self.tracked)) != p or not all(0 <= i < N_OUTPUTS for i in self.tracked):
            bad("tracked", f"must be distinct output indices in [0, {N_OUTPUTS - 1}]")
        for name in ("q1", "y_min", "y_max", "noise_var"):
            if len(getattr(self, name)) != p:
                bad(name, f"must have {p} entries, one per tracked output")
        s = len(self.constrained_states)
        if len(set(self.constrained_states)) != s or not all(0 <= i < N_OUTPUTS for i in self.constrained_states):
            bad("constrained_states", f"must be distinct state indices in [0, {N_OUTPUTS - 1}]")
        for name in ("x_min", "x_max"):
            if len(getattr(self, name)) != s:
                bad(name, f"must have {s} entries, one per constrained state")

    def _validate_weights_and_bounds(self) -> None:
        bad = self._bad
        for name in ("q1", "q2"):
            if not all(math.isfinite(w) and 0 < w <= MAX_WEIGHT for w in getattr(self, name)):
                bad(name, f"weights must be in (0, {MAX_WEIGHT:g}] (the QP Hessian must be positive definite and finite)")
        for name in ("u_min", "u_max", "du_min", "du_max"):
            if not all(math.isfinite(v) for v in getattr(self, name)):
                bad(name, "must be finite")
        for lo_name, hi_name in (("u_min", "u_max"), ("du_min", "du_max"), ("y_min", "y_max"), ("x_min", "x_max")):
            lo, hi = getattr(self, lo_name), getattr(self, hi_name)
            for name, values in ((lo_name, lo), (hi_name, hi)):
                if any(not isinstance(v, (int, float)) or math.isnan(v) for v in values):
                    bad(name, "must be numbers, not NaN (inf allowed for output and state bounds)")
            if any(a > b for a, b in zip(lo, hi)):
                bad(lo_name, f"must be <= {hi_name} entry by entry")
        if not all(a <= 0 <= b for a, b in zip(self.du_min, self.du_max)):
            bad("du_min", "increment bounds must contain 0 (du_min <= 0 <= du_max)")

    def _validate_modes(self) -> None:
        bad = self._bad
        if self.mode not in CONSTRAINT_MODES:
            bad("mode", f"must be one of {list(CONSTRAINT_MODES)}")
        for name in ("soft_l1", "soft_l2"):
            if not (math.isfinite(getattr(self, name)) and 0 < getattr(self, name) <= MAX_WEIGHT):
                bad(name, f"must be in (0, {MAX_WEIGHT:g}]")
        if not all(math.isfinite(v) and v >= 0 for v in self.noise_var):
            bad("noise_var", "variances must be finite and >= 0")
        if self.disturbance not in DISTURBANCE_MODELS:
            bad("disturbance", f"must be one of {list(DISTURBANCE_MODELS)}")
        for name in ("observer_state_gain", "observer_disturbance_gain"):
            if not (isinstance(getattr(self, name), (int, float)) and 0 < getattr(self, name) <= 1):
                bad(name, "must be a gain in (0, 1]")
        if not (math.isfinite(self.backoff_kappa) and self.backoff_kappa >= 0):
            bad("backoff_kappa", "must be finite and >= 0")
        self._validate_gate()

    def _validate_gate(self) -> None:
        bad = self._bad
        for name in ("gate_margin", "gate_sigmas", "gate_floor"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v) or v < 0:
                bad(name, "must be a number >= 0 (inf turns the test off)")
        if self.gate_sigmas == 0:
            bad("gate_sigmas", "must be > 0 (inf turns the innovation test off)")
        if not math.isfinite(self.gate_floor):
            bad("gate_floor", "must be finite")
        v = self.gate_max_in_row
        if not isinstance(v, int) or isinstance(v, bool) or not (0 <= v <= 1000):
            bad("gate_max_in_row", "must be an integer in [0, 1000]")

    # ----------------------------------------------------------- constructors
    def replace(self, **changes: Any) -> MPCConfig:
        """A validated copy with some fields changed; unknown names are an error."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise InputRangeError(f"unknown MPCConfig field(s): {sorted(unknown)}; known: {[f.name for f in fields(self)]}")
        values = {k: _as_field(k, v, getattr(self, k)) for k, v in changes.items()}
        for k, v in values.items():
            _check_type(k, v, getattr(self, k))
        return replace(self, **values)

    def pair(self, make: Callable[[MPCConfig], T]) -> dict[bool, T]:
        """The (primary, soft-constrained) problem pair ``{False: make(self), True: make(soft)}``: the one object
        twice when this configuration is already soft (what the failure policy re-solves on a failed cycle)."""
        primary = make(self)
        return {False: primary, True: primary if self.mode == "soft" else make(self.replace(mode="soft"))}

    @classmethod
    def from_toml(cls, path: Path | str, base: MPCConfig | None = None) -> MPCConfig:
        """Read fields from a TOML file (top-level keys named as the fields; 'inf' allowed) over ``base``."""
        if sys.version_info >= (3, 11):
            import tomllib
        else:  # Python 3.10
            import tomli as tomllib
        text = read_text(path, "MPC config", InputRangeError)
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InputRangeError(f"MPC config {path} is not valid TOML: {exc}") from exc
        return (base or cls()).replace(**data)

    def to_dict(self) -> dict:
        """Plain dict (JSON-ready; infinities as strings)."""
        return {k: _json_safe(v) for k, v in asdict(self).items()}

    @property
    def tracked_names(self) -> list[str]:
        return [OUTPUT_NAMES[i] for i in self.tracked]

    @property
    def constrained_names(self) -> list[str]:
        return [OUTPUT_NAMES[i] for i in self.constrained_states]


def _kind(v: Any) -> str:
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, int):
        return "an integer"
    if isinstance(v, float):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, tuple):
        return "a list"
    return type(v).__name__


def _check_type(name: str, value: Any, default: Any) -> None:
    """A changed field has its default's type: a string, an integer, a number (an integer is one too), or a list of
    integers / numbers; anything else names the field, the type wanted and the one given."""
    if isinstance(default, tuple):
        want_int = name in INDEX_FIELDS
        ok = isinstance(value, tuple) and all(
            not isinstance(x, bool) and (isinstance(x, int) if want_int else isinstance(x, (int, float))) for x in value
        )
        wanted = "a list of integers (indices)" if want_int else "a list of numbers"
    elif isinstance(default, (bool, str)):
        ok, wanted = type(value) is type(default), _kind(default)
    elif isinstance(default, int):
        ok, wanted = isinstance(value, int) and not isinstance(value, bool), "an integer"
    else:
        ok, wanted = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
    if not ok:
        raise InputRangeError(f"MPCConfig.{name}: must be {wanted}, got {_kind(value)} ({value!r})")


#: Tuple fields that hold indices (integers), not numbers.
INDEX_FIELDS = ("tracked", "constrained_states")


def _as_field(name: str, v: Any, default: Any) -> Any:
    """Lists (from TOML or JSON) become tuples of numbers; 'inf' / '-inf' (how :meth:`MPCConfig.to_dict` writes
    infinities) become floats where a number is expected. Other values are left for the type check."""
    if isinstance(default, tuple) and isinstance(v, list):
        return tuple(_as_number(name, x) for x in v)
    if isinstance(default, float) and isinstance(v, str) and v.strip().lower() in ("inf", "+inf", "-inf"):
        return float(v)
    return v


def _as_number(name: str, x: Any) -> Any:
    if isinstance(x, str):
        try:
            return float(x)
        except ValueError:
            raise InputRangeError(f"MPCConfig.{name}: {x!r} is not a number") from None
    return x


def _json_safe(v):
    if isinstance(v, tuple):
        return [_json_safe(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


@dataclass(frozen=True)
class HardBounds:
    """The checks' bounds, written once and read by the numpy contract (:mod:`hcci_mpc.control.contract`) and the
    generated C (:mod:`hcci_mpc.problem.symbolic`): the hard increment and input bounds over the control horizon as
    rows ``[dU; u_prev + H dU]`` within ``[lo, hi]``, and the box the input check accepts u(k-1) in (the actuator box
    widened by ``ROUND_OFF`` of its size, for a previous move clipped to it)."""

    H: Any  # (Nu m, Nu m): u(k+i) - u(k-1) = sum of the moves up to i
    lo: Any  # (2 Nu m,) lower bounds of [dU; u]
    hi: Any  # (2 Nu m,)
    u_lo: Any  # (m,) lowest u(k-1) the input check accepts
    u_hi: Any  # (m,)
    rows_map: Any  # (2 Nu m, Nu m) = [I; H]: [dU; u - u(k-1)] = rows_map dU
    u_mask: Any  # (2 Nu m,) 1 on the input rows (they add u(k-1)), 0 on the increment rows
    u_rows: Any  # (2 Nu m,) which input each row adds

    ROUND_OFF = 1e-9

    @classmethod
    def of(cls, c: MPCConfig) -> HardBounds:
        import numpy as np

        nu, m = c.n_u, len(c.u_min)
        u_min, u_max = np.asarray(c.u_min, dtype=float), np.asarray(c.u_max, dtype=float)
        tol = cls.ROUND_OFF * np.maximum(1.0, np.abs(u_max))
        H = np.kron(np.tril(np.ones((nu, nu))), np.eye(m))
        return cls(
            H,
            np.concatenate([np.tile(np.asarray(c.du_min, float), nu), np.tile(u_min, nu)]),
            np.concatenate([np.tile(np.asarray(c.du_max, float), nu), np.tile(u_max, nu)]),
            u_min - tol,
            u_max + tol,
            np.vstack([np.eye(nu * m), H]),
            np.concatenate([np.zeros(nu * m), np.ones(nu * m)]),
            np.concatenate([np.zeros(nu * m, dtype=int), np.tile(np.arange(m), nu)]),
        )
