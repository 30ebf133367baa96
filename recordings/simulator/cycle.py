"""Single-zone thermodynamics of one engine cycle, vectorised over cycles.

Per cycle (rows) and crank angle (columns, a 0.5 deg grid), from the trapped mass to
p(theta), T(theta) and the exhaust outlet temperature:

- trapped mass from intake pressure and temperature, a volumetric-efficiency map, the
  EGR rate and the residual gas: the gas the previous exhaust stroke of the same cylinder
  left at EVC, m_res = p V / (R T) with p the gas-exchange pressure this trace shows at EVC
  and T the end state of that stroke taken isentropically to it (see ``solve_cycles``);
- polytropic compression from IVC, a double Wiebe heat release (premixed + diffusion)
  timed by SOI and an ignition delay, Woschni wall heat loss, c_v(T, Y_b) from NASA-7 species polynomials (``thermo.py``);
  the first law dp = ((gamma - 1) dQ - gamma p dV) / V is linear in p for known gamma and
  dQ, so it is solved in closed form with an integrating factor (cumulative sums along
  the crank angle) and iterated on gamma(T) and the heat loss;
- after EVO a blow-down to the exhaust pressure; the gas left in the cylinder expands
  with dT/T = (R/c_p) dp/p minus its wall heat loss (Woschni with the gas-exchange constant: the valve flow
  stirs the charge; times the engine's hidden ``gas_exchange_heat_scale``, 0.75-1.35, so that the gas exchange's
  heat transfer is not tied to the closed cycle's by Woschni's ratio alone);
- the gas-exchange strokes as smooth pressure levels near the manifold pressures.

T(theta) = p V / (m R) holds by construction, with m the gas mass (air + EGR + residual +
the fuel burned so far) and R of the mixture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import slider_crank
from . import thermo as gas
from .engine import Engine

COARSE_STEP_DEG = 0.5
LHV_J_PER_KG = 42.7e6
COMBUSTION_EFFICIENCY = 0.985
_N_ITERATIONS = 3  # gamma(T) and heat-loss fixed point: the third pass changes p by < 1e-4
PREPASS_STEP_DEG = 2.0  # the residual's pre-pass: the exhaust stroke's end state on a coarser grid
_N_PREPASS_ITERATIONS = _N_ITERATIONS  # two would leave T_end tens of K off


@dataclass
class CycleInputs:
    """Operating conditions of a batch of cycles; every field is an array of shape (B,)."""

    speed_rpm: np.ndarray
    p_int_Pa: np.ndarray
    T_int_K: np.ndarray
    egr_fraction: np.ndarray  # EGR mass fraction of the intake charge
    fuel_kg: np.ndarray  # injected fuel per cylinder and cycle
    soi_deg: np.ndarray  # start of injection, deg after firing TDC
    p_rail_Pa: np.ndarray
    p_exh_Pa: np.ndarray
    T_wall_K: np.ndarray
    misfire: np.ndarray  # bool: no combustion
    T_residual_K: np.ndarray | None = None  # first guess of the residual's temperature (None: residual_guess_K)


@dataclass
class CycleSolution:
    """Coarse-grid solution (B, n_theta) and per-cycle scalars (B,)."""

    theta_deg: np.ndarray
    p_Pa: np.ndarray
    T_K: np.ndarray
    gamma: np.ndarray
    R_J_per_kg_K: np.ndarray
    mass_air_kg: np.ndarray
    mass_egr_kg: np.ndarray
    mass_residual_kg: np.ndarray  # gas at EVC: p_evc V_evc / (R_residual T_residual)
    T_residual_K: np.ndarray  # the residual at EVC: the previous exhaust stroke's end state, isentropically to p_evc
    R_residual_J_per_kg_K: np.ndarray
    p_evc_Pa: np.ndarray  # the pressure at EVC (evc_deg - 720, in this cycle's gas exchange) the trace shows
    mass_fuel_kg: np.ndarray
    mass_trapped_kg: np.ndarray  # after combustion: air + EGR + residual + fuel
    lambda_: np.ndarray
    soc_deg: np.ndarray
    T_evo_K: np.ndarray
    R_evo_J_per_kg_K: np.ndarray
    T_exh_cyl_K: np.ndarray  # mean in-cylinder gas temperature over 250-300 deg (the paper's outlet)
    T_exh_massavg_K: np.ndarray  # mass-averaged temperature of the gas leaving, EVO..360
    mass_exhausted_kg: np.ndarray  # gas pushed out EVO..360 (the rest stays as residual)
    imep_Pa: np.ndarray
    premixed_rise_bar_per_deg: np.ndarray
    diffusion_rate: np.ndarray  # (B, n_theta) normalised diffusion burn rate, for the acoustics


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _wiebe(theta, start, duration, m):
    """Wiebe mass fraction burned 1 - exp(-6.908 ((theta - start)/duration)^(m + 1))."""
    z = np.clip((theta - start[:, None]) / duration[:, None], 0.0, None)
    return 1.0 - np.exp(-6.908 * z ** (m + 1.0))


def _cumtrapz(y, x, axis=-1):
    """Cumulative trapezoid along the last axis, starting at 0."""
    dx = np.diff(x, axis=axis)
    mid = 0.5 * (y[..., 1:] + y[..., :-1]) * dx
    out = np.zeros(y.shape)
    np.cumsum(mid, axis=-1, out=out[..., 1:])
    return out


def volumetric_efficiency(engine: Engine, speed_rpm, p_exh_over_p_int):
    """Volumetric efficiency of the charge: a smooth map over the cell-equivalent speed (same mean
    piston speed) with a back-pressure loss."""
    h = engine.hidden
    z = (speed_rpm / engine.geometry.speed_scale - h.ve_speed_peak_rpm) / 2500.0
    return h.ve_scale * (1.0 - 0.35 * z**2) * (1.0 - 0.04 * (np.clip(p_exh_over_p_int, 0.5, 3.0) - 1.0))


@dataclass
class Charge:
    """Gas trapped per cylinder and cycle at IVC, kg (arrays)."""

    charge_kg: np.ndarray  # delivered through the intake: fresh air + EGR
    air_kg: np.ndarray
    egr_kg: np.ndarray
    residual_kg: np.ndarray

    @property
    def ivc_kg(self) -> np.ndarray:
        return self.charge_kg + self.residual_kg


def trapped_charge(engine: Engine, speed_rpm, p_int_Pa, T_int_K, p_exh_Pa, egr_fraction, residual_kg=0.0) -> Charge:
    """Speed-density with the engine's hidden volumetric efficiency and EGR; ``residual_kg`` the gas the previous
    exhaust stroke left (``solve_cycles`` computes it; the meters' callers need only the air)."""
    g = engine.geometry
    ratio = p_exh_Pa / p_int_Pa
    rho_int = p_int_Pa / (gas.R_AIR_J_PER_KG_K * T_int_K)
    charge = volumetric_efficiency(engine, speed_rpm, ratio) * rho_int * g.swept_volume_m3
    egr = charge * egr_fraction
    return Charge(charge, charge - egr, egr, np.broadcast_to(np.asarray(residual_kg, dtype=float), np.shape(charge)))


def gas_exchange_pressure_Pa(engine: Engine, speed_rpm, p_int_Pa, p_exh_Pa, theta_deg):
    """Cylinder pressure of the gas-exchange strokes before the blend to IVC (which starts at BDC, -180), (B, n):
    from the mean of the manifolds at the gas-exchange TDC (-360) to the intake pressure, less its drop with the
    piston's speed, over the valve overlap (to 20 deg past EVC)."""
    g = engine.geometry
    th = np.asarray(theta_deg, dtype=float)
    n_cell = np.asarray(speed_rpm) / g.speed_scale
    dV = slider_crank.cylinder_volume_derivative_m3_per_deg(th, g.bore_m, g.stroke_m, g.conrod_m)
    dV_max = np.abs(slider_crank.cylinder_volume_derivative_m3_per_deg(
        np.arange(-360.0, -180.0 + 1e-9, COARSE_STEP_DEG), g.bore_m, g.stroke_m, g.conrod_m)).max()
    intake_drop = 0.03 * (n_cell / 2000.0) ** 2
    p_intake = p_int_Pa[:, None] * (1.0 - intake_drop[:, None] * np.clip(dV / dV_max, 0.0, None))
    overlap_deg = max(g.evc_deg - 360.0, 0.0) + 20.0
    w_overlap = _smoothstep((th + 360.0) / overlap_deg)[None, :]
    p_start = 0.5 * (p_int_Pa + p_exh_Pa)[:, None]
    return p_start + (p_intake - p_start) * w_overlap


def previous_cycle_index(cylinder, B: int) -> np.ndarray:
    """Index of the previous cycle of the same cylinder in a batch in time order (a cylinder's first: itself)."""
    own = np.arange(B)
    if cylinder is None:
        return own
    cyl = np.asarray(cylinder)
    order = np.lexsort((own, cyl))
    same = np.zeros(B, dtype=bool)
    same[1:] = cyl[order][1:] == cyl[order][:-1]
    prev = np.empty(B, dtype=int)
    prev[order] = np.where(same, np.concatenate([order[:1], order[:-1]]), order)
    return prev


def residual_at_evc(T_end_K, p_end_Pa, y_end, p_evc_Pa):
    """The gas an exhaust stroke leaves at EVC: its end state at the gas-exchange TDC (+360: T, p, burned share)
    taken isentropically to the pressure at EVC, dlnT = (R/c_p) dlnp over the few degrees of the overlap.
    Returns (T, R)."""
    R = gas.gas_constant_J_per_kg_K(y_end)
    cp = gas.cp_mixture_J_per_kg_K(T_end_K, y_end)
    return T_end_K * (p_evc_Pa / p_end_Pa) ** (R / cp), R


WOSCHNI_C1_CLOSED, WOSCHNI_C1_GAS_EXCHANGE = 2.28, 6.18  # Heywood eq. 12.19: compression to EVO; gas exchange


def woschni_h_W_per_m2_K(p_Pa, T_K, mean_piston_speed_m_s, p_motored_Pa, ref, bore_m, swept_m3, scale, c1=WOSCHNI_C1_CLOSED):
    """Woschni's heat-transfer coefficient, W/(m^2 K) (Heywood eq. 12.19), p in kPa inside.

    w = C1 S_p + 3.24e-3 V_d T_r / (p_r V_r) (p - p_mot), C1 2.28 with the valves closed and 6.18 in the gas
    exchange (the flow through the valves stirs the charge: the exhaust stroke loses heat faster than the expansion).
    """
    T_r, p_r, V_r = ref
    w = c1 * mean_piston_speed_m_s[:, None] + 3.24e-3 * swept_m3 * (T_r / (p_r * V_r))[:, None] * np.maximum(p_Pa - p_motored_Pa, 0.0)
    # p^0.8 T^-0.55 w^0.8 through one exp of logs: numpy's power is several times slower
    log_terms = 0.8 * np.log(p_Pa * 1e-3 * w) - 0.55 * np.log(np.maximum(T_K, 200.0))
    return (scale * 3.26 * bore_m**-0.2) * np.exp(log_terms)


def solve_cycles(engine: Engine, x: CycleInputs, heat_loss: bool = True, cylinder=None) -> CycleSolution:
    """Solve a batch of cycles on the coarse crank-angle grid -360..360 deg.

    The residual gas of a cycle is what the previous exhaust stroke of the same cylinder left at EVC (``cylinder``:
    the batch's cylinder per cycle, in time order; None: every cycle its own previous one, a steady state; a
    cylinder's first cycle in the batch uses its own): m_res = p_evc V_evc / (R T) with p_evc the pressure this
    cycle's trace shows at EVC and T, R from that stroke's end state (:func:`residual_at_evc`). In a vectorised
    batch this is a fixed point, solved in one step: a pre-pass on a 2 deg grid (the residual at
    ``T_residual_K``, or :func:`residual_guess_K`) gives each cycle's exhaust-stroke end state; shifted by one
    cycle per cylinder it is the residual of the full solve (within a few tenths of a percent of the full solve's
    own end state: the pre-pass's grid and its guessed residual).

    ``heat_loss=False`` removes the wall heat transfer (for closed-form checks).
    """
    g = engine.geometry
    B = x.speed_rpm.shape[0]
    evc_deg = g.evc_deg - 720.0  # the previous cycle's EVC, in this cycle's gas exchange
    V_evc = float(slider_crank.cylinder_volume_m3(evc_deg, g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio))
    p_evc = gas_exchange_pressure_Pa(engine, x.speed_rpm, x.p_int_Pa, x.p_exh_Pa, np.array([evc_deg]))[:, 0]
    prev = previous_cycle_index(cylinder, B)
    ch = trapped_charge(engine, x.speed_rpm, x.p_int_Pa, x.T_int_K, x.p_exh_Pa, x.egr_fraction)
    with np.errstate(divide="ignore"):
        lam = np.where(x.fuel_kg > 0.0, ch.air_kg / (x.fuel_kg * gas.AF_STOICH), np.inf)
    # the pre-pass's residual: a guess from the previous cycle's fuel and charge
    y_guess = gas.burned_fraction_from_lambda(np.where(x.misfire, np.inf, lam))[prev]
    T_guess = (residual_guess_K(x.T_int_K, x.fuel_kg * ~x.misfire, ch.charge_kg)[prev] if x.T_residual_K is None
               else np.asarray(x.T_residual_K, dtype=float))
    pre = _solve(engine, x, heat_loss, PREPASS_STEP_DEG, _N_PREPASS_ITERATIONS, p_evc, V_evc, T_guess,
                 y_guess, full=False)
    T_res, _ = residual_at_evc(pre["T_end"][prev], pre["p_end"][prev], pre["y_end"][prev], p_evc)
    return _solve(engine, x, heat_loss, COARSE_STEP_DEG, _N_ITERATIONS, p_evc, V_evc, T_res, pre["y_end"][prev],
                  full=True)


def residual_guess_K(T_int_K, fuel_kg, charge_kg):
    """The pre-pass's residual temperature: the intake's plus 27 % of the heat of the fuel in the charge (the share
    the exhaust stroke's end keeps on this simulator, 0.27-0.30 from idle to full load; a guess off by 250 K moves
    the residual by about 1 %)."""
    return T_int_K + 30.0 + 0.27 * COMBUSTION_EFFICIENCY * LHV_J_PER_KG * fuel_kg / (1150.0 * charge_kg)


def _solve(engine: Engine, x: CycleInputs, heat_loss: bool, step_deg: float, n_iterations: int, p_evc, V_evc: float,
           T_res, y_res, full: bool):
    """One solve on a ``step_deg`` grid with the residual at EVC given (p_evc, V_evc, T_res, burned share y_res).

    ``full=False`` (the residual's pre-pass): only the exhaust stroke's end state, a dict T_end, p_end, y_end."""
    g = engine.geometry
    h = engine.hidden
    wall_scale = h.woschni_scale if heat_loss else 0.0
    B = x.speed_rpm.shape[0]
    theta = np.linspace(-360.0, 360.0, int(round(720.0 / step_deg)) + 1)
    V = slider_crank.cylinder_volume_m3(theta, g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio)
    area = slider_crank.chamber_wall_area_m2(theta, g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio, 1.15)
    Vd = g.swept_volume_m3
    n = x.speed_rpm
    deg_per_s = 6.0 * n
    piston_speed = 2.0 * g.stroke_m * n / 60.0
    n_cell = n / g.speed_scale  # the cell engine's speed at this mean piston speed
    size = g.unit_size
    time_scale = 1.0 / g.speed_scale  # mixing and blow-down times: in proportion to the stroke at equal piston speed

    # --- trapped mass and composition: the charge and the residual the previous exhaust stroke left at EVC
    R_res = gas.gas_constant_J_per_kg_K(y_res)
    residual = p_evc * V_evc / (R_res * T_res)
    ch = trapped_charge(engine, n, x.p_int_Pa, x.T_int_K, x.p_exh_Pa, x.egr_fraction, residual)
    m_charge, m_air, m_egr, m_res, m_ivc = ch.charge_kg, ch.air_kg, ch.egr_kg, ch.residual_kg, ch.ivc_kg
    fuel = x.fuel_kg
    with np.errstate(divide="ignore"):
        lam = np.where(fuel > 0.0, m_air / (fuel * gas.AF_STOICH), np.inf)
    y_exh = gas.burned_fraction_from_lambda(lam)
    y_0 = (m_egr * y_exh + m_res * y_res) / m_ivc
    burns = (~x.misfire) & (fuel > 0.0)

    # temperature at IVC: adiabatic mixing of charge and residual, plus wall heating
    T_ivc = (m_charge * x.T_int_K + m_res * T_res) / m_ivc + 12.0
    i_ivc = int(round((g.ivc_deg + 360.0) / step_deg))
    i_evo = int(round((g.evo_deg + 360.0) / step_deg))
    i_bdc = int(round((180.0 + 360.0) / step_deg))
    i_tdc = int(round(360.0 / step_deg))
    ivc_deg, evo_deg = theta[i_ivc], theta[i_evo]  # the valve events on the grid
    R0 = gas.gas_constant_J_per_kg_K(y_0)
    p_ivc = m_ivc * R0 * T_ivc / V[i_ivc]

    # --- closed part IVC..BDC(+180)
    th = theta[i_ivc : i_bdc + 1]
    Vc = V[i_ivc : i_bdc + 1]
    Ac = area[i_ivc : i_bdc + 1]
    lnV = np.log(Vc)
    # ignition delay from the motored state at TDC (Wolfer-type), deg
    gamma_c = 1.36
    p_tdc_mot = p_ivc * (Vc[0] / V[i_tdc]) ** gamma_c
    T_tdc_mot = T_ivc * (Vc[0] / V[i_tdc]) ** (gamma_c - 1.0)
    id_ms = (h.ignition_delay_ms * (p_tdc_mot / 60e5) ** -1.02 * np.exp(3800.0 * (1.0 / T_tdc_mot - 1.0 / 900.0))
             * (1.0 + 1.2 * x.egr_fraction) * (100e6 / np.maximum(x.p_rail_Pa, 20e6)) ** 0.15)
    soc = x.soi_deg + id_ms * 1e-3 * deg_per_s
    phi = np.clip(1.0 / np.where(np.isfinite(lam), lam, 1e6), 0.05, 1.2)
    beta = np.clip(1.0 - 0.926 * phi**0.37 / np.maximum(id_ms, 0.05) ** 0.26, 0.04, 0.6)
    dur_p = np.clip(0.55e-3 * deg_per_s, 3.0, 25.0)
    load = np.clip(fuel / (45e-6 * size), 0.0, 1.5)
    dur_d = np.clip((2.2e-3 + 2.6e-3 * load) * time_scale * (1.0 + 0.8 * x.egr_fraction)
                    * (100e6 / np.maximum(x.p_rail_Pa, 20e6)) ** 0.3 * deg_per_s, 15.0, 110.0)
    xb_p = _wiebe(th, soc, dur_p, 2.0)
    xb_d = _wiebe(th, soc + 1.0, dur_d, 0.9)
    xb = np.where(burns[:, None], beta[:, None] * xb_p + (1.0 - beta[:, None]) * xb_d, 0.0)
    Q = (COMBUSTION_EFFICIENCY * LHV_J_PER_KG * fuel)[:, None] * xb
    y_b = y_0[:, None] + (y_exh - y_0)[:, None] * xb
    R = gas.gas_constant_J_per_kg_K(y_b)
    mass = m_ivc[:, None] + fuel[:, None] * xb

    ref = (T_ivc, p_ivc, Vc[0])
    p_mot = p_ivc[:, None] * (Vc[0] / Vc) ** gamma_c
    T = T_ivc[:, None] * (Vc[0] / Vc) ** (gamma_c - 1.0)
    p = p_mot
    dt_per_deg = 1.0 / deg_per_s
    for _ in range(n_iterations):
        cv = gas.cv_mixture_J_per_kg_K(T, y_b)
        gam = 1.0 + R / cv
        hw = woschni_h_W_per_m2_K(p, T, piston_speed, p_mot, ref, g.bore_m, Vd, wall_scale)
        q_wall = hw * Ac * (T - x.T_wall_K[:, None]) * dt_per_deg[:, None]  # J/deg
        Qw = _cumtrapz(q_wall, th)
        A = _cumtrapz(gam, lnV)  # integral of gamma dlnV
        src = (gam - 1.0) * np.exp(A) / Vc  # d/dtheta of p e^A = (gamma - 1) e^A / V dQ_net/dtheta
        dQnet = np.gradient(Q - Qw, th, axis=-1)
        p = np.exp(-A) * (p_ivc[:, None] + _cumtrapz(src * dQnet, th))
        T = p * Vc / (mass * R)

    # blow-down after EVO towards the exhaust-port pressure
    p_evo = p[:, i_evo - i_ivc]
    T_evo = T[:, i_evo - i_ivc]
    p_port = x.p_exh_Pa * (1.0 + 0.06 * (n_cell / 2000.0) ** 2)
    rad = np.deg2rad(theta)
    pulsation = 1.0 + 0.04 * np.sin(2.0 * rad + 0.7)
    t_bd = 1.3e-3 * time_scale * np.clip(p_evo / p_port, 1.0, None) ** 0.3
    dtheta_bd = t_bd * deg_per_s
    post = theta >= evo_deg
    V_post = V[post]
    p_closed = np.empty((B, post.sum()))
    k_closed = (i_bdc - i_evo) + 1
    p_closed[:, :k_closed] = p[:, i_evo - i_ivc :]
    # past BDC the rising piston would compress what is left
    p_closed[:, k_closed:] = p[:, -1:] * (V[i_bdc] / V_post[k_closed:]) ** 1.3
    decay = np.exp(-(((theta[post] - evo_deg)[None, :]) / dtheta_bd[:, None]) ** 2)
    p_exh_line = p_port[:, None] * pulsation[post][None, :]
    P_post = p_exh_line + (p_closed - p_exh_line) * decay

    # gas left in the cylinder after EVO: dlnT = (R/c_p) dlnp - hA R (T - Tw) dt / (p V c_p)
    y_end = np.where(burns, y_exh, y_0)
    y_post = np.broadcast_to(y_end[:, None], (B, post.sum()))
    R_post = gas.gas_constant_J_per_kg_K(y_post)
    lnp = np.log(P_post)
    th_post = theta[post]
    T_post = T_evo[:, None] * np.exp((R_post / gas.cp_mixture_J_per_kg_K(T_evo[:, None], y_post)) * (lnp - lnp[:, :1]))
    A_post = area[post]
    for _ in range(2):
        cp = gas.cp_mixture_J_per_kg_K(T_post, y_post)
        hw = woschni_h_W_per_m2_K(P_post, T_post, piston_speed, P_post, ref, g.bore_m, Vd,
                                  wall_scale * h.gas_exchange_heat_scale, WOSCHNI_C1_GAS_EXCHANGE)
        loss = hw * A_post * R_post * (T_post - x.T_wall_K[:, None]) * dt_per_deg[:, None] / (P_post * V_post * cp)
        dlnT = (R_post / cp) * np.gradient(lnp, th_post, axis=-1) - loss
        T_post = T_evo[:, None] * np.exp(_cumtrapz(dlnT, th_post))
    if not full:  # the residual's pre-pass: the exhaust stroke's end state at the gas-exchange TDC
        return {"T_end": T_post[:, -1], "p_end": P_post[:, -1], "y_end": y_end}

    # rate of pressure rise from the premixed burn, bar/deg (the acoustic excitation)
    dq_p = np.gradient((COMBUSTION_EFFICIENCY * LHV_J_PER_KG * fuel * beta)[:, None] * xb_p, th, axis=-1)
    premixed_rise = np.max((gam - 1.0) / Vc * dq_p, axis=-1) * 1e-5 * burns
    diffusion_rate = np.gradient(xb_d, th, axis=-1) * burns[:, None]
    diffusion_rate = diffusion_rate / np.maximum(diffusion_rate.max(axis=-1, keepdims=True), 1e-12)

    # --- full-cycle arrays
    nt = theta.size
    P = np.empty((B, nt))
    TT = np.full((B, nt), np.nan)
    G = np.empty((B, nt))
    RR = np.empty((B, nt))
    DIFF = np.zeros((B, nt))
    P[:, i_ivc : i_bdc + 1] = p
    TT[:, i_ivc : i_bdc + 1] = T
    G[:, i_ivc : i_bdc + 1] = gam
    RR[:, i_ivc : i_bdc + 1] = R
    DIFF[:, i_ivc : i_bdc + 1] = diffusion_rate
    P[:, post] = P_post
    TT[:, post] = T_post
    G[:, post] = 1.0 + R_post / gas.cv_mixture_J_per_kg_K(T_post, y_post)
    RR[:, post] = R_post
    m_post = P_post * V_post / (R_post * T_post)
    win = (th_post >= 250.0) & (th_post <= 300.0)
    T_exh_cyl = T_post[:, win].mean(axis=-1)
    dm_out = np.clip(-np.diff(m_post, axis=-1), 0.0, None)
    T_mid = 0.5 * (T_post[:, 1:] + T_post[:, :-1])
    # the temperature of the gas that leaves, weighted by its outflow; the mass, net: the port's pulsation pushes
    # some gas back in and out again, and counting only the outflow counted it twice (15 % too much on motored cycles)
    T_massavg = (dm_out * T_mid).sum(axis=-1) / np.maximum(dm_out.sum(axis=-1), 1e-12)
    m_out = np.clip(m_post[:, 0] - m_post[:, -1], 0.0, None)

    # gas exchange: intake stroke after the overlap, then up to IVC
    pre = theta < ivc_deg
    th_pre = theta[pre]
    p_gx = gas_exchange_pressure_Pa(engine, n, x.p_int_Pa, x.p_exh_Pa, th_pre)  # at EVC: p_evc
    w_ivc = _smoothstep((th_pre + 180.0) / (ivc_deg + 180.0))[None, :]
    p_gx = p_gx + (p_ivc[:, None] - p_gx) * w_ivc
    P[:, pre] = p_gx
    G[:, pre] = gas.gamma_mixture(x.T_int_K[:, None], y_0[:, None]) * np.ones((1, pre.sum()))
    RR[:, pre] = R0[:, None]

    # IMEP over the whole 720 deg cycle: closed integral of p dV
    dV_half = 0.5 * np.diff(V)
    weights = np.zeros_like(V)
    weights[:-1] += dV_half
    weights[1:] += dV_half  # trapezoid weights of the closed integral
    imep = (P * weights).sum(axis=1) / Vd  # a sum, not a BLAS product: identical for any thread count

    return CycleSolution(
        theta_deg=theta, p_Pa=P, T_K=TT, gamma=G, R_J_per_kg_K=RR,
        mass_air_kg=m_air, mass_egr_kg=m_egr, mass_residual_kg=m_res, T_residual_K=np.asarray(T_res, dtype=float),
        R_residual_J_per_kg_K=R_res, p_evc_Pa=p_evc, mass_fuel_kg=fuel,
        mass_trapped_kg=mass[:, i_evo - i_ivc], lambda_=lam, soc_deg=np.where(burns, soc, np.nan),
        T_evo_K=T_evo, R_evo_J_per_kg_K=R[:, i_evo - i_ivc], T_exh_cyl_K=T_exh_cyl, T_exh_massavg_K=T_massavg, mass_exhausted_kg=m_out,
        imep_Pa=imep, premixed_rise_bar_per_deg=premixed_rise, diffusion_rate=DIFF,
    )
