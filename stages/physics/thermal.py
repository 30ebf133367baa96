"""The exhaust thermal model on a time series, its identification and on-line adaptation.

First paper: the chain of eq. 9-11 with k_w1 k_corr(n, N) (eq. 12) and the thermocouple (eq. 13);
its calibration in two steps (section 4, "Model calibration": k_w1 k_corr from the steady map
points with the ambient loss neglected, eq. 14, then the whole model on the dynamic test).
Second paper: least-squares identification with bounds, an extended Kalman filter for a slowly
varying parameter, and the validation criteria (IAE, ISE, correlation).

SI units throughout: K, kg/s, s, J/(kg K); k_w1 and k_w2 in W/K/(kg/s)^0.8, k_wg in
1/s/(kg/s)^0.8, k_amb in 1/s (``resotherm.stages.physics.exhaust``). A series is a dict of equal-length
arrays on a uniform time grid: ``t_s``, ``t_exp_K``, ``mdot_exh_kg_s``, ``lambda``, ``speed_rpm``,
``load_bar`` (the load axis of the k_corr map), ``t_cool_K``, ``t_amb_K`` and, where the
thermocouple is recorded, ``t_measured_K``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from . import exhaust as ex
from . import gas
from . import probe as pb
from .maps import Map2D, fit_map, smoothness_operator


@dataclass(frozen=True)
class ThermalConstants:
    """The exhaust's constants: the k_w1 k_corr(n, N) map (eq. 12), k_w2, k_wg, k_amb (eq. 10-11), tau (eq. 13)."""

    k_w1_map: Map2D
    k_w2: float
    k_wg: float
    k_amb_per_s: float
    tau_s: float
    gain: float = 1.0
    tau_flow_exponent: float = 0.0  # tau = tau_s (m_dot / 0.05 kg/s)^-exponent; 0 is the paper's eq. 13
    cold_soak_K: float = 15.0  # a recording whose coolant starts this close to ambient starts cold (walls at ambient)
    map_speed_range_rpm: tuple[float, float] | None = None  # where the calibration's data support the map (None: anywhere)
    map_load_range_bar: tuple[float, float] | None = None
    probe: pb.Probe | None = None  # None: the thermocouple is the paper's eq. 13 (tau_s, gain); else the probe's physics


def k_w1_at(c: ThermalConstants, speed_rpm, load_bar) -> np.ndarray:
    """k_w1 k_corr(n, N) (eq. 12), W/K/(kg/s)^0.8, held at the edge of the range the calibration's data cover.

    A map identified on steady points from, say, IMEP 3.5 bar up is an extrapolation below it, and a fitted
    surface extrapolates its slope without bound (on one engine k_w1 k_corr went from 68 at 5 bar to 274 at
    0 bar); outside its data a calibration engineer holds a map at its edge."""
    n, N = np.asarray(speed_rpm, dtype=float), np.asarray(load_bar, dtype=float)
    if c.map_speed_range_rpm is not None:
        n = np.clip(n, *c.map_speed_range_rpm)
    if c.map_load_range_bar is not None:
        N = np.clip(N, *c.map_load_range_bar)
    return c.k_w1_map(n, N)


def time_step_s(t_s: np.ndarray) -> float:
    """The grid's step (uniform by construction of the series), s."""
    return float(np.median(np.diff(t_s))) if len(t_s) > 1 else 0.1


def cold_start(s: dict, cold_soak_K: float) -> bool:
    """Whether the recording starts from a cold, soaked engine: its first coolant reading within ``cold_soak_K``
    of ambient (a warm engine's coolant runs 50-70 K above the cell)."""
    return bool(len(s["t_s"]) and abs(float(s["t_cool_K"][0]) - float(s["t_amb_K"][0])) <= cold_soak_K)


def _initial_states(s: dict, c: ThermalConstants, k_w1_0: float) -> tuple[float | None, float | None]:
    """The manifold wall (eq. 10) and the thermocouple (eq. 13) before the first step, from what the recording says.

    With a thermocouple reading at the start: the wall for which eq. 11 gives it (ambient after a cold start,
    the gas-heated wall on a warm engine), and the sensor at its reading. Without one: a cold-soaked engine
    (:func:`cold_start`) starts with wall and sensor at ambient; a warm one at the steady state of its first
    step (None)."""
    meas = s.get("t_measured_K")
    T_amb0, mdot0, lam0 = float(s["t_amb_K"][0]), float(s["mdot_exh_kg_s"][0]), s["lambda"][0]
    if meas is None or not np.isfinite(meas[0]):
        return (T_amb0, T_amb0) if cold_start(s, c.cold_soak_K) else (None, None)
    T_st0 = float(ex.heat_exchanger_outlet_K(s["t_exp_K"][0], s["t_cool_K"][0], k_w1_0, mdot0, gas.cp_J_per_kg_K(s["t_exp_K"][0], lam0)))
    gas0 = float(meas[0])
    if c.probe is not None:  # the gas the reading stands for (the wall taken at the reading: a start's approximation)
        gas0 = float(pb.gas_for_reading_K(np.array([gas0]), np.array([gas0]), T_amb0, np.array([mdot0]), c.probe)[0])
    T_w0 = ex.wall_matching_outlet_K(gas0, T_st0, c.k_w2, mdot0, float(gas.cp_J_per_kg_K(T_st0, lam0)), T_amb0)
    return T_w0, float(meas[0])


def predict(s: dict, c: ThermalConstants) -> dict[str, np.ndarray]:
    """The model over the series: T_st (eq. 9), T_w2 (eq. 10), T_ti (eq. 11) and the thermocouple's view of T_ti:
    the paper's first-order lag (eq. 13) or, with ``c.probe``, the probe's physics (``probe.reading_K``: film,
    radiation to the wall T_w2, conduction to the boss, a lag that follows the flow), whose steady reading less
    the gas is ``probe_error_K`` and its time constant ``probe_tau_s``; ``probe_wall_start_K`` is its duct wall
    before the first step (a float; None: the first step's steady wall)."""
    dt = time_step_s(s["t_s"])
    k_w1 = k_w1_at(c, s["speed_rpm"], s["load_bar"])
    if len(s["t_s"]) == 0:
        empty = np.zeros(0)
        return {"t_st_K": empty, "t_wall2_K": empty, "t_ti_K": empty, "t_sensor_K": empty, "k_w1_eff": empty,
                **({} if c.probe is None else {"probe_error_K": empty, "probe_tau_s": empty})}
    T_w0, T_tc0 = _initial_states(s, c, float(k_w1[0]))
    T_st, T_w2, T_ti = ex.turbine_inlet_K(s["t_exp_K"], s["mdot_exh_kg_s"], s["lambda"], s["t_cool_K"], s["t_amb_K"], k_w1,
                                          c.k_w2, c.k_wg, c.k_amb_per_s, dt, T_w0)
    out = {"t_st_K": T_st, "t_wall2_K": T_w2, "t_ti_K": T_ti, "k_w1_eff": k_w1}
    if c.probe is None:
        tau = ex.thermocouple_tau_s(c.tau_s, s["mdot_exh_kg_s"], c.tau_flow_exponent)
        out["t_sensor_K"] = ex.first_order_sensor_K(T_ti, tau, dt, T_ti[0] if T_tc0 is None else T_tc0, c.gain)
        return out
    # the duct's wall at the probe starts where the manifold's does (ambient after a cold start)
    r = pb.reading_K(T_ti, s["t_amb_K"], s["mdot_exh_kg_s"], dt, c.probe, T_tc0, T_wall0_K=T_w0)
    out.update(t_sensor_K=r["t_probe_K"], probe_error_K=r["steady_K"] - T_ti, probe_tau_s=r["tau_s"], t_probe_wall_K=r["t_wall_K"],
               probe_wall_start_K=T_w0)
    return out


def window_means(s: dict, windows: list[tuple[float, float]], keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Mean of each of ``keys`` over each window [t0, t1] of the series (NaN for an empty window)."""
    t = s["t_s"]
    out = {k: np.full(len(windows), np.nan) for k in keys}
    for w, (t0, t1) in enumerate(windows):
        sel = (t >= t0) & (t <= t1)
        for k in keys:
            v = s[k][sel]
            v = v[np.isfinite(v)]
            if v.size:
                out[k][w] = v.mean()
    return out


def steady_k_w1(s: dict, windows: list[tuple[float, float]]) -> dict[str, np.ndarray]:
    """Step 1 of the paper's calibration: k_w1 k_corr per steady window from eq. 9 with T_ti = T_st (eq. 14)."""
    m = window_means(s, windows, ("t_exp_K", "t_measured_K", "t_cool_K", "mdot_exh_kg_s", "lambda", "speed_rpm", "load_bar"))
    cp = gas.cp_J_per_kg_K(m["t_exp_K"], m["lambda"])
    m["k_w1_eff"] = ex.heat_exchanger_constant(m["t_exp_K"], m["t_measured_K"], m["t_cool_K"], m["mdot_exh_kg_s"], cp)
    return m


@dataclass(frozen=True)
class Identification:
    constants: ThermalConstants
    step1_points: int
    residual_rms_K: float
    samples: int
    std: dict[str, float]  # standard deviation of each scalar constant (relative for the logarithms), from the Jacobian
    correlation: dict[str, float]  # strongest correlation of each scalar constant with another parameter
    cost_evaluations: int
    status: str
    probe_cov: np.ndarray | None = None  # covariance of the probe's parameters in fit coordinates (probe.IDENTIFIED)
    probe_prior: pb.Prior | None = None
    coolant_K: float = float("nan")  # the steady windows' mean coolant temperature
    step1_level_W_per_K: float = float("nan")  # the map's level at the steady windows as step 1 (eq. 14) gives it
    level_W_per_K: float = float("nan")  # ... and as the fit leaves it
    level_prior: tuple[float, float] | None = None  # the prior on that level the fit used (None: none, or too few windows)


SCALARS = ("k_w2", "k_wg", "k_amb_per_s", "tau_s", "tau_flow_exponent")
PROBE_SCALARS = SCALARS[:3]  # with the probe's physics, its parameters replace eq. 13's tau and exponent
BOUNDS = {"k_w1": (1.0, 5000.0), "k_w2": (1.0, 5000.0), "k_wg": (1e-4, 10.0), "k_amb_per_s": (1e-6, 0.1), "tau_s": (0.1, 60.0),
          "tau_flow_exponent": (0.0, 1.5)}
LINEAR = ("tau_flow_exponent",)  # identified as is; the others as logarithms (positive, scaled alike)
# With a prior on the probe, the thermocouple residual is weighed as what it is: about 3 K of model error
# (the identification's residual on the kept thermal benches, 2.7-6 K) that stays correlated over about 30 s
# (the probe's lag and the walls' slow errors), so that n samples count as n / (30 s / step) independent ones.
RESIDUAL_SD_K, RESIDUAL_CORRELATION_S = 3.0, 30.0


def identify(series: list[dict], steady: list[list[tuple[float, float]]], x_nodes, y_nodes, initial: ThermalConstants,
             smoothing: float = 1.0, stride: int = 5, probe_prior: pb.Prior | None = None,
             probe_free: tuple[str, ...] = ("capacity_factor",),
             k_w1_level: tuple[float, float] | None = None) -> Identification:
    """Identify the thermal constants on recorded series against the thermocouple (first paper, section 4).

    Step 1 (the paper's): k_w1 k_corr per steady window of ``steady`` with the ambient loss neglected
    (eq. 14), smoothed onto the (speed, load) grid: the starting map. Step 2: every constant at once
    by bounded least squares (``scipy.optimize.least_squares``, trust-region reflective, in
    logarithms so the constants stay positive and scale alike) on the thermocouple residual of the
    whole model (eq. 9-13) over all series, every ``stride``-th sample, with a curvature penalty on
    the map (``smoothing``). ``initial`` gives the start of the scalar constants. The constants returned
    hold the map at the edge of the speeds and loads the fitted series cover (:func:`k_w1_at`).

    With ``probe_prior`` (``probe.prior``: the probe sheet's installation and the literature's priors) the
    thermocouple is the probe's physics instead of eq. 13, and the probe parameters named in ``probe_free`` are
    identified jointly with the exhaust's, each pulled towards its prior (a maximum a posteriori fit: the residual
    weighed by :data:`RESIDUAL_SD_K` and :data:`RESIDUAL_CORRELATION_S` first, each prior by its standard
    deviation); the others stay at their priors. The default frees the capacity factor alone: the thermocouple
    shows the probe's lag, but it cannot tell a probe that reads low from a manifold that loses heat (the k_corr map
    absorbs any steady pattern; freed, the emissivity and the root link went to their bounds on every development
    engine, 2-3 standard deviations from their priors, and the gas with them).
    The first fit's residual then weighs the data again, by its own rms and correlation time
    (:func:`correlation_time_s`: n samples count as n step / (2 T) independent ones), and the fit is repeated from
    where it stopped. The parameters' covariance (Gauss-Newton, the prior included) goes with the result: the band
    of the gas estimate carries the probe's part of it.

    ``k_w1_level`` (with ``probe_prior``): a prior on the map's level, the geometric mean of k_w1 k_corr over the
    steady windows, as (centre in W/K/(kg/s)^0.8, log standard deviation): the head's exhaust ports
    (``exhaust.port_k_w1_W_per_K``). The paper's step 1 gives eq. 9 the whole steady drop (eq. 14), and a warm
    calibration whose coolant stays within a few K can hardly tell heat lost to the coolant (eq. 9) from heat lost to
    the cell (eq. 10): on five of the eight engines of thermal-holdout-3 the fit sent k_amb to its lower bound, and
    holding the level at the ports moved the thermocouple residual by -0.1 to +0.55 K on six of them. The gas then
    followed the coolant as if the whole exhaust were water-cooled, and a cold start (its coolant 60 K below the
    calibration's) read it 10-15 K low for its first 1,000 s. Where the data do tell (on thermal-test-engine, held at
    the ports the residual went from 5.3 to 12.7 K) they outweigh the prior. The level's uncertainty goes into the band
    (``exhaust.coolant_tie_u_K``).
    """
    nx, ny = len(x_nodes), len(y_nodes)
    pts = [steady_k_w1(s, w) for s, w in zip(series, steady) if w]
    step1 = {k: np.concatenate([p[k] for p in pts]) for k in pts[0]} if pts else {}
    good = np.isfinite(step1["k_w1_eff"]) if step1 else np.zeros(0, bool)
    if good.sum() >= 3:
        map0 = fit_map(x_nodes, y_nodes, step1["speed_rpm"][good], step1["load_bar"][good], step1["k_w1_eff"][good], smoothing)
    else:
        map0 = Map2D.constant(x_nodes, y_nodes, float(np.mean(initial.k_w1_map.values)))
    used = [s for s in series if s.get("t_measured_K") is not None and np.isfinite(s["t_measured_K"]).sum() > 10]
    if not used:
        raise ValueError("no series with a turbine-inlet thermocouple to identify against")
    # where the data support the map: the speeds and loads the fitted series dwell at (their 2-98 %: the steady
    # windows, their variations and the steps, not the seconds of a ramp between them); the fit and every
    # prediction after it hold the map at that edge (k_w1_at), so both see the same model
    speed, load = (np.percentile(np.concatenate([s[k][np.isfinite(s[k])] for s in used]), [2, 98])
                   for k in ("speed_rpm", "load_bar"))
    initial = replace(initial, map_speed_range_rpm=(float(np.min(speed)), float(np.max(speed))),
                      map_load_range_bar=(float(np.min(load)), float(np.max(load))))
    scalars = SCALARS if probe_prior is None else PROBE_SCALARS
    n_map, n_sc = nx * ny, len(scalars)
    nodes = (tuple(map(float, x_nodes)), tuple(map(float, y_nodes)))
    at_windows = (np.clip(step1["speed_rpm"][good], *initial.map_speed_range_rpm),
                  np.clip(step1["load_bar"][good], *initial.map_load_range_bar)) if good.any() else None

    def level_of(log_map: np.ndarray) -> float:
        """log of the map's geometric mean over the steady windows (its values are log k_w1 k_corr per node)."""
        return float(np.log(Map2D(*nodes, tuple(tuple(r) for r in np.exp(log_map).reshape(nx, ny).tolist()))(*at_windows)).mean())

    level = k_w1_level is not None and probe_prior is not None and good.sum() >= 3
    log_map0 = np.log(np.clip(np.ravel(map0.values), 2.0, None))
    step1_level = float(np.exp(level_of(log_map0))) if good.sum() >= 3 else float("nan")
    if level:  # the fit starts from step 1's shape at the prior's level: where the data cannot tell, the start decides
        log_map0 = log_map0 - np.log(step1_level) + np.log(k_w1_level[0])
    fwd = lambda k, v: v if k in LINEAR else np.log(v)  # noqa: E731
    lo = [np.log(BOUNDS["k_w1"][0])] * n_map + [fwd(k, BOUNDS[k][0]) for k in scalars]
    hi = [np.log(BOUNDS["k_w1"][1])] * n_map + [fwd(k, BOUNDS[k][1]) for k in scalars]
    x0 = list(log_map0) + [fwd(k, getattr(initial, k)) for k in scalars]
    if probe_prior is not None:
        free = np.array([pb.IDENTIFIED.index(k) for k in probe_free], dtype=int)
        p_lo, p_hi = (b[free] for b in pb.fit_bounds())
        x_prior = pb.to_vector(probe_prior.centre)
        p_sd = np.array([probe_prior.sd[k] for k in pb.IDENTIFIED])[free]
        lo, hi, x0 = lo + list(p_lo), hi + list(p_hi), x0 + list(x_prior[free])

        def probe_vector(q: np.ndarray) -> np.ndarray:
            full = x_prior.copy()
            full[free] = q
            return full
    lo, hi = np.array(lo), np.array(hi)
    x0 = np.clip(np.array(x0), lo + 1e-9, hi - 1e-9)
    D = smoothness_operator(nx, ny)
    n_data = sum(int(np.isfinite(s["t_measured_K"][::stride]).sum()) for s in used)
    # the curvature penalty scales with the data so that ``smoothing`` means the same for an hour or a day of data;
    # 0.05 was chosen on the tuning engines (id-engine-1, tune-engine-3), not on the evaluation one
    reg_weight = np.sqrt(smoothing * n_data / max(D.shape[0], 1)) * 0.05
    step_s = time_step_s(used[0]["t_s"]) * stride
    weight = lambda sd_K, corr_s: 1.0 / (sd_K * np.sqrt(max(2.0 * corr_s / step_s, 1.0)))  # noqa: E731
    w = 1.0 if probe_prior is None else weight(RESIDUAL_SD_K, RESIDUAL_CORRELATION_S)

    def constants(p: np.ndarray) -> ThermalConstants:
        e = np.exp(p[:n_map])
        probe = initial.probe if probe_prior is None else pb.from_vector(probe_vector(p[n_map + n_sc:]), probe_prior.centre)
        return replace(initial, k_w1_map=Map2D(tuple(map(float, x_nodes)), tuple(map(float, y_nodes)),
                                               tuple(tuple(r) for r in e.reshape(nx, ny).tolist())),
                       probe=probe, **{k: float(v if k in LINEAR else np.exp(v)) for k, v in zip(scalars, p[n_map:n_map + n_sc])})

    def residuals(p: np.ndarray) -> np.ndarray:
        c = constants(p)
        parts = []
        for s in used:
            r = (predict(s, c)["t_sensor_K"] - s["t_measured_K"])[::stride]
            parts.append(w * r[np.isfinite(r)])
        parts.append(w * reg_weight * (D @ p[:n_map]))
        if level:
            parts.append(np.atleast_1d((level_of(p[:n_map]) - np.log(k_w1_level[0])) / k_w1_level[1]))
        if probe_prior is not None:
            parts.append((p[n_map + n_sc:] - x_prior[free]) / p_sd)
        return np.concatenate(parts)

    from scipy.optimize import least_squares  # here: a run that only predicts never pays its import (about 0.2 s)

    fit = least_squares(residuals, x0, bounds=(lo, hi), method="trf", x_scale=1.0, diff_step=1e-4, max_nfev=200)
    data_r = fit.fun[:n_data] / w
    rms = float(np.sqrt(np.mean(data_r**2))) if data_r.size else float("nan")
    corr_s = None
    if probe_prior is not None and data_r.size > 10:
        # the residual as it came out weighs the data a second time: its own rms and correlation time (per series)
        sizes = [int(np.isfinite((predict(s, constants(fit.x))["t_sensor_K"] - s["t_measured_K"])[::stride]).sum()) for s in used]
        pieces = np.split(data_r, np.cumsum(sizes)[:-1])
        corr_s = float(np.average([correlation_time_s(r, step_s) for r in pieces], weights=[max(r.size, 1) for r in pieces]))
        w = weight(max(rms, 0.5), corr_s)
        fit = least_squares(residuals, fit.x, bounds=(lo, hi), method="trf", x_scale=1.0, diff_step=1e-4, max_nfev=200)
        data_r = fit.fun[:n_data] / w
        rms = float(np.sqrt(np.mean(data_r**2)))
    c = constants(fit.x)
    levels = {"coolant_K": float(np.nanmean(step1["t_cool_K"][good])) if good.any() else float("nan"),
              "step1_level_W_per_K": step1_level,
              "level_W_per_K": float(np.exp(level_of(np.log(np.ravel(c.k_w1_map.values))))) if good.any() else float("nan"),
              "level_prior": k_w1_level if level else None}
    if probe_prior is None:
        std, corr = _parameter_statistics(fit.jac, rms, n_map)
        return Identification(c, int(good.sum()), rms, n_data, std, corr, int(fit.nfev), fit.message, **levels)
    names = list(scalars) + [f"probe.{k}" for k in probe_free]
    cov = _covariance(fit.jac)
    std, corr = _statistics(cov, names, n_map)
    # the probe's covariance: the prior's for the parameters held at it, the fit's for those identified
    probe_cov = pb.prior_covariance(probe_prior)
    probe_cov[np.ix_(free, free)] = cov[n_map + n_sc:, n_map + n_sc:]
    return Identification(c, int(good.sum()), rms, n_data, std, corr, int(fit.nfev), fit.message,
                          probe_cov=probe_cov, probe_prior=probe_prior, **levels)


def correlation_time_s(residual: np.ndarray, step_s: float) -> float:
    """The integral time scale of a residual, s: its autocorrelation summed up to the first lag where it falls
    below zero (at least one step). n samples of it count as about n step / (2 T) independent ones."""
    r = np.asarray(residual, dtype=float)
    r = r[np.isfinite(r)] - np.mean(r[np.isfinite(r)]) if np.isfinite(r).sum() > 2 else np.zeros(0)
    if r.size < 4 or not np.any(r):
        return step_s
    n = 1 << int(np.ceil(np.log2(2 * r.size)))
    f = np.fft.rfft(r, n)
    acf = np.fft.irfft(f * np.conj(f), n)[: r.size]
    acf = acf / acf[0]
    stop = int(np.argmax(acf < 0.0)) if np.any(acf < 0.0) else r.size
    return float(max(step_s, step_s * (acf[:stop].sum() - 0.5)))


def _covariance(J: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.pinv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.full((J.shape[1], J.shape[1]), np.nan)


def _statistics(cov: np.ndarray, names: list[str], n_map: int) -> tuple[dict, dict]:
    """Standard deviations (in fit coordinates: relative for the logarithms) and strongest correlations of the
    parameters after the map's ``n_map``."""
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        R = cov / np.outer(sd, sd)
    std, corr = {}, {}
    for i, k in enumerate(names):
        j = n_map + i
        std[k] = float(sd[j])
        others = np.abs(np.delete(R[j], j))
        corr[k] = float(np.nanmax(others)) if others.size else float("nan")
    return std, corr


def _parameter_statistics(J: np.ndarray, rms: float, n_map: int) -> tuple[dict, dict]:
    """Standard deviations (relative for the logarithms, absolute for ``LINEAR``) and strongest correlations of the scalars."""
    return _statistics(_covariance(J) * rms**2, list(SCALARS), n_map)


def ekf_k_w1_scale(s: dict, c: ThermalConstants, event_s: float = 1.0, q_log_per_s: float = 1e-5,
                   r_K2: float = 1.0, p0_log: float = 0.01) -> dict[str, np.ndarray]:
    """Extended Kalman filter (second paper, section "on-line adaptation") for a slowly varying parameter.

    State x = (T_w2, T_tc, theta): the manifold wall (eq. 10), the thermocouple (eq. 13, or the probe's
    physics, with its duct wall as a fourth state) and the logarithm of a factor on k_w1 k_corr (a random walk of variance ``q_log_per_s`` per second,
    ageing or fouling of the runner); measurement: the thermocouple. Runs at one event every
    ``event_s`` seconds (inputs averaged over the event), the Jacobians by finite differences.
    Returns per event: ``t_s``, ``theta``, its standard deviation, and the adapted gas ``t_ti_K``.
    """
    dt = time_step_s(s["t_s"])
    m = max(1, int(round(event_s / dt)))
    n_ev = len(s["t_s"]) // m
    keys = ("t_exp_K", "mdot_exh_kg_s", "lambda", "t_cool_K", "t_amb_K", "speed_rpm", "load_bar", "t_measured_K")
    ev = {k: np.nanmean(np.asarray(s[k][: n_ev * m], dtype=float).reshape(n_ev, m), axis=1) for k in keys}
    ev["t_s"] = s["t_s"][: n_ev * m].reshape(n_ev, m)[:, -1]
    k_w1 = k_w1_at(c, ev["speed_rpm"], ev["load_bar"])
    h = m * dt

    def step(x: np.ndarray, i: int) -> tuple[np.ndarray, float]:
        """One event of the model (eq. 9-11, the thermocouple) from the state x, with the factor e^theta on k_w1 k_corr."""
        T_w, T_tc, theta = x[:3]
        one = {k: ev[k][i : i + 1] for k in ("t_exp_K", "mdot_exh_kg_s", "lambda", "t_cool_K", "t_amb_K")}
        _, T_w2, T_ti = ex.turbine_inlet_K(one["t_exp_K"], one["mdot_exh_kg_s"], one["lambda"], one["t_cool_K"], one["t_amb_K"],
                                           k_w1[i : i + 1] * np.exp(theta), c.k_w2, c.k_wg, c.k_amb_per_s, h, T_w)
        if c.probe is None:
            tau = ex.thermocouple_tau_s(c.tau_s, one["mdot_exh_kg_s"], c.tau_flow_exponent)
            T_sensor = ex.first_order_sensor_K(T_ti, tau, h, T_tc, c.gain)
            return np.array([T_w2[0], T_sensor[0], theta]), float(T_ti[0])
        r = pb.reading_K(T_ti, one["t_amb_K"], one["mdot_exh_kg_s"], h, c.probe, T_tc, T_wall0_K=x[3])
        return np.array([T_w2[0], r["t_probe_K"][0], theta, r["t_wall_K"][0]]), float(T_ti[0])

    out = {"t_s": ev["t_s"], "theta": np.full(n_ev, np.nan), "theta_std": np.full(n_ev, np.nan), "t_ti_K": np.full(n_ev, np.nan)}
    if n_ev == 0:
        return out
    pred0 = predict({k: s[k][:m] for k in s}, c)
    # with the probe's physics its duct wall is a fourth state (carried, not observed)
    x = np.array([pred0["t_wall2_K"][-1], pred0["t_sensor_K"][-1], 0.0] + ([] if c.probe is None else [pred0["t_probe_wall_K"][-1]]))
    n = x.size
    P = np.diag([25.0, 4.0, p0_log, 25.0][:n])
    Q = np.diag([1e-2 * h, 1e-3 * h, q_log_per_s * h, 1e-2 * h][:n])
    H = np.eye(n)[1]
    eps = np.array([0.05, 0.05, 1e-4, 0.05][:n])
    for i in range(n_ev):
        x_new, T_ti = step(x, i)
        F = np.empty((n, n))
        for j in range(n):
            d = np.zeros(n)
            d[j] = eps[j]
            F[:, j] = (step(x + d, i)[0] - x_new) / eps[j]
        x, P = x_new, F @ P @ F.T + Q
        y = ev["t_measured_K"][i]
        if np.isfinite(y):
            S = H @ P @ H + r_K2
            K = P @ H / S
            x = x + K * (y - x[1])
            P = P - np.outer(K, H @ P)
        out["theta"][i], out["theta_std"][i], out["t_ti_K"][i] = x[2], np.sqrt(max(P[2, 2], 0.0)), T_ti
    return out


def criteria(t_s, measured, model) -> dict[str, float | None]:
    """Validation criteria of the second paper on a transient: MAE (K), IAE (K s), ISE (K^2 s) and the
    correlation between measured and modelled; None without two valid samples."""
    t_s, measured, model = (np.asarray(a, dtype=float) for a in (t_s, measured, model))
    ok = np.isfinite(measured) & np.isfinite(model)
    if ok.sum() < 2:
        return {"mae_K": None, "iae_K_s": None, "ise_K2_s": None, "correlation": None, "max_abs_err_K": None}
    e = model[ok] - measured[ok]
    dt = time_step_s(t_s[ok])
    corr = np.corrcoef(measured[ok], model[ok])[0, 1] if np.std(measured[ok]) > 0 and np.std(model[ok]) > 0 else None
    return {"mae_K": float(np.mean(np.abs(e))), "iae_K_s": float(np.sum(np.abs(e)) * dt), "ise_K2_s": float(np.sum(e**2) * dt),
            "correlation": None if corr is None else float(corr), "max_abs_err_K": float(np.max(np.abs(e)))}


def running_rms_K(residual_K: np.ndarray, dt_s: float, window_s: float) -> np.ndarray:
    """Centred running root mean square of a residual over ``window_s`` (NaN samples left out), K, on samples
    ``dt_s`` apart; NaN where the window holds no finite sample."""
    if not (np.isfinite(dt_s) and dt_s > 0.0 and np.isfinite(window_s) and window_s > 0.0):
        raise ValueError(f"running rms: the time step ({dt_s} s) and the window ({window_s} s) must be positive")
    r = np.asarray(residual_K, dtype=float)
    if r.size == 0:
        return r.copy()
    ok = np.isfinite(r)
    width = min(max(1, int(round(window_s / dt_s))), r.size)
    from scipy.ndimage import uniform_filter1d  # here: importing this module does not import scipy (0.3 s)

    # the running means of r**2 and of the finite mask over the same window: their ratio leaves the NaN out
    sums = uniform_filter1d(np.where(ok, r**2, 0.0), width, mode="constant")
    counts = uniform_filter1d(ok.astype(float), width, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(np.where(counts > 1e-12, sums / counts, np.nan))


def turbine_inlet_u_K(chain_u_K, t_ti_K, model_u_K: float, thermocouple_u_rel: float, check_rms_K=None,
                      probe_u_K=None, coolant_u_K=None) -> np.ndarray:
    """Standard uncertainty of the modelled turbine-inlet gas temperature (eq. 11), K, three or four parts in quadrature.

    - ``chain_u_K``: the cylinder-outlet temperature's, carried through the model (its sensitivity to T_exp);
    - the model's own against the thermocouple it was identified on: the identification's residual rms
      ``model_u_K``, or where this recording has the thermocouple the running rms of the sensor model against
      it, ``check_rms_K``, when larger (a calibration scores itself on the data it was fitted on; a transient
      the campaign did not hold shows here);
    - the thermocouple's own error against the gas it sits in, which no fit against it can see: conduction along
      the sheath to a cooler boss and radiation to the pipe wall make a sheathed exhaust thermocouple read a few
      per cent off the gas (in either direction, most at high temperature and with cold walls), as a relative
      standard uncertainty ``thermocouple_u_rel`` of the temperature in degrees Celsius (the form in which
      thermocouple tolerances are stated, IEC 60584-1; its class 1 / 2 wire tolerances, 0.4 / 0.75 %, do not
      cover an installation's error, and neither paper gives one: the default is an assumption). It is taken
      of the modelled ``t_ti_K``, the best estimate of what the thermocouple would read at steady state.
      With the probe's physics (``probe_u_K`` given) the installation's error is modelled, and what stays is
      ``probe_u_K``, the uncertainty of that model's steady error from its identified parameters
      (``probe.error_u_K``), and the wire's own tolerance and ageing as ``thermocouple_u_rel`` of degC;
    - ``coolant_u_K``: the uncertainty of the map's level (the split of the steady drop between the coolant and the
      cell, pulled towards the head's ports by the calibration) where the coolant departs from the calibration's
      (``exhaust.coolant_tie_u_K``).
    """
    T = np.asarray(t_ti_K, dtype=float)
    model = np.full(T.shape, float(model_u_K))
    if check_rms_K is not None:
        model = np.fmax(model, np.asarray(check_rms_K, dtype=float))
    reference = thermocouple_u_rel * np.abs(T - gas.ZERO_CELSIUS_K)
    probe = 0.0 if probe_u_K is None else np.asarray(probe_u_K, dtype=float)
    coolant = 0.0 if coolant_u_K is None else np.asarray(coolant_u_K, dtype=float)
    return np.sqrt(np.asarray(chain_u_K, dtype=float) ** 2 + model**2 + reference**2 + probe**2 + coolant**2)
