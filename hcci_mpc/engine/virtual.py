"""Virtual gasoline HCCI engine: a cycle-to-cycle recompression (NVO) model.

It plays the test bench of the paper (there are no engine data here). The model is
the project's design: five states carried from cycle to
cycle (blowdown temperature, unburned fuel, residual O2, trapped mass, wall
temperature), NVO heat release set by SOI, adiabatic mixing at IVC, ignition by an
Arrhenius (Livengood-Wu, He-form) threshold integral, a Wiebe burn whose duration
comes from thermal stratification, Woschni heat transfer, the exact integrating
factor for the pressure trace (giving Pmax and Rmax), work giving IMEP and torque,
and lambda from the trapped air.

Everything is vectorised over a batch of independent cylinders: ``step(u)`` takes
``u`` of shape (3,) or (B, 3) and returns ``z`` of shape (6,) or (B, 6), in the
order and units of :mod:`hcci_mpc.constants`.

Deviations from the design notes (each needed to make the model well behaved):

* Late / partial-burn branch: the notes switch to the partial-burn rule only when the
  ignition integral never reaches 1 in the window, which makes a charge igniting at
  59 deg aTDC burn worse than one that does not ignite at all. Here the branch is
  taken when the integral has not reached 1 by ``theta_partial`` (12 deg aTDC), with
  CA10 = 12 + 20 (1 - min(I_end, 1)), so CA10 is continuous in the charge state.
* Misfire guard: a spark-assist floor on the combustion efficiency in the
  partial-burn branch, eta >= min(eta(theta50), ``eta_guard``), so a partial burn never
  burns less than a spark-assisted flame at the same phasing would. Without it complete misfire is an absorbing cold state
  (the engine stalls, as a real NVO engine without spark assist does); with it a cold
  misfired engine recovers through its hot late-burn exhaust and the unburned fuel
  burning in the next NVO. Guard events are counted in ``info['guard']``.
* Heat released after the closed-cycle window (very late burns) goes to the exhaust.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from hcci_mpc.constants import INPUT_NAMES, INPUT_UNITS, N_INPUTS, N_OUTPUTS, U_MAX, U_MIN, U_NOMINAL
from hcci_mpc.exceptions import InputRangeError, ShapeError

ATM = 101325.0  # Pa, the reference pressure of the ignition-delay correlation
M_O2, M_AIR = 32.0, 28.9  # g/mol, molar masses of O2 and of air (for the O2 mole percent)
# Wiebe burn x_b = 1 - exp(-a y^3), y = (theta - theta_0) / duration: a = 6.908 burns 99.9 % by y = 1;
# x_b = 10 %, 50 % at y = 0.2479, 0.4645, and the 10-90 % duration is 0.4455 of the whole.
WIEBE_A, WIEBE_Y10, WIEBE_Y50, WIEBE_Y10_90 = 6.908, 0.2479, 0.4645, 0.4455
#: A warm, burning starting state (T_bd K, m_u kg, y_O2 -, m_c kg) from which the nominal state settles.
INITIAL_STATE = (900.0, 3e-7, 0.05, 4e-4)


@dataclass(frozen=True)
class EngineParams:
    """All constants of the virtual engine, SI units unless the name says otherwise."""

    # geometry
    bore: float = 0.086  # m
    stroke: float = 0.086  # m
    rod: float = 0.1455  # m (assumed)
    compression_ratio: float = 11.25
    rpm: float = 1800.0
    n_cylinders: int = 4
    cam_duration: float = 119.0  # deg
    ivc_fixed: float = -131.0  # deg aTDC (intake cam fixed)
    symmetric_nvo: bool = False  # if True, IVO = -EVC
    # boundary conditions
    p_im: float = 1.00e5  # Pa
    p_ivc: float = 0.98e5  # Pa
    p_em: float = 1.02e5  # Pa
    T_im: float = 305.0  # K
    eps_w: float = 0.12  # wall heating of the fresh charge
    # gas and fuel
    R: float = 287.0  # J/kg/K
    c_p: float = 1100.0  # J/kg/K
    c_v_r: float = 850.0  # J/kg/K, residual during NVO
    LHV: float = 43e6  # J/kg
    afr_stoich: float = 14.6
    h_fg: float = 350e3  # J/kg
    o2_per_fuel: float = 3.4  # kg O2 per kg fuel
    y_o2_air: float = 0.232
    k_c: float = 1.33  # compression polytropic exponent
    gamma: float = 1.30  # closed-cycle ratio of specific heats
    k_e: float = 1.36  # expansion polytropic exponent
    k_bd: float = 1.33  # blowdown exponent
    kappa_fm: float = 0.42  # paper FM [mg] -> physical fuel per cylinder-cycle [mg]
    # ignition (He-form delay in a Livengood-Wu integral)
    A_tau: float = 950.0
    tau_ref: float = 1.3e-7  # s
    p_exp: float = 1.05
    T_A: float = 8000.0  # K
    phi_exp: float = 0.77
    chi_exp: float = 1.41
    # burn
    strat: float = 0.032
    burn_min: float = 1.0  # deg, CA10-90 bounds
    burn_max: float = 40.0
    eta_max: float = 0.97
    theta_eta: float = 22.0  # deg aTDC
    eta_width: float = 2.5  # deg
    theta_partial: float = 12.0  # deg aTDC, late/partial-burn branch
    partial_span: float = 20.0  # deg
    partial_burn: float = 20.0  # deg CA10-90 in the partial branch
    eta_guard: float = 0.30  # spark-assist floor of eta in the partial branch
    # heat transfer (Woschni)
    woschni_C: float = 4.9
    woschni_C1: float = 2.28
    woschni_C2: float = 3.24e-3
    # NVO
    a_ex: float = 0.92
    a_nvo: float = 0.30
    f_max: float = 0.03
    theta_tau: float = 45.0  # deg
    soi_ref: float = 380.0  # deg aCTDC
    eps_nvo: float = 0.5
    eta_u: float = 0.15
    gate_T: float = 650.0  # K
    gate_width: float = 30.0  # K
    # wall
    T_w0: float = 430.0  # K
    R_th: float = 0.015  # K/W
    Q_ref: float = 1395.0  # W
    wall_tau: float = 150.0  # cycles
    # pumping / friction
    zeta_nvo: float = 0.35
    fmep: float = 0.95e5  # Pa
    # grid
    theta_start: float = -60.0  # deg aTDC
    theta_end: float = 60.0
    dtheta: float = 0.5
    # process noise (1 sigma)
    sigma_Ta: float = 1.5  # K
    sigma_fuel: float = 0.01  # relative
    sigma_Atau: float = 0.0  # lognormal, relative
    # measurement noise (1 sigma), order of signals.OUTPUT_NAMES
    sigma_meas: tuple[float, ...] = (0.022, 1.2, 0.5, 0.15, 0.3, 0.01)

    def __post_init__(self) -> None:
        if len(self.sigma_meas) != N_OUTPUTS:
            raise ShapeError(f"EngineParams.sigma_meas must have {N_OUTPUTS} entries")
        if not (self.theta_end > self.theta_start and self.dtheta > 0):
            raise InputRangeError("EngineParams grid: need theta_end > theta_start, dtheta > 0")

    def to_dict(self) -> dict:
        """Plain dict (JSON-serialisable)."""
        d = asdict(self)
        d["sigma_meas"] = list(self.sigma_meas)
        return d


STATE_NAMES = ("T_bd", "m_u", "y_O2", "m_c", "T_w")
STATE_UNITS = ("K", "kg", "-", "kg", "K")


class _Geometry:
    """Pre-computed grid quantities (volume powers, wall area) for one parameter set."""

    def __init__(self, p: EngineParams) -> None:
        self.a = p.stroke / 2
        self.A_p = np.pi * p.bore**2 / 4
        self.V_d = self.A_p * p.stroke
        self.V_c = self.V_d / (p.compression_ratio - 1)
        n = int(round((p.theta_end - p.theta_start) / p.dtheta)) + 1
        self.theta = p.theta_start + p.dtheta * np.arange(n)
        V = self.volume(self.theta, p)
        self.V = V
        self.dV = np.diff(V)
        self.V_gam = V**p.gamma
        self.V_gam1 = V ** (p.gamma - 1)
        self.V_pig = V ** (-p.k_c * p.p_exp)  # ignition pressure factor
        self.V_Tig = V ** (p.k_c - 1)  # 1/T factor
        self.A_wall = 2 * self.A_p + 4 * V / p.bore
        self.dt = p.dtheta / (6 * p.rpm)  # s per grid step
        self.S_p = 2 * p.stroke * p.rpm / 60

    def volume(self, theta_deg: np.ndarray | float, p: EngineParams) -> np.ndarray:
        th = np.deg2rad(theta_deg)
        a, rod = self.a, p.rod
        return self.V_c + self.A_p * (rod + a - a * np.cos(th) - np.sqrt(rod**2 - (a * np.sin(th)) ** 2))


class VirtualEngine:
    """A batch of independent NVO HCCI cylinders advanced one engine cycle per ``step``.

    Parameters
    ----------
    params : EngineParams
        Model constants; defaults are the calibration of the design notes.
    batch : int
        Number of independent cylinders B.
    process_noise, measurement_noise : bool
        Switch the two noise sources separately.
    seed : int
        Seeds both noise streams (independent sub-streams), so the same seed gives
        the same bits.
    """

    def __init__(
        self,
        params: EngineParams | None = None,
        *,
        batch: int = 1,
        process_noise: bool = True,
        measurement_noise: bool = True,
        seed: int = 0,
    ) -> None:
        if int(batch) < 1:
            raise InputRangeError(f"batch must be >= 1, got {batch}")
        self.params = params or EngineParams()
        self.batch = int(batch)
        self.process_noise = bool(process_noise)
        self.measurement_noise = bool(measurement_noise)
        self.seed = int(seed)
        self._geo = _geometry(self.params)
        ss_proc, ss_meas = np.random.SeedSequence(self.seed).spawn(2)
        self._rng_proc = np.random.default_rng(ss_proc)
        self._rng_meas = np.random.default_rng(ss_meas)
        self.state = np.tile(nominal_state(self.params), (self.batch, 1))
        self.last_info: dict = {}
        self.last_true: np.ndarray = np.full(N_OUTPUTS, np.nan)

    # ------------------------------------------------------------------ API
    def reset(self, state: np.ndarray | None = None) -> None:
        """Set the carried state (B, 5) in the units of ``STATE_UNITS``; default nominal."""
        if state is None:
            self.state = np.tile(nominal_state(self.params), (self.batch, 1))
            return
        s = np.array(state, dtype=float)
        if s.ndim == 1:
            s = np.tile(s, (self.batch, 1))
        if s.shape != (self.batch, len(STATE_NAMES)) or not np.all(np.isfinite(s)):
            raise ShapeError(f"state must be finite with shape ({self.batch}, {len(STATE_NAMES)})")
        self.state = s

    def step(self, u: np.ndarray) -> np.ndarray:
        """Advance one cycle with inputs u = [FM mg, EVC deg aETDC, SOI deg aCTDC].

        Returns the measured outputs z = [IMEP bar, CA50 deg, Pmax bar, Rmax bar/deg,
        torque N m, lambda -]. On bad input nothing changes and InputRangeError is raised.
        """
        u_arr, single = self._check_input(u)
        fuel_noise = at_noise = atau_noise = None
        if self.process_noise:
            p = self.params
            e = self._rng_proc.standard_normal((3, self.batch))
            fuel_noise = p.sigma_fuel * e[0]
            at_noise = p.sigma_Ta * e[1]
            atau_noise = p.sigma_Atau * e[2]
        z, new_state, info = cycle(self.params, self._geo, u_arr, self.state, fuel_noise, at_noise, atau_noise)
        self.last_true = z[0] if single else z  # the outputs before measurement noise (process noise included)
        if self.measurement_noise:
            z = z + np.asarray(self.params.sigma_meas) * self._rng_meas.standard_normal(z.shape)
        self.state = new_state
        self.last_info = info
        return z[0] if single else z

    def run(self, u_seq: np.ndarray) -> np.ndarray:
        """Run a whole input sequence (K, 3) or (K, B, 3); returns outputs of the same leading shape."""
        u_seq = np.asarray(u_seq, dtype=float)
        if u_seq.ndim not in (2, 3) or u_seq.shape[-1] != N_INPUTS:
            raise ShapeError(f"u_seq must have shape (K, 3) or (K, B, 3), got {u_seq.shape}")
        for name, lo, hi, col in zip(INPUT_NAMES, U_MIN, U_MAX, np.moveaxis(u_seq, -1, 0)):
            bad = ~np.isfinite(col) | (col < lo) | (col > hi)
            if bad.any():
                k = int(np.argwhere(bad)[0][0])
                raise InputRangeError(f"input {name} at cycle {k} is {col.reshape(len(col), -1)[k][0]!r}; allowed [{lo:g}, {hi:g}]")
        return np.stack([self.step(u) for u in u_seq])

    # ------------------------------------------------------------ internals
    def _check_input(self, u: np.ndarray) -> tuple[np.ndarray, bool]:
        try:
            u_arr = np.asarray(u, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InputRangeError(f"u must be numeric [FM, EVC, SOI], got {u!r}") from exc
        single = u_arr.ndim == 1
        if single:
            u_arr = np.broadcast_to(u_arr, (self.batch, u_arr.shape[0]))
        if u_arr.shape != (self.batch, N_INPUTS):
            raise ShapeError(f"u must have shape (3,) or ({self.batch}, 3), got {np.shape(u)}")
        for j, (name, unit) in enumerate(zip(INPUT_NAMES, INPUT_UNITS)):
            col = u_arr[:, j]
            bad = ~np.isfinite(col) | (col < U_MIN[j]) | (col > U_MAX[j])
            if bad.any():
                raise InputRangeError(f"input {name} = {col[bad][0]!r} {unit} is outside the actuator box [{U_MIN[j]:g}, {U_MAX[j]:g}]")
        return u_arr, single and self.batch == 1


@lru_cache(maxsize=16)
def _geometry(params: EngineParams) -> _Geometry:
    return _Geometry(params)


class _Cycle:
    """The arrays of one batched cycle, filled phase by phase (units as in :class:`EngineParams`)."""

    def __init__(self, **arrays: np.ndarray) -> None:
        self.__dict__.update(arrays)

    def __getattr__(self, name: str) -> np.ndarray:  # for the type checker: every attribute is an array
        raise AttributeError(name)

    def __setattr__(self, name: str, value: np.ndarray) -> None:
        self.__dict__[name] = value


def _nvo(p: EngineParams, g: _Geometry, c: _Cycle) -> None:
    """1) EVC and the NVO recompression: trapped residual, its fuel and O2, heat released during NVO."""
    c.th_evc = 360.0 + c.EVC
    V_evc = g.volume(c.th_evc, p)
    c.V_evo = g.volume(c.th_evc - p.cam_duration, p)
    if p.symmetric_nvo:
        c.V_ivc = g.volume(p.cam_duration - c.EVC - 360.0, p)
    else:
        c.V_ivc = np.full_like(c.FM, g.volume(p.ivc_fixed, p))
    c.V_evc = V_evc
    T_evc = c.T_w + p.a_ex * (c.T_bd - c.T_w)
    c.m_r = p.p_em * V_evc / (p.R * T_evc)
    m_fu_r = c.m_u * np.minimum(1.0, c.m_r / c.m_c_prev)
    m_O2_r = c.y_O2 * c.m_r
    f_inj = p.f_max * (1.0 - np.exp(-np.maximum(0.0, p.soi_ref - c.SOI) / p.theta_tau))
    g_T = 1.0 / (1.0 + np.exp(-(T_evc - p.gate_T) / p.gate_width))
    D = g_T * (f_inj * c.m_f + p.eta_u * m_fu_r)
    C = m_O2_r / p.o2_per_fuel
    c.m_nvo = D * C / np.maximum(D + C, 1e-12)
    c.Q_nvo = p.LHV * c.m_nvo
    c.T_r = c.T_w + p.a_nvo * (T_evc - c.T_w) + p.eps_nvo * c.Q_nvo / (c.m_r * p.c_v_r)
    c.m_f_main = c.m_f + m_fu_r - c.m_nvo
    c.m_O2_r = m_O2_r


def _mixing(p: EngineParams, c: _Cycle, at_noise: np.ndarray | None) -> None:
    """2) Adiabatic mixing of fresh charge and residual at IVC (closed form)."""
    T_a = p.T_im + p.eps_w * (c.T_w - p.T_im)
    if at_noise is not None:
        T_a = T_a + at_noise
    N = p.p_ivc * c.V_ivc / p.R
    c.m_a = np.maximum((N - c.m_r * c.T_r + c.m_f * p.h_fg / p.c_p) / T_a, 0.02 * N / T_a)
    c.m_c = c.m_a + c.m_r
    c.T_ivc = N / c.m_c
    c.lam = c.m_a / (p.afr_stoich * c.m_f)
    c.m_O2 = p.y_o2_air * c.m_a + c.m_O2_r - p.o2_per_fuel * c.m_nvo
    c.chi_O2 = 100.0 * (c.m_O2 / M_O2) / (c.m_c / M_AIR)  # mole percent
    c.phi = p.o2_per_fuel * c.m_f_main / c.m_O2


def _ignition(p: EngineParams, g: _Geometry, c: _Cycle, atau_noise: np.ndarray | None) -> None:
    """3) Compression and ignition: the Livengood-Wu integral of dI/dtheta [1/deg], CA10 and the burn duration."""
    A_tau = p.A_tau if atau_noise is None else p.A_tau * np.exp(atau_noise)
    scale = (p.p_ivc * c.V_ivc**p.k_c / ATM) ** p.p_exp * c.phi**p.phi_exp * c.chi_O2**p.chi_exp / (A_tau * p.tau_ref * 6.0 * p.rpm)
    inv_T0 = 1.0 / (c.T_ivc * c.V_ivc ** (p.k_c - 1))  # T_j = T0 / V_j^(k_c-1)
    rate = scale[:, None] * g.V_pig * np.exp(-p.T_A * inv_T0[:, None] * g.V_Tig)
    integral = np.cumsum(rate, axis=1) * p.dtheta  # Livengood-Wu integral I(theta)
    B, J = integral.shape
    rows = np.arange(B)
    idx = np.minimum(np.count_nonzero(integral < 1.0, axis=1), J - 1)
    i0 = np.maximum(idx - 1, 0)
    I0, I1 = integral[rows, i0], integral[rows, idx]
    frac = np.clip((1.0 - I0) / np.maximum(I1 - I0, 1e-300), 0.0, 1.0)
    ca10 = g.theta[i0] + frac * p.dtheta * (idx > 0)
    T10 = 1.0 / (inv_T0 * g.V_Tig[idx])
    burn = np.clip(1.0 + p.strat * p.T_A / (T10 * rate[rows, idx]), p.burn_min, p.burn_max)
    I_end = integral[:, -1]
    c.partial = (I_end < 1.0) | (ca10 > p.theta_partial)
    c.I_eff = np.minimum(I_end, 1.0)
    c.ca10 = np.where(c.partial, p.theta_partial + p.partial_span * (1.0 - c.I_eff), ca10)
    c.burn = np.where(c.partial, p.partial_burn, burn)


def _burn(p: EngineParams, g: _Geometry, c: _Cycle) -> None:
    """4) Wiebe burn from CA10 and the 10-90 duration, 5) combustion efficiency (with the misfire guard)."""
    dth_b = c.burn / WIEBE_Y10_90
    c.th0 = c.ca10 - WIEBE_Y10 * dth_b
    c.th50 = c.th0 + WIEBE_Y50 * dth_b
    eta = p.eta_max / (1.0 + np.exp((c.th50 - p.theta_eta) / p.eta_width))
    eta_partial = eta * c.I_eff**2
    c.guard = c.partial & (eta_partial < p.eta_guard)
    eta = np.where(c.partial, np.maximum(eta_partial, np.minimum(eta, p.eta_guard)), eta)
    c.eta = np.minimum(eta, np.maximum(c.m_O2, 0.0) / (p.o2_per_fuel * np.maximum(c.m_f_main, 1e-12)))
    Q_c = c.eta * c.m_f_main * p.LHV
    y = np.maximum(g.theta[None, :] - c.th0[:, None], 0.0) / dth_b[:, None]
    x_b = 1.0 - np.exp(-WIEBE_A * y**3)
    c.dQ_c = Q_c[:, None] * np.diff(x_b, axis=1, prepend=0.0)
    c.Q_late = Q_c * (1.0 - x_b[:, -1])


def _pressure(p: EngineParams, g: _Geometry, c: _Cycle) -> None:
    """6) Pressure by the exact integrating factor d(pV^g) = (g-1) V^(g-1) dQ, two passes (Woschni heat loss)."""
    c.p_start = p.p_ivc * (c.V_ivc / g.V[0]) ** p.k_c
    K0 = c.p_start * g.V_gam[0]
    gm1 = p.gamma - 1.0
    p_mot = K0[:, None] / g.V_gam
    p_ad = (K0[:, None] + gm1 * np.cumsum(g.V_gam1 * c.dQ_c, axis=1)) / g.V_gam
    w = p.woschni_C1 * g.S_p + p.woschni_C2 * (g.V_d * c.T_ivc / (p.p_ivc * c.V_ivc))[:, None] * (p_ad - p_mot)
    T_gas = p_ad * g.V / (c.m_c * p.R)[:, None]
    h = p.woschni_C * p.bore**-0.2 * np.exp(0.8 * np.log(p_ad * 1e-3) - 0.55 * np.log(T_gas) + 0.8 * np.log(w))
    c.dQ_ht = h * g.A_wall * (T_gas - c.T_w[:, None]) * g.dt
    c.pr = (K0[:, None] + gm1 * np.cumsum(g.V_gam1 * (c.dQ_c - c.dQ_ht), axis=1)) / g.V_gam


def _work(p: EngineParams, g: _Geometry, c: _Cycle) -> None:
    """7) Work of compression, the resolved window, expansion to EVO and pumping: IMEP [Pa] and brake torque [N m]."""
    W_comp = (p.p_ivc * c.V_ivc - c.p_start * g.V[0]) / (p.k_c - 1.0)
    W_grid = 0.5 * (c.pr[:, 1:] + c.pr[:, :-1]) @ g.dV
    p_end = c.pr[:, -1]
    c.p_evo = p_end * (g.V[-1] / c.V_evo) ** p.k_e
    W_exp = (p_end * g.V[-1] - c.p_evo * c.V_evo) / (p.k_e - 1.0)
    W_pump = -(p.p_em - p.p_ivc) * (c.V_evo - c.V_evc) - p.zeta_nvo * (1.0 - p.eps_nvo) * c.Q_nvo
    c.imep_pa = (W_comp + W_grid + W_exp + W_pump) / g.V_d
    c.torque = p.n_cylinders * (c.imep_pa - p.fmep) * g.V_d / (4.0 * np.pi)


def _next_state(p: EngineParams, c: _Cycle) -> np.ndarray:
    """8) The carried states for the next cycle (B, 5), in the order of STATE_NAMES."""
    T_evo = c.p_evo * c.V_evo / (c.m_c * p.R)
    T_bd_new = T_evo * (p.p_em / c.p_evo) ** ((p.k_bd - 1.0) / p.k_bd) + c.Q_late / (c.m_c * p.c_p)
    m_u_new = (1.0 - c.eta) * c.m_f_main
    y_O2_new = np.maximum(c.m_O2 - p.o2_per_fuel * c.eta * c.m_f_main, 0.0) / c.m_c
    c.Q_loss_w = c.dQ_ht.sum(axis=1) * p.rpm / 120.0  # W (one cycle every 2 revolutions)
    T_w_ss = p.T_w0 + p.R_th * (c.Q_loss_w - p.Q_ref)
    c.T_w_new = c.T_w + (T_w_ss - c.T_w) / p.wall_tau
    return np.stack([T_bd_new, m_u_new, y_O2_new, c.m_c, c.T_w_new], axis=1)


def cycle(
    p: EngineParams,
    g: _Geometry,
    u: np.ndarray,
    state: np.ndarray,
    fuel_noise: np.ndarray | None = None,
    at_noise: np.ndarray | None = None,
    atau_noise: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """One engine cycle for a batch: (u (B,3), state (B,5)) -> (z_true (B,6), state', info)."""
    T_bd, m_u, y_O2, m_c_prev, T_w = state.T
    FM = u[:, 0]
    m_f = p.kappa_fm * 1e-6 * FM
    if fuel_noise is not None:
        m_f = m_f * (1.0 + fuel_noise)
    c = _Cycle(FM=FM, EVC=u[:, 1], SOI=u[:, 2], T_bd=T_bd, m_u=m_u, y_O2=y_O2, m_c_prev=m_c_prev, T_w=T_w, m_f=m_f)
    _nvo(p, g, c)
    _mixing(p, c, at_noise)
    _ignition(p, g, c, atau_noise)
    _burn(p, g, c)
    _pressure(p, g, c)
    Pmax = c.pr.max(axis=1) * 1e-5
    Rmax = np.diff(c.pr, axis=1).max(axis=1) / p.dtheta * 1e-5
    _work(p, g, c)
    new_state = _next_state(p, c)
    z = np.stack([c.imep_pa * 1e-5, -c.th50, Pmax, Rmax, c.torque, c.lam], axis=1)
    info = {
        "T_ivc": c.T_ivc,
        "x_r": c.m_r / c.m_c,
        "eta_c": c.eta,
        "burn_10_90": c.burn,
        "ca10": c.ca10,
        "partial": c.partial,
        "guard": c.guard,
        "Q_nvo": c.Q_nvo,
        "T_w": c.T_w_new,
        "Q_loss_W": c.Q_loss_w,
    }
    return z, new_state, info


@lru_cache(maxsize=16)
def _nominal_state_cached(params: EngineParams, n_cycles: int) -> tuple[float, ...]:
    g = _geometry(params)
    s = np.array([[*INITIAL_STATE, params.T_w0]])
    u = U_NOMINAL[None, :]
    for _ in range(n_cycles):
        _, s, _ = cycle(params, g, u, s)
    return tuple(s[0])


def nominal_state(params: EngineParams | None = None, n_cycles: int = 1500) -> np.ndarray:
    """Noise-free steady state at the nominal inputs (FM 22, EVC -110, SOI 320)."""
    return np.array(_nominal_state_cached(params or EngineParams(), n_cycles))


def steady_state(u: np.ndarray, params: EngineParams | None = None, n_cycles: int = 1500) -> np.ndarray:
    """Noise-free steady-state outputs z for constant inputs u (3,) or (B, 3)."""
    params = params or EngineParams()
    eng = VirtualEngine(params, batch=np.atleast_2d(u).shape[0], process_noise=False, measurement_noise=False)
    u2 = np.atleast_2d(np.asarray(u, dtype=float))
    z = eng.step(u2)
    for _ in range(n_cycles - 1):
        z = eng.step(u2)
    return z[0] if np.ndim(u) == 1 else z


__all__ = [
    "EngineParams",
    "VirtualEngine",
    "STATE_NAMES",
    "STATE_UNITS",
    "cycle",
    "nominal_state",
    "steady_state",
]
