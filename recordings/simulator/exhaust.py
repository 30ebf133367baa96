"""Exhaust thermal truth: ports, runners, collector, turbine housing and thermocouples, streamed on the 100 Hz grid.

The simulator's own physics, not the estimator's model (the first paper's eq. 9-13 in
``resotherm.stages.physics``): what the judge must not share with the judged.

Gas. Each cylinder's exhaust event carries its blow-down gas at the mass-averaged temperature of the
gas leaving the cylinder (EVO to the gas-exchange TDC, ``cycle.T_exh_massavg_K``) and its exhausted
mass (``cycle.mass_exhausted_kg``), held per cylinder until its next event. The gas flows, quasi-steadily
(its transit takes milliseconds), through

- the water-cooled port in the head (wall at the coolant plus ``port_wall_above_coolant_K``),
- its runner: ``RUNNER_NODES`` steel wall nodes along the flow,
- the collector, where the runners' enthalpy flows mix: ``COLLECTOR_NODES`` wall nodes,
- the turbine inlet flange, whose wall is the turbine housing (``structure``), to the thermocouple, and on
  into the volute (which heats the housing further, after the thermocouple).

Every segment is a pipe of diameter D and length L at a wall temperature T_w; the gas leaves it at
T_w + (T_in - T_w) exp(-h pi D L / (m_dot_p c_p)) and gives the wall m_dot c_p (T_in - T_out). The flow
pulses: a runner carries its cylinder's gas only during the exhaust event (duty delta = (EVC - EVO) / 720),
at m_dot_p = m_dot / delta; the collector carries the overlapping pulses of all cylinders. The heat
transfer coefficient is Dittus-Boelter's (gas cooled, Nu = 0.023 Re^0.8 Pr^0.3, at least the laminar
3.66) of the pulse flow with the gas's own viscosity and conductivity (Sutherland, ``thermo.py``), times
a pulsation enhancement 1 + g S sqrt(10 / Wo) that grows with the pulse strength S (1 - delta in a runner,
exp(-C delta) in the collector) and falls with the Womersley number Wo = D/2 sqrt(2 pi f rho / mu) of
the firing frequency f (Caton and Heywood 1981, Zapf 1969: pulsating exhaust flows transfer 1.5-3 x the
steady heat). Nothing here is a bilinear map of speed and load.

Walls. Each wall node is the steel of its pipe length (7850 kg/m^3, 500 J/(kg K)): heated by the gas,
conducting along the pipe to its neighbours (30 W/(m K); the first runner node to the head flange at the
port's wall, the last collector node to the housing), losing to the cell by natural convection and
radiation (emissivity ``wall_emissivity``, T^4). The turbine housing and flange (``structure_kg`` of cast
steel, scaled with the engine) is heated by the gas of the flange and the collector's conduction, and
loses to the cell and, through the bearing housing, to the coolant: it warms over many minutes.

Thermocouples. A mineral-insulated sheath of diameter d in cross flow: Churchill-Bernstein's
Nu(Re_d, Pr) gives h, so its time constant f rho c d / (4 h) falls with the flow and depends on the gas
temperature; its tip reads the gas less its conduction loss along the sheath (a fin of immersion L:
(T_g - T_boss) / cosh(m L), m = sqrt(4 h / (k_s d))) and radiates to the pipe wall it sits in:
f rho c d / 4 dT/dt = h (T_seen - T) - eps sigma (T^4 - T_wall^4). The turbine-inlet one sits at the collector's
end, just before the flange (its wall: the last collector node); it is the engine's ``probe``
(``engine.ProbeInstallation``): 1.5-6 mm, 5-40 mm deep, its junction setting f (exposed 0.3-0.6, insulated
1.3-2), its boss a steel fin standing ``boss_length_mm`` out into the cell (:func:`boss_K`), its wire aged by
+-0.5 % of degC, and the probe sheet the cell writes of it (nominal values, some keys or the whole sheet
missing). The runner ones sit in the middle of their runners, their sheaths' roots at the runner wall.

States (carried from one segment to the next): C x RUNNER_NODES runner walls, COLLECTOR_NODES collector
walls, the housing, the turbine-inlet thermocouple and one runner thermocouple per cylinder; they move on
steps of ``WALL_STEP`` grid steps (1 s, explicit; the walls' time constants are tens of seconds); the
thermocouples follow each grid step's gas, exactly for coefficients held over a wall step (the radiation
linearised at the mean of a first pass over it). Cold start (the WLTP): every wall, the housing and the thermocouples at the cell's
ambient, the port at the (cold) coolant. Warm start: the equilibrium of the first operating point.

Truth columns: ``t_exp_true_K`` the mass-weighted blow-down temperature of the cylinders' held events (what
drives this exhaust), ``t_st_true_K`` the runners' mixed outlet gas at the collector inlet,
``t_wall2_true_K`` the manifold's (runners' and collector's) mean wall temperature weighted by steel mass,
``t_housing_true_K`` the turbine housing, ``t_turbine_true_K`` the gas at the thermocouple,
``t_turbine_thermocouple_K`` the thermocouple's tip before noise and drift, ``mdot_exh_true_kg_s`` the
exhaust mass flow.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import root

from . import thermo
from .engine import Engine
from .programme import DT_S

RUNNER_NODES = 3
COLLECTOR_NODES = 3
WALL_STEP = 100  # grid steps per wall step (1 s)
STEEL_RHO_KG_M3, STEEL_C_J_PER_KG_K, STEEL_K_W_PER_M_K = 7850.0, 500.0, 30.0
SHEATH_RHO_C_J_PER_M3_K = 4.0e6  # Inconel sheath and MgO filling
P_EXHAUST_REF_PA = 1.5e5  # the gas density of the Womersley number (the pressure matters little there)
# Pipe sizes of the cell's engine (375 cc per cylinder, 1.5 l): diameters scale with the square root of the
# flow area they need (unit / total displacement), lengths with the cube root
PORT_D_M, RUNNER_D_M, RUNNER_L_M, COLLECTOR_D_M, COLLECTOR_L_M, FLANGE_L_M = 0.030, 0.036, 0.22, 0.048, 0.30, 0.08
HOUSING_AREA_M2_PER_KG = 0.012  # a compact casting's outer surface
VOLUTE_L_M = 0.35  # the volute's wetted length at the collector's diameter, after the thermocouple: heats the housing
BEARING_W_PER_K = 1.0  # the housing's conduction to the water-cooled bearing housing


@dataclass(frozen=True)
class Layout:
    """The exhaust's pipes and masses for one engine (SI units)."""

    cylinders: int
    duty: float  # share of the cycle a cylinder's exhaust valve is open
    D_port: float
    L_port: float
    D_r: float
    L_r_node: float
    t_r: float
    D_m: float
    L_m_node: float
    t_m: float
    L_flange: float
    C_r: float  # J/K per runner node
    C_m: float
    C_s: float
    A_out_r: float  # m^2 per node
    A_out_m: float
    A_out_s: float
    G_r: float  # W/K between neighbouring runner nodes
    G_m: float
    G_rm: float  # last runner node to the first collector node
    G_ms: float  # last collector node to the housing
    G_bearing: float


def layout(engine: Engine) -> Layout:
    g, h = engine.geometry, engine.hidden
    unit, size = g.unit_size, g.size
    D_r, L_r = RUNNER_D_M * unit**0.5, RUNNER_L_M * unit ** (1 / 3)
    D_m, L_m = COLLECTOR_D_M * size**0.5, COLLECTOR_L_M * size ** (1 / 3)
    t_r, t_m = h.runner_wall_mm * 1e-3 * unit ** (1 / 3), h.collector_wall_mm * 1e-3 * size ** (1 / 3)
    lr, lm = L_r / RUNNER_NODES, L_m / COLLECTOR_NODES
    steel = STEEL_RHO_KG_M3 * STEEL_C_J_PER_KG_K
    mass_s = h.structure_kg * size**0.7
    cond = lambda D, t, dx: STEEL_K_W_PER_M_K * np.pi * D * t / dx  # noqa: E731
    return Layout(
        cylinders=g.cylinders, duty=float(np.clip((g.evc_deg - g.evo_deg) / 720.0, 0.15, 0.5)),
        D_port=PORT_D_M * unit**0.5, L_port=h.port_length_m * unit ** (1 / 3), D_r=D_r, L_r_node=lr, t_r=t_r,
        D_m=D_m, L_m_node=lm, t_m=t_m, L_flange=FLANGE_L_M * size ** (1 / 3),
        C_r=steel * np.pi * D_r * t_r * lr, C_m=steel * np.pi * D_m * t_m * lm, C_s=mass_s * STEEL_C_J_PER_KG_K,
        A_out_r=np.pi * (D_r + 2 * t_r) * lr, A_out_m=np.pi * (D_m + 2 * t_m) * lm, A_out_s=HOUSING_AREA_M2_PER_KG * mass_s,
        G_r=cond(D_r, t_r, lr), G_m=cond(D_m, t_m, lm), G_rm=cond(D_r, t_r, lr), G_ms=cond(D_m, t_m, lm),
        G_bearing=BEARING_W_PER_K * size ** (1 / 3),
    )


@dataclass
class ExhaustState:
    """What the exhaust carries from one segment to the next.

    ``warm_start``: the engine ran before the recording began, so the walls and sensors start at the
    equilibrium of the first operating point; otherwise (a cold start) at the cell's ambient.
    """

    cylinders: int
    warm_start: bool = True
    T_runner_wall_K: np.ndarray | None = None  # (cylinders, RUNNER_NODES)
    T_collector_wall_K: np.ndarray | None = None  # (COLLECTOR_NODES,)
    T_housing_K: float | None = None
    T_tc_K: float | None = None
    T_runner_tc_K: np.ndarray | None = None
    hold_T_K: np.ndarray = field(default=None)  # latest blow-down temperature per cylinder
    hold_mass_kg: np.ndarray = field(default=None)  # latest exhausted mass per cylinder
    hold_imep_Pa: np.ndarray = field(default=None)
    hold_lambda: np.ndarray = field(default=None)

    def __post_init__(self):
        c = self.cylinders
        self.hold_T_K = np.full(c, np.nan) if self.hold_T_K is None else self.hold_T_K
        self.hold_mass_kg = np.full(c, np.nan) if self.hold_mass_kg is None else self.hold_mass_kg
        self.hold_imep_Pa = np.full(c, np.nan) if self.hold_imep_Pa is None else self.hold_imep_Pa
        self.hold_lambda = np.full(c, np.nan) if self.hold_lambda is None else self.hold_lambda

    @property
    def started(self) -> bool:
        return self.T_housing_K is not None


def _hold(event_t, event_cyl, event_val, grid_t, cylinders, initial):
    """Zero-order hold per cylinder of event values onto the grid: (len(grid), cylinders)."""
    out = np.empty((grid_t.size, cylinders))
    for c in range(cylinders):
        sel = event_cyl == c + 1
        t_c, v_c = event_t[sel], event_val[sel]
        idx = np.searchsorted(t_c, grid_t, side="right") - 1
        out[:, c] = np.where(idx >= 0, v_c[np.clip(idx, 0, None)] if v_c.size else initial[c], initial[c])
    return out


# ---------------------------------------------------------------- heat transfer
def pipe_h_W_per_m2_K(mdot_pulse_kg_s, T_K, D_m, y_b, f_pulse_Hz, strength, gain, scale):
    """Dittus-Boelter (gas cooled) of the pulse flow times the pulsation enhancement, W/(m^2 K); and c_p."""
    mu, k = thermo.viscosity_Pa_s(T_K), thermo.conductivity_W_per_m_K(T_K)
    cp = thermo.cp_mixture_J_per_kg_K(T_K, y_b)
    Re = 4.0 * mdot_pulse_kg_s / (np.pi * D_m * mu)
    Nu = np.maximum(0.023 * Re**0.8 * (cp * mu / k) ** 0.3, 3.66)
    rho = P_EXHAUST_REF_PA / (thermo.gas_constant_J_per_kg_K(y_b) * T_K)
    wo = 0.5 * D_m * np.sqrt(2.0 * np.pi * np.maximum(f_pulse_Hz, 1.0) * rho / mu)
    enhancement = 1.0 + gain * strength * np.sqrt(10.0 / np.maximum(wo, 1.0))
    return scale * Nu * enhancement * k / D_m, cp


def _segment(T_in, T_w, mdot, mdot_pulse, D, L, y_b, f, strength, h):
    """Outlet gas temperature of one pipe segment and the heat it gives its wall (W)."""
    hc, cp = pipe_h_W_per_m2_K(mdot_pulse, T_in, D, y_b, f, strength, h.pulsation_gain, h.nusselt_scale)
    ntu = hc * np.pi * D * L / (np.maximum(mdot_pulse, 1e-7) * cp)
    T_out = T_w + (T_in - T_w) * np.exp(-ntu)
    return T_out, mdot * cp * (T_in - T_out)


def thermocouple_h_W_per_m2_K(mdot_kg_s, pipe_D_m, T_K, d_m):
    """Churchill-Bernstein's cross-flow Nusselt of a cylinder of diameter d in the pipe's mean flow, W/(m^2 K)."""
    mu, k = thermo.viscosity_Pa_s(T_K), thermo.conductivity_W_per_m_K(T_K)
    Pr = 0.7
    Re = np.maximum(mdot_kg_s, 0.0) / (0.25 * np.pi * pipe_D_m**2) * d_m / mu
    Nu = 0.3 + 0.62 * np.sqrt(Re) * Pr ** (1 / 3) / (1.0 + (0.4 / Pr) ** (2 / 3)) ** 0.25 * (1.0 + (Re / 282000.0) ** 0.625) ** 0.8
    return Nu * k / d_m


def thermocouple_tau_s(mdot_kg_s, pipe_D_m, T_K, d_m):
    """The sheath's convective time constant rho c d / (4 h), s (without the radiation's share)."""
    return SHEATH_RHO_C_J_PER_M3_K * d_m / 4.0 / thermocouple_h_W_per_m2_K(mdot_kg_s, pipe_D_m, T_K, d_m)


def _thermocouple_steps(T0, T_gas, T_wall, hc, d_m, emissivity, immersion_m, k_sheath, T_boss=None, capacity_factor=1.0):
    """The tip over the grid steps of one wall step (leading axis): exact for held coefficients, the radiation
    linearised first at the start value, then at the mean of that first pass. The sheath conducts to its boss
    (``T_boss``, the wall when None) and radiates to the pipe wall; ``capacity_factor`` scales the tip's heat
    capacity (the junction: exposed wires are lighter than a solid sheath, an insulated junction heavier)."""
    m_fin = np.sqrt(4.0 * hc / (k_sheath * d_m))
    base = T_wall if T_boss is None else T_boss
    seen = T_gas - (T_gas - base) / np.cosh(np.minimum(m_fin * immersion_m, 50.0))
    cap = SHEATH_RHO_C_J_PER_M3_K * d_m / 4.0 * capacity_factor
    T_lin = np.asarray(T0, dtype=float)
    for _ in range(2):
        h_rad = emissivity * thermo.STEFAN_BOLTZMANN_W_PER_M2_K4 * (T_lin**2 + T_wall**2) * (T_lin + T_wall)
        a = np.exp(-DT_S * (hc + h_rad) / cap)  # x[k] = a x[k-1] + (1 - a) target: P = prod a >= 0.3 over a wall step
        target = (hc * seen + h_rad * T_wall) / (hc + h_rad)
        P = np.cumprod(a, axis=0)
        out = P * (T0 + np.cumsum((1.0 - a) * target / P, axis=0))
        T_lin = out.mean(axis=0)
    return out


BOSS_D_M = 0.020  # the mounting boss's outer diameter (a welded hex fitting)


def boss_K(T_wall_K, T_amb_K, boss_length_m: float, outer_h: float, wall_emissivity: float):
    """The sheath's root: the far end of a boss that stands ``boss_length_m`` out of the pipe wall, a steel fin
    from the wall into the cell (natural convection and radiation), K."""
    if boss_length_m <= 0.0:
        return T_wall_K
    h_out = outer_h + 4.0 * wall_emissivity * thermo.STEFAN_BOLTZMANN_W_PER_M2_K4 * (0.5 * (T_wall_K + T_amb_K)) ** 3
    m = np.sqrt(4.0 * h_out / (STEEL_K_W_PER_M_K * BOSS_D_M))
    return T_amb_K + (T_wall_K - T_amb_K) / np.cosh(m * boss_length_m)


def _outer_loss_W(T_K, T_amb_K, area_m2, h_out, emissivity):
    return area_m2 * (h_out * (T_K - T_amb_K) + emissivity * thermo.STEFAN_BOLTZMANN_W_PER_M2_K4 * (T_K**4 - T_amb_K**4))


# ---------------------------------------------------------------- the chain over grid steps, walls held
def _chain(lay: Layout, h, mdot_c, T_c, y_b, n_rpm, T_cool, Tr, Tm, Ts):
    """Gas through ports, runners, collector and flange on grid steps (leading axis) with the walls held.

    ``mdot_c``, ``T_c``: (L, C); ``y_b``, ``n_rpm``, ``T_cool``: (L,). Returns the gas temperatures and the
    heats to the walls (W): runners (L, C, RUNNER_NODES), collector (L, COLLECTOR_NODES), housing (L,)."""
    C = lay.cylinders
    yb = y_b[:, None]
    f_r = n_rpm[:, None] / 120.0
    pulse_r = mdot_c / lay.duty
    s_r = 1.0 - lay.duty
    T, _ = _segment(T_c, (T_cool + h.port_wall_above_coolant_K)[:, None], mdot_c, pulse_r, lay.D_port, lay.L_port, yb, f_r, s_r, h)
    Q_r = np.empty(mdot_c.shape + (RUNNER_NODES,))
    T_mid = T
    for j in range(RUNNER_NODES):
        T, Q_r[..., j] = _segment(T, Tr[None, :, j], mdot_c, pulse_r, lay.D_r, lay.L_r_node, yb, f_r, s_r, h)
        if j == RUNNER_NODES // 2 - 1 or RUNNER_NODES == 1:
            T_mid = T
    mdot = mdot_c.sum(axis=1)
    cp_r = thermo.cp_mixture_J_per_kg_K(T, yb)
    T_st = (mdot_c * cp_r * T).sum(axis=1) / np.maximum((mdot_c * cp_r).sum(axis=1), 1e-12)
    T_st = np.where(mdot > 0, T_st, T.mean(axis=1))
    duty_m = min(1.0, C * lay.duty)
    pulse_m, s_m, f_m = mdot / duty_m, float(np.exp(-C * lay.duty)), C * n_rpm / 120.0
    Q_m = np.empty((mdot.size, COLLECTOR_NODES))
    T = T_st
    for j in range(COLLECTOR_NODES):
        T, Q_m[:, j] = _segment(T, Tm[j], mdot, pulse_m, lay.D_m, lay.L_m_node, y_b, f_m, s_m, h)
    T_ti, Q_s = _segment(T, Ts, mdot, pulse_m, lay.D_m, lay.L_flange, y_b, f_m, s_m, h)
    _, Q_v = _segment(T_ti, Ts, mdot, pulse_m, lay.D_m, VOLUTE_L_M * lay.L_flange / FLANGE_L_M, y_b, f_m, s_m, h)
    Q_s = Q_s + Q_v
    return {"T_st": T_st, "T_ti": T_ti, "T_runner_mid": T_mid, "mdot": mdot, "Q_r": Q_r, "Q_m": Q_m, "Q_s": Q_s}


def _wall_rates(lay: Layout, h, Tr, Tm, Ts, Q_r, Q_m, Q_s, T_amb, T_port_wall, T_cool):
    """dT/dt of the runner walls (C, N), collector walls (N,) and housing, K/s, for mean heats Q."""
    eps, h_o = h.wall_emissivity, h.outer_h_W_per_m2_K
    cond_r = np.zeros_like(Tr)
    cond_r[:, 1:] += lay.G_r * (Tr[:, :-1] - Tr[:, 1:])
    cond_r[:, :-1] += lay.G_r * (Tr[:, 1:] - Tr[:, :-1])
    cond_r[:, 0] += 2.0 * lay.G_r * (T_port_wall - Tr[:, 0])  # half a node to the head flange
    to_m = lay.G_rm * (Tr[:, -1] - Tm[0])
    cond_r[:, -1] -= to_m
    cond_m = np.zeros_like(Tm)
    cond_m[1:] += lay.G_m * (Tm[:-1] - Tm[1:])
    cond_m[:-1] += lay.G_m * (Tm[1:] - Tm[:-1])
    cond_m[0] += to_m.sum()
    to_s = lay.G_ms * (Tm[-1] - Ts)
    cond_m[-1] -= to_s
    dTr = (Q_r - _outer_loss_W(Tr, T_amb, lay.A_out_r, h_o, eps) + cond_r) / lay.C_r
    dTm = (Q_m - _outer_loss_W(Tm, T_amb, lay.A_out_m, h_o, eps) + cond_m) / lay.C_m
    dTs = (Q_s - _outer_loss_W(Ts, T_amb, lay.A_out_s, h_o, eps) + to_s - lay.G_bearing * (Ts - T_cool)) / lay.C_s
    return dTr, dTm, dTs


def _tc_params(engine: Engine):
    """The runner thermocouples' constants (the turbine inlet's probe: ``engine.hidden.probe``)."""
    h = engine.hidden
    return h.runner_tc_diameter_mm * 1e-3, h.tc_emissivity, h.tc_immersion_mm * 1e-3, h.tc_sheath_W_per_m_K


def _turbine_probe(engine: Engine, lay: Layout, g: dict, T_wall, T_amb_K, T0):
    """The turbine-inlet probe's tip over the grid steps of ``g`` (the wall ``T_wall`` held), K."""
    h, p = engine.hidden, engine.hidden.probe
    d = p.diameter_mm * 1e-3
    T_w = np.broadcast_to(T_wall, g["T_ti"].shape)
    T_boss = boss_K(T_w, np.broadcast_to(T_amb_K, g["T_ti"].shape), p.boss_length_mm * 1e-3, h.outer_h_W_per_m2_K,
                    h.wall_emissivity)
    return _thermocouple_steps(T0, g["T_ti"], T_w, thermocouple_h_W_per_m2_K(g["mdot"], lay.D_m, g["T_ti"], d), d,
                               p.emissivity, p.immersion_mm * 1e-3, p.sheath_W_per_m_K, T_boss, p.capacity_factor)


def _start(engine: Engine, lay: Layout, state: ExhaustState, mdot_c, T_c, y_b, n, T_cool, T_amb):
    """Walls, housing and thermocouples before the first step: ambient (cold) or the first point's equilibrium (warm)."""
    h, C = engine.hidden, lay.cylinders
    Ta = float(T_amb[0])
    Tr, Tm, Ts = np.full((C, RUNNER_NODES), Ta), np.full(COLLECTOR_NODES, Ta), Ta
    if state.warm_start:
        args = (mdot_c[:1], T_c[:1], y_b[:1], n[:1], T_cool[:1])
        Tpw = float(T_cool[0]) + h.port_wall_above_coolant_K
        shape = (C, RUNNER_NODES)

        def rates(x):
            Tr, Tm, Ts = x[: C * RUNNER_NODES].reshape(shape), x[C * RUNNER_NODES : -1], x[-1]
            g = _chain(lay, h, *args, Tr, Tm, Ts)
            dTr, dTm, dTs = _wall_rates(lay, h, Tr, Tm, Ts, g["Q_r"][0], g["Q_m"][0], g["Q_s"][0], Ta, Tpw, float(T_cool[0]))
            return np.concatenate([dTr.ravel() * lay.C_r, dTm * lay.C_m, [dTs * lay.C_s]])  # W: the balances

        guess = np.full(C * RUNNER_NODES + COLLECTOR_NODES + 1, 0.5 * (float(np.nanmean(T_c[0])) + Ta))
        x = root(rates, guess, method="hybr").x
        Tr, Tm, Ts = x[: C * RUNNER_NODES].reshape(shape), x[C * RUNNER_NODES : -1].copy(), float(x[-1])
        g = _chain(lay, h, *args, Tr, Tm, Ts)
        d_r, eps, L_imm, k_s = _tc_params(engine)
        T_tc, T_rtc = float(g["T_ti"][0]), g["T_runner_mid"][0].copy()
        first = {"T_ti": np.repeat(g["T_ti"][:1], 1000), "mdot": np.repeat(g["mdot"][:1], 1000)}
        for _ in range(30):  # the tips' steady state: 30 s at the first point, 10 times over
            T_tc = float(_turbine_probe(engine, lay, first, Tm[-1], Ta, T_tc)[-1])
            hr = thermocouple_h_W_per_m2_K(mdot_c[:1], lay.D_r, g["T_runner_mid"][:1], d_r)
            T_rtc = _thermocouple_steps(T_rtc, np.repeat(g["T_runner_mid"][:1], 1000, axis=0),
                                        np.repeat(Tr[None, :, 1 % RUNNER_NODES], 1000, axis=0), np.repeat(hr, 1000, axis=0), d_r, eps, L_imm, k_s)[-1]
        state.T_tc_K, state.T_runner_tc_K = T_tc, np.asarray(T_rtc, dtype=float).copy()
    else:
        state.T_tc_K, state.T_runner_tc_K = Ta, np.full(C, Ta)
    state.T_runner_wall_K, state.T_collector_wall_K, state.T_housing_K = Tr, Tm, float(Ts)


def exhaust_segment(engine: Engine, state: ExhaustState, grid_t, speed_rpm, T_cool_K, T_amb_K, fmep_bar,
                    events: dict[str, np.ndarray], rng: np.random.Generator, tc_drift_K=None) -> dict[str, np.ndarray]:
    """Advance the exhaust over one segment of the 100 Hz grid.

    ``events`` holds the cycles whose gas reached the runner (sorted by ``t_s``): ``t_s``, ``cylinder``,
    ``T_exh_K`` (the blow-down gas's mass-averaged temperature), ``mass_kg`` (exhausted), ``imep_Pa``, ``lambda``.
    """
    h = engine.hidden
    C = state.cylinders
    lay = layout(engine)
    order = np.argsort(events["t_s"], kind="stable")
    ev = {k: v[order] for k, v in events.items()}
    if state.warm_start and np.all(np.isnan(state.hold_T_K)) and ev["t_s"].size:
        # before the recording the engine ran at its first point: back-fill each cylinder's history
        for key, hold in (("T_exh_K", state.hold_T_K), ("mass_kg", state.hold_mass_kg),
                          ("imep_Pa", state.hold_imep_Pa), ("lambda", state.hold_lambda)):
            for c in range(C):
                mine = ev[key][ev["cylinder"] == c + 1]
                hold[c] = mine[0] if mine.size else ev[key][0]
    args = (ev["t_s"], ev["cylinder"])
    T_c = _hold(*args, ev["T_exh_K"], grid_t, C, state.hold_T_K)
    m_c = _hold(*args, ev["mass_kg"], grid_t, C, state.hold_mass_kg)
    imep_c = _hold(*args, ev["imep_Pa"], grid_t, C, state.hold_imep_Pa)
    lam_c = _hold(*args, ev["lambda"], grid_t, C, state.hold_lambda)
    if grid_t.size:
        state.hold_T_K, state.hold_mass_kg = T_c[-1].copy(), m_c[-1].copy()
        state.hold_imep_Pa, state.hold_lambda = imep_c[-1].copy(), lam_c[-1].copy()
    # before the first cycle of a cylinder has exhausted, assume it is like the others
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # rows where no cylinder has exhausted yet
        m_c = np.where(np.isnan(m_c), np.nanmean(m_c, axis=1, keepdims=True), m_c)
        T_c = np.where(np.isnan(T_c), np.nanmean(T_c, axis=1, keepdims=True), T_c)
        lam = np.nanmean(np.where(np.isfinite(lam_c), lam_c, np.nan), axis=1)
        imep = np.nanmean(imep_c, axis=1)
    m_c = np.nan_to_num(m_c, nan=0.0)
    T_c = np.where(np.isnan(T_c), T_amb_K[:, None], T_c)
    mdot_c = m_c * speed_rpm[:, None] / 120.0
    mdot = mdot_c.sum(axis=1)
    T_exp = np.where(mdot > 0, (mdot_c * T_c).sum(axis=1) / np.maximum(mdot, 1e-12), T_c.mean(axis=1))
    lam = np.clip(np.nan_to_num(lam, nan=10.0), 1.0, 10.0)
    y_b = thermo.burned_fraction_from_lambda(lam)
    bmep = np.nan_to_num(imep * 1e-5, nan=0.0) - fmep_bar

    N = grid_t.size
    out = {k: np.empty(N) for k in ("T_st", "T_ti", "T_tc", "T_wall", "T_housing", "T_probe_wall")}
    T_run_tc = np.empty((N, C))
    if N and not state.started:
        _start(engine, lay, state, mdot_c, T_c, y_b, speed_rpm, T_cool_K, T_amb_K)
    d_r, eps, L_imm, k_s = _tc_params(engine)
    wall_mass = np.concatenate([np.full(C * RUNNER_NODES, lay.C_r), np.full(COLLECTOR_NODES, lay.C_m)])
    Tr, Tm, Ts = state.T_runner_wall_K, state.T_collector_wall_K, state.T_housing_K
    T_tc, T_rtc = state.T_tc_K, state.T_runner_tc_K
    for a in range(0, N, WALL_STEP):
        sl = slice(a, min(a + WALL_STEP, N))
        g = _chain(lay, h, mdot_c[sl], T_c[sl], y_b[sl], speed_rpm[sl], T_cool_K[sl], Tr, Tm, Ts)
        out["T_st"][sl], out["T_ti"][sl] = g["T_st"], g["T_ti"]
        out["T_wall"][sl] = (np.concatenate([Tr.ravel(), Tm]) * wall_mass).sum() / wall_mass.sum()
        out["T_housing"][sl] = Ts
        out["T_probe_wall"][sl] = Tm[-1]
        tc = _turbine_probe(engine, lay, g, Tm[-1], T_amb_K[sl], T_tc)
        rtc = _thermocouple_steps(T_rtc, g["T_runner_mid"], np.broadcast_to(Tr[:, 1 % RUNNER_NODES], g["T_runner_mid"].shape),
                                  thermocouple_h_W_per_m2_K(mdot_c[sl], lay.D_r, g["T_runner_mid"], d_r), d_r, eps, L_imm, k_s)
        out["T_tc"][sl], T_run_tc[sl] = tc, rtc
        T_tc, T_rtc = float(tc[-1]), rtc[-1].copy()
        dt = (sl.stop - sl.start) * DT_S
        Tpw = float(T_cool_K[sl].mean()) + h.port_wall_above_coolant_K
        dTr, dTm, dTs = _wall_rates(lay, h, Tr, Tm, Ts, g["Q_r"].mean(axis=0), g["Q_m"].mean(axis=0), float(g["Q_s"].mean()),
                                    float(T_amb_K[sl].mean()), Tpw, float(T_cool_K[sl].mean()))
        Tr, Tm, Ts = Tr + dt * dTr, Tm + dt * dTm, float(Ts + dt * dTs)
    if N:
        state.T_runner_wall_K, state.T_collector_wall_K, state.T_housing_K = Tr, Tm, Ts
        state.T_tc_K, state.T_runner_tc_K = T_tc, T_rtc
    # the aged wire reads ageing_rel of degC off what its tip is at
    measured = out["T_tc"] + h.probe.ageing_rel * (out["T_tc"] - 273.15) + rng.normal(0.0, h.tc_noise_K, N)
    if tc_drift_K is not None:
        measured = measured + tc_drift_K
    return {
        "t_turbine_true_K": out["T_ti"], "t_turbine_thermocouple_K": out["T_tc"], "t_turbine_measured_K": measured,
        "mdot_exh_true_kg_s": mdot, "t_exp_true_K": T_exp, "t_wall2_true_K": out["T_wall"], "t_st_true_K": out["T_st"],
        "t_housing_true_K": out["T_housing"], "t_probe_wall_true_K": out["T_probe_wall"],
        "t_runner_measured_K": T_run_tc + rng.normal(0.0, h.tc_noise_K, T_run_tc.shape), "bmep_actual_bar": bmep,
        "lambda_true": lam,
    }
