"""The simulated engine: public geometry and hidden constants derived from its name.

Everything hidden (the effective Bessel constant and its crank-angle dependence, the
exhaust thermal constants, the sensors' biases and lags ...) is drawn from a random
generator seeded by the engine name alone, so that every recording of one engine shares
them and a calibration carries over; ``--seed`` only varies a recording's randomness.
The estimator must identify these from data: nothing outside ``recordings`` reads them.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass, field

import numpy as np

from . import slider_crank

# Standard firing orders by cylinder count (in-line engines; the contract writes them like 1-3-4-2).
FIRING_ORDERS = {1: (1,), 2: (1, 2), 3: (1, 3, 2), 4: (1, 3, 4, 2), 5: (1, 2, 4, 5, 3), 6: (1, 5, 3, 6, 2, 4)}
MAX_CYLINDERS = 6
# What the contract says the logger records: 70-140 mm bores (a little margin either side).
BORE_RANGE_MM = (60.0, 150.0)
STROKE_RANGE_MM = (60.0, 200.0)
COMPRESSION_RATIO_RANGE = (12.0, 24.0)
EVO_RANGE_DEG = (100.0, 175.0)  # before BDC of the expansion stroke
IVC_RANGE_DEG = (-175.0, -100.0)  # after BDC of the intake stroke
EVC_RANGE_DEG = (340.0, 420.0)  # near the gas-exchange TDC at +360
IVO_RANGE_DEG = (300.0, 400.0)
CONROD_PER_STROKE = 140.5 / 88.3  # the cell's


@dataclass(frozen=True)
class Geometry:
    """The public geometry of the simulated engine (the ``engine`` metadata record), by default the cell's.

    Valve events in the contract's convention: crank degrees from the firing TDC, negative before
    it; EVC and IVO lie near the gas-exchange TDC at +360 (EVC 365: 5 deg after it).
    """

    cylinders: int = 4
    bore_m: float = 0.0735
    stroke_m: float = 0.0883
    conrod_m: float = 0.1405
    compression_ratio: float = 17.0
    firing_order: tuple[int, ...] = (1, 3, 4, 2)
    evo_deg: float = 150.0
    ivc_deg: float = -150.0
    ivo_deg: float = 355.0  # intake opens just before the gas-exchange TDC (+360)
    evc_deg: float = 365.0  # exhaust closes just after it

    @classmethod
    def build(cls, *, cylinders: int = 4, bore_mm: float = 73.5, stroke_mm: float = 88.3, conrod_mm: float | None = None,
              compression_ratio: float = 17.0, evo_deg: float = 150.0, ivc_deg: float = -150.0,
              evc_deg: float = 365.0, ivo_deg: float = 355.0) -> "Geometry":
        """A validated geometry from the CLI's units (mm, deg); the firing order is the standard one for the count,
        the conrod (None) the cell's 140.5 / 88.3 of the stroke.

        ``ValueError`` with a one-line message names the option that is out of range.
        """
        def within(name: str, value: float, bounds: tuple[float, float], unit: str = "") -> float:
            value = float(value)
            if not (np.isfinite(value) and bounds[0] <= value <= bounds[1]):
                raise ValueError(f"--{name} {value:g} is outside {bounds[0]:g}-{bounds[1]:g}{unit}")
            return value

        if int(cylinders) != cylinders or not 1 <= int(cylinders) <= MAX_CYLINDERS:
            raise ValueError(f"--cylinders {cylinders} is outside 1-{MAX_CYLINDERS}")
        bore = within("bore-mm", bore_mm, BORE_RANGE_MM, " mm")
        stroke = within("stroke-mm", stroke_mm, STROKE_RANGE_MM, " mm")
        conrod = stroke * CONROD_PER_STROKE if conrod_mm is None else float(conrod_mm)
        if not (np.isfinite(conrod) and 2.5 * stroke / 2.0 <= conrod <= 6.0 * stroke / 2.0):
            raise ValueError(f"--conrod-mm {conrod:g} is outside 2.5-6 crank radii ({1.25 * stroke:g}-{3.0 * stroke:g} mm "
                             f"for a {stroke:g} mm stroke)")
        cr = within("compression-ratio", compression_ratio, COMPRESSION_RATIO_RANGE)
        evo = within("evo-deg", evo_deg, EVO_RANGE_DEG, " deg")
        ivc = within("ivc-deg", ivc_deg, IVC_RANGE_DEG, " deg")
        evc = within("evc-deg", evc_deg, EVC_RANGE_DEG, " deg (after the gas-exchange TDC at 360)")
        ivo = within("ivo-deg", ivo_deg, IVO_RANGE_DEG, " deg (near the gas-exchange TDC at 360)")
        return cls(int(cylinders), bore * 1e-3, stroke * 1e-3, conrod * 1e-3, cr, FIRING_ORDERS[int(cylinders)],
                   evo, ivc, ivo, evc)

    @property
    def swept_volume_m3(self) -> float:
        return slider_crank.swept_volume_m3(self.bore_m, self.stroke_m)

    @property
    def displacement_m3(self) -> float:
        return self.cylinders * self.swept_volume_m3

    @property
    def speed_scale(self) -> float:
        """Engine speed of this engine per rpm of the cell's at the same mean piston speed (2 S n): S_cell / S.

        The programmes' speeds are the cell engine's times this (a 160 mm truck stroke runs at 0.55 of them),
        and the speed-dependent maps are read at the cell-equivalent speed n / speed_scale.
        """
        return REFERENCE.stroke_m / self.stroke_m

    @property
    def unit_size(self) -> float:
        """Unit displacement relative to the cell engine's (fuel, charge, combustion and blow-down times scale with it)."""
        return self.swept_volume_m3 / REFERENCE.swept_volume_m3

    @property
    def size(self) -> float:
        """Total displacement relative to the cell engine's (exhaust flows scale with it)."""
        return self.displacement_m3 / REFERENCE.displacement_m3

    def summary(self) -> dict:
        """The geometry in the CLI's units, for FILE.sim.json."""
        mm = lambda m: round(m * 1e3, 9)  # noqa: E731
        return {"cylinders": self.cylinders, "bore_mm": mm(self.bore_m), "stroke_mm": mm(self.stroke_m),
                "conrod_mm": mm(self.conrod_m), "compression_ratio": self.compression_ratio,
                "firing_order": "-".join(str(c) for c in self.firing_order), "evo_deg": self.evo_deg,
                "ivc_deg": self.ivc_deg, "evc_deg": self.evc_deg, "ivo_deg": self.ivo_deg,
                "displacement_l": self.displacement_m3 * 1e3, "speed_scale": self.speed_scale}

    def tdc_offsets_deg(self) -> dict[int, float]:
        """Crank angle of each cylinder's firing TDC within the 720 deg engine cycle."""
        step = 720.0 / self.cylinders
        return {cyl: i * step for i, cyl in enumerate(self.firing_order)}

    def metadata(self) -> dict[str, str]:
        return {
            "cylinders": str(self.cylinders),
            "bore_mm": f"{self.bore_m * 1e3:g}",
            "stroke_mm": f"{self.stroke_m * 1e3:g}",
            "conrod_mm": f"{self.conrod_m * 1e3:g}",
            "compression_ratio": f"{self.compression_ratio:g}",
            "firing_order": "-".join(str(c) for c in self.firing_order),
            "evo_deg": f"{self.evo_deg:g}",
            "ivc_deg": f"{self.ivc_deg:g}",
            "evc_deg": f"{self.evc_deg:g}",
            "ivo_deg": f"{self.ivo_deg:g}",
        }


REFERENCE = Geometry()  # the cell's engine: what the programmes and maps were written for


def _uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(rng.uniform(low, high))


@dataclass(frozen=True)
class RealisticAcoustics:
    """What ``--acoustics realistic`` adds to an engine's chamber (``trace.py``), as measured traces show it.

    Drawn per engine after every other constant (so those keep their values for a name); ``classic``
    recordings never read them. Frequencies are relative to the engine's (1,0) at mid-expansion for a
    reference gas (:data:`REFERENCE_GAS`): the lines that do not follow the gas are fixed in Hz.
    """

    # a structural or transducer line, excited by combustion, nearly fixed in frequency, stronger than the (1,0)
    struct_ratio: float = 2.7  # its frequency / the reference (1,0): 2.2-3.2, or 1.15-1.45 (between (1,0) and (2,0))
    struct_gain: float = 2.5  # its amplitude at mid-expansion / the cycle's typical (1,0) amplitude there, 1.5-4
    struct_drift: float = 0.01  # its relative frequency change from TDC to 150 deg aTDC, -0.03-0.03
    struct_decay_s: float = 0.015  # its damping time, 8-25 ms (the chamber's: 3.5-5.5 ms)
    # a compression-stroke line (present motored too) whose frequency moves against the gas, with the piston
    comp_ratio: float = 1.2  # its frequency at mid-stroke / the reference (1,0): 0.8-0.9 or 1.12-1.3
    comp_gain: float = 0.55  # its compression-stroke amplitude / the (1,0)'s expected window amplitude, 0.4-0.75
    comp_slope: float = 0.15  # f = f0 (1 + slope (x / S - 0.5)), x the piston distance from TDC: 0.08-0.25
    comp_expansion_share: float = 0.45  # its amplitude in the expansion / in the compression, 0.25-0.6
    # broadband acoustic noise over the (1,0) band in the compression stroke: with the compression line, the band
    # at the mirrored compression angles holds about 1/3-2/3 of the (1,0)'s expansion amplitude
    comp_noise_share: float = 0.35  # its rms / the (1,0)'s expected window amplitude, 0.25-0.5
    # an early (1,0) below Draper's (on DISTORTED_P of engines): k_eff low by early_deficit from 40 deg,
    # half of it by clean_from_deg, then a step to the true value
    early_deficit: float = 0.0  # 0 (clean), or 0.05-0.15
    clean_from_deg: float = 95.0  # 80-110
    # the (2,0) as the (1,0)'s family partner, at a bowl-shifted ratio
    mode20_freq_ratio: float = 1.56  # (2,0) / (1,0) frequency, 1.49-1.62 (a flat chamber: 1.659)
    mode20_gain: float = 0.0  # its amplitude / the (1,0)'s, 0 (absent) or 0.2-0.8
    # the (1,0) clear in a fraction of a cycle's slices only, and a factor of three cycle to cycle
    dropout_share: float = 0.4  # mean share of the window in dropouts, 0.2-0.6 (per cycle +-0.15)
    excitation_sigma: float = 0.55  # lognormal sigma of the (1,0) excitation, 0.45-0.65 (ln 3 / 2 = 0.549)
    # the indicating channel's ADC
    adc_bits: int = 14  # 12-16
    adc_full_scale_bar: float = 225.0  # 200-250: the quantisation step is full scale / 2**bits

    @property
    def adc_step_bar(self) -> float:
        return self.adc_full_scale_bar / 2.0**self.adc_bits


# the reference gas of the realistic fixed lines: gamma, R (J/kg/K), T (K) of a mid-load expansion at 115 deg
REFERENCE_GAS = (1.3, 288.0, 1150.0)
STRUCT_BETWEEN_P = 0.3  # engines whose structural line sits between the (1,0) and the (2,0)
DISTORTED_P = 0.4  # engines whose early (1,0) is below Draper's
MODE20_PARTNER_P = 0.6  # engines whose (2,0) rings with the (1,0)


def draw_realistic_acoustics(rng: np.random.Generator) -> RealisticAcoustics:
    """The realistic acoustics' constants, from the engine's generator (a fixed number of draws)."""
    u = lambda lo, hi: _uniform(rng, lo, hi)  # noqa: E731
    between = rng.random() < STRUCT_BETWEEN_P
    struct_high, struct_low = u(2.2, 3.2), u(1.15, 1.45)
    struct = dict(struct_ratio=struct_low if between else struct_high, struct_gain=u(1.5, 4.0),
                  struct_drift=u(-0.03, 0.03), struct_decay_s=u(8e-3, 25e-3))
    comp_low = rng.random() < 0.5
    comp_lo_ratio, comp_hi_ratio = u(0.8, 0.9), u(1.12, 1.3)
    comp = dict(comp_ratio=comp_lo_ratio if comp_low else comp_hi_ratio, comp_gain=u(0.4, 0.75),
                comp_slope=u(0.08, 0.25), comp_expansion_share=u(0.25, 0.6), comp_noise_share=u(0.25, 0.5))
    distorted = rng.random() < DISTORTED_P
    deficit, clean_from = u(0.05, 0.15), u(80.0, 110.0)
    partner = rng.random() < MODE20_PARTNER_P
    ratio20, gain20 = u(1.49, 1.62), u(0.2, 0.8)
    rest = dict(dropout_share=u(0.2, 0.6), excitation_sigma=u(0.45, 0.65),
                adc_bits=int(rng.integers(12, 17)), adc_full_scale_bar=u(200.0, 250.0))
    return RealisticAcoustics(**struct, **comp, early_deficit=deficit if distorted else 0.0, clean_from_deg=clean_from,
                              mode20_freq_ratio=ratio20, mode20_gain=gain20 if partner else 0.0, **rest)


@dataclass(frozen=True)
class ProbeInstallation:
    """The turbine-inlet thermocouple as installed (``exhaust.py``), and the probe sheet the cell writes of it.

    The sheet (contract 1.2, metadata ``probes``) states nominal values; the installation varies around them
    (a sheath's tolerance, a probe pushed a few mm further or less into the pipe, a boss cut to another
    length), its emissivity is nowhere written, and the wire has aged: its EMF reads ``ageing_rel`` of the
    temperature in degC off (a thermocouple drifts after hundreds of hours at exhaust temperature; IEC 60584's
    class 2 tolerance is 0.75 %). ``sheet`` None: the cell keeps no probe sheet for this engine; a key missing
    from it: not on the sheet.
    """

    diameter_mm: float = 2.2  # the sheath's outer diameter
    immersion_mm: float = 18.0  # tip to the inner pipe wall: the fin's length
    emissivity: float = 0.7  # the oxidised sheath's, for its radiation to the pipe wall
    sheath_W_per_m_K: float = 15.0  # the mineral-insulated sheath's effective conductivity
    capacity_factor: float = 1.0  # the tip's heat capacity against a solid sheath's: exposed 0.3-0.6, insulated 1.3-2
    boss_length_mm: float = 0.0  # the mounting boss outside the pipe wall, cooled by the cell (0: the sheath at the wall)
    ageing_rel: float = 0.0
    sheet: tuple[tuple[str, str], ...] | None = None  # (key, value) as the metadata record carries them


SHEATHS_MM = (1.5, 3.0, 3.0, 4.5, 6.0)  # mineral-insulated sizes; 3 mm the usual exhaust probe
JUNCTIONS = {"exposed": (0.3, 0.6), "grounded": (0.85, 1.15), "insulated": (1.3, 2.0)}
SHEATH_EMISSIVITY = {"inconel600": (0.65, 0.9), "ss316": (0.55, 0.85), "ss310": (0.6, 0.88)}  # oxidised, 600-900 K
NO_PROBE_SHEET_P = 0.25  # cells that keep no probe sheet
SHEET_KEY_MISSING_P = 0.1  # a key the sheet leaves out


def draw_probe(rng: np.random.Generator) -> ProbeInstallation:
    """An installation and its sheet (a fixed number of draws). ``pipe_id_mm`` is added by the writer, which knows
    the engine's pipes (:func:`probe_sheet`)."""
    u = lambda lo, hi: _uniform(rng, lo, hi)  # noqa: E731
    d_nom = float(SHEATHS_MM[int(rng.integers(len(SHEATHS_MM)))])
    L_nom = float(round(u(max(5.0, 4.0 * d_nom), 40.0)))
    boss_nom = float(round(u(15.0, 50.0)))
    junction = list(JUNCTIONS)[int(rng.integers(3))]
    material = list(SHEATH_EMISSIVITY)[int(rng.integers(3))]
    diameter = d_nom * (1.0 + u(-0.03, 0.03))
    immersion = max(3.0, L_nom + u(-3.0, 3.0))
    boss = max(0.0, boss_nom + u(-4.0, 4.0))
    emissivity = u(*SHEATH_EMISSIVITY[material])
    k_sheath = u(10.0, 20.0)
    capacity = u(*JUNCTIONS[junction])
    ageing = u(-0.005, 0.005)
    has_sheet = rng.random() >= NO_PROBE_SHEET_P
    missing = rng.random(6) < SHEET_KEY_MISSING_P
    items = [("turbine_inlet_sheath_mm", f"{d_nom:g}"), ("turbine_inlet_immersion_mm", f"{L_nom:g}"),
             ("turbine_inlet_junction", junction), ("turbine_inlet_sheath_material", material),
             ("turbine_inlet_boss_length_mm", f"{boss_nom:g}"), ("turbine_inlet_pipe_id_mm", "")]
    sheet = tuple(kv for kv, gone in zip(items, missing) if not gone) if has_sheet else None
    return ProbeInstallation(diameter, immersion, emissivity, k_sheath, capacity, boss, ageing, sheet)


def probe_sheet(probe: ProbeInstallation, pipe_id_mm: float, runner_sheath_mm: float) -> dict[str, str] | None:
    """The metadata record ``probes`` as the cell writes it (None: no sheet), with the pipe's nominal bore."""
    if probe.sheet is None:
        return None
    out = {k: (f"{round(pipe_id_mm):g}" if k == "turbine_inlet_pipe_id_mm" else v) for k, v in probe.sheet}
    out.update(runner_sheath_mm=f"{round(runner_sheath_mm * 2) / 2:g}", runner_junction="grounded")
    return out


@dataclass(frozen=True)
class Hidden:
    """Hidden constants of one simulated engine and its instrumentation (SI units)."""

    # Acoustics: effective Bessel constant of the (1,0) mode far from TDC (real: about 2.2),
    # its bowl departure near TDC, k_b(x) = k_eff (1 + bowl * exp(-x / (bowl_x_per_bore D)) + slope (x / S - 0.5)),
    # with x the piston distance from TDC and D the bore.
    k_eff: float  # 1.95-2.45: from a shallow bowl to a deep one
    bowl_shift: float  # relative rise at TDC, 0.15-0.45 (0.25-0.40 in the first 40 deg on the real traces)
    bowl_x_per_bore: float  # decay length of the bowl departure, in bores
    k_slope: float
    acoustic_decay_s: float  # damping time of the chamber modes
    mode20_ratio: float  # amplitude of (2,0) relative to (1,0): 0.2-0.4, or 1.2-2.0 when mode20_dominant
    mode01_ratio: float
    poor_excitation_share: float  # share of cycles where combustion barely excites the mode
    excitation_bar_per_bar_deg: float  # (1,0) amplitude per unit of peak premixed pressure-rise rate
    mount_line_Hz: float  # fixed non-acoustic line (sensor passage / mount) in every stroke, 5-14 kHz
    mount_line_bar: float  # 0: the engine has none
    noise_band_Hz: float  # centre of the instrument noise band, 12-25 kHz
    noise_band_bar: float  # 0: the instrument has none
    sensor_noise_bar: float
    offset_bar: tuple[float, ...]  # charge-amplifier offset per cylinder
    offset_walk_bar: float  # per-cycle random walk of the offset
    gain: tuple[float, ...]  # pressure transducer sensitivity error per cylinder
    # Combustion and gas exchange
    injector_bias: tuple[float, ...]  # relative fuel-quantity error per cylinder
    ve_scale: float  # volumetric-efficiency level
    ve_speed_peak_rpm: float
    indicated_efficiency: float
    woschni_scale: float
    ignition_delay_ms: float  # at 60 bar, 900 K
    # Exhaust (``exhaust.py``: ports, runners and collector as pipes with distributed steel walls, a cold-started
    # turbine housing, a Nusselt heat transfer of the pulsating flow; not the estimator's eq. 9-13), SI units
    # unless named: lengths and wall thicknesses scale with the engine (``exhaust.py``).
    port_wall_above_coolant_K: float  # the water-cooled port's wall over the coolant
    runner_wall_mm: float
    collector_wall_mm: float
    outer_h_W_per_m2_K: float  # natural convection from the manifold's outside to the cell
    pulsation_gain: float  # Nusselt enhancement of the pulsating flow at unit pulse strength and Womersley 10
    port_length_m: float
    structure_kg: float  # turbine housing and flange, cast steel
    runner_tc_diameter_mm: float  # the runner thermocouples' sheath (the turbine inlet's: ``probe``)
    tc_emissivity: float  # the runner sheaths', for their radiation to the runner wall
    tc_immersion_mm: float  # the runner sheaths' length in the flow (conduction to the runner wall)
    tc_noise_K: float
    maf_gain: float  # hot-film relative error
    maf_lag_s: float
    maf_noise: float  # relative
    lambda_tau_s: float
    lambda_bias: float
    p_int_bias_kPa: float
    intake_temp_tau_s: float
    # Exhaust constants drawn after everything else (so the constants above keep their values for a name)
    wall_emissivity: float = 0.75  # oxidised cast steel, to the cell
    nusselt_scale: float = 1.0  # the pipes' roughness and bends on Dittus-Boelter
    tc_sheath_W_per_m_K: float = 15.0  # the mineral-insulated sheath's effective conductivity
    # Acoustics that differ from engine to engine (drawn after everything above, which keeps its values):
    # a second mount or sensor-passage line (0 bar: none), and a (2,0) mode stronger than the (1,0) all
    # through the expansion (as on the large-bore genset of the method notes).
    mount_line2_Hz: float = 0.0
    mount_line2_bar: float = 0.0
    mode20_dominant: bool = False
    # ``--acoustics realistic`` (drawn after everything above)
    realistic: RealisticAcoustics = field(default_factory=RealisticAcoustics)
    # the turbine-inlet probe as installed and its sheet (drawn after everything above)
    probe: ProbeInstallation = field(default_factory=ProbeInstallation)
    # the gas exchange's heat transfer over Woschni's (C1 = 6.18): his constant came from one engine's measurements,
    # and measured blow-down heat fluxes differ from engine to engine by tens of percent (drawn after the probe)
    gas_exchange_heat_scale: float = 1.0


def engine_seed(name: str) -> int:
    """A stable 128-bit seed from the engine name (sha256; not Python's salted hash)."""
    return int.from_bytes(hashlib.sha256(f"resotherm-engine:{name}".encode()).digest()[:16], "little")


@dataclass(frozen=True)
class Engine:
    """A simulated engine: its name, public geometry and (derived from the name) hidden constants.

    ``hidden_override`` replaces the derived constants, for closed-form checks in tests.
    """

    name: str
    geometry: Geometry = field(default_factory=Geometry)
    hidden_override: Hidden | None = None

    @property
    def hidden(self) -> Hidden:
        if self.hidden_override is not None:
            return self.hidden_override
        return hidden_constants(self.name)


FIRST_PER_CYLINDER_DRAWS = 4  # the cell's count: its engines kept their constants when 1-6 cylinders came
MOUNT_LINE_COUNT_P = (0.2, 0.55, 0.25)  # engines with no, one, two mount / sensor-passage lines
NO_NOISE_BAND_P = 0.25  # instruments without a noise band
MODE20_DOMINANT_P = 0.25  # chambers whose (2,0) mode rings harder than their (1,0)


@functools.cache
def hidden_constants(name: str) -> Hidden:
    """Draw the hidden constants of engine ``name`` (deterministic in the name alone; per-cylinder
    constants for the most cylinders the simulator makes, :data:`MAX_CYLINDERS`)."""
    rng = np.random.default_rng(engine_seed(name))
    u = lambda lo, hi: _uniform(rng, lo, hi)  # noqa: E731
    first = FIRST_PER_CYLINDER_DRAWS  # per-cylinder constants of cylinders 1-4 here, of 5-6 at the end
    drawn = dict(
        k_eff=u(1.95, 2.45),
        bowl_shift=u(0.15, 0.45),
        bowl_x_per_bore=u(0.054, 0.095),  # 4-7 mm on the cell's 73.5 mm bore
        k_slope=u(-0.04, 0.04),
        acoustic_decay_s=u(3.5e-3, 5.5e-3),
        mode20_ratio=u(0.2, 0.4),
        mode01_ratio=u(0.08, 0.2),
        poor_excitation_share=u(0.12, 0.22),
        excitation_bar_per_bar_deg=u(0.25, 0.45),
        mount_line_Hz=u(5000.0, 14000.0),
        mount_line_bar=u(0.012, 0.03),
        noise_band_Hz=u(12000.0, 25000.0),
        noise_band_bar=u(0.015, 0.035),
        sensor_noise_bar=u(0.004, 0.008),
        offset_bar=list(rng.uniform(-0.6, 0.6, first)),
        offset_walk_bar=u(0.005, 0.015),
        gain=list(1.0 + rng.uniform(-0.01, 0.01, first)),
        injector_bias=list(rng.normal(0.0, 0.02, first)),
        ve_scale=u(0.86, 0.93),
        ve_speed_peak_rpm=u(2000.0, 2600.0),
        indicated_efficiency=u(0.42, 0.46),
        woschni_scale=u(0.85, 1.25),
        ignition_delay_ms=u(0.35, 0.55),
        port_wall_above_coolant_K=u(25.0, 60.0),
        runner_wall_mm=u(3.0, 5.0),
        collector_wall_mm=u(4.0, 6.5),
        outer_h_W_per_m2_K=u(7.0, 14.0),
        pulsation_gain=u(0.5, 1.2),
        port_length_m=u(0.06, 0.10),
        structure_kg=u(4.0, 8.0),
        tc_diameter_mm=u(1.8, 2.6),  # no longer used (the probe's diameter is drawn last): drawn to keep the sequence
        runner_tc_diameter_mm=u(1.2, 1.6),
        tc_noise_K=u(0.3, 0.8),
        maf_gain=u(-0.05, 0.05),
        maf_lag_s=u(0.02, 0.06),
        maf_noise=u(0.005, 0.015),
        lambda_tau_s=u(0.11, 0.14),
        lambda_bias=u(-0.01, 0.01),
        p_int_bias_kPa=u(-1.0, 1.0),
        intake_temp_tau_s=u(4.0, 8.0),
        tc_emissivity=u(0.55, 0.85),
        tc_immersion_mm=u(12.0, 25.0),
    )
    # drawn last, so that every constant above keeps its value for a name whatever the engine
    extra = MAX_CYLINDERS - first
    drawn["offset_bar"] += list(rng.uniform(-0.6, 0.6, extra))
    drawn["gain"] += list(1.0 + rng.uniform(-0.01, 0.01, extra))
    drawn["injector_bias"] += list(rng.normal(0.0, 0.02, extra))
    lines = int(np.searchsorted(np.cumsum(MOUNT_LINE_COUNT_P), rng.random(), side="right"))  # 0, 1 or 2 lines
    line2_Hz, line2_bar = u(5000.0, 14000.0), u(0.008, 0.025)
    has_band = rng.random() >= NO_NOISE_BAND_P
    dominant = rng.random() < MODE20_DOMINANT_P
    ratio20_strong = u(1.2, 2.0)
    drawn.update(wall_emissivity=u(0.6, 0.85), nusselt_scale=u(0.85, 1.2), tc_sheath_W_per_m_K=u(10.0, 20.0))
    drawn.update(
        offset_bar=tuple(float(v) for v in drawn["offset_bar"]), gain=tuple(float(v) for v in drawn["gain"]),
        injector_bias=tuple(float(v) for v in drawn["injector_bias"]),
        mount_line_bar=drawn["mount_line_bar"] if lines >= 1 else 0.0,
        mount_line2_Hz=line2_Hz, mount_line2_bar=line2_bar if lines == 2 else 0.0,
        noise_band_bar=drawn["noise_band_bar"] if has_band else 0.0,
        mode20_dominant=bool(dominant), mode20_ratio=ratio20_strong if dominant else drawn["mode20_ratio"],
    )
    drawn["realistic"] = draw_realistic_acoustics(rng)  # drawn last: every constant above keeps its value
    drawn["probe"] = draw_probe(rng)  # after that
    drawn["gas_exchange_heat_scale"] = float(np.exp(rng.uniform(np.log(0.75), np.log(1.35))))  # and after that
    drawn.pop("tc_diameter_mm")
    return Hidden(**drawn)
