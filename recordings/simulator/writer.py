"""Write a simulated test-cell recording: MCAP per the contract, plus the ground truth.

Streaming in time segments: each segment's cycles are solved (``cycle.py``), their traces
synthesised (``trace.py``), the exhaust model advanced (``exhaust.py``), the CAN frames
of that time span encoded (``can.py``) and every message written in log-time order.
Memory stays bounded whatever the duration; the physics of a segment may run in a
worker process (``jobs``), with a random stream per segment so that the file is
byte-identical for any number of workers.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import json
import os
import struct
import tempfile
from collections import deque
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np
import polars as pl
from mcap.writer import CompressionType, Writer
from scipy.signal import lfilter

from resotherm.ingest import contract

from . import can, programme
from .cycle import CycleInputs, solve_cycles
from .engine import Engine, Geometry, probe_sheet
from .exhaust import ExhaustState, exhaust_segment
from .exhaust import layout as exhaust_layout
from .faults import BASELINE_SPIKE_RATE, FaultSet, parse_faults
from .plant import friction_mep_bar, simulate_plant
from .sensors import KELVIN, LAMBDA_WARMUP_S, displacement_torque_Nm, grid_index, grid_signals
from .timeline import Blocks, block_timeline
from .trace import ACOUSTICS, TRUTH_ANGLES_DEG, TraceLayout, synthesize

RESOLUTION_RANGE_DEG = (0.1, 0.5)  # what the cell's indicating system records

LIBRARY = "resotherm-simulator/1"  # not the package version: samples stay byte-identical across releases
SEGMENT_S = 4.0
PHYSICS_BATCH = 128
TRUTH_SERIES_EVERY = 10  # 100 Hz grid -> 10 Hz truth series
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
UNKNOWN_IDS = (0x7DF, 0x18F, 0x6A0)
RUNNER_THERMOCOUPLES = 4  # RunnerTemp1..4 in the DBC
CYCLIC_FUEL = 0.012  # relative shot-to-shot fuel scatter
CYCLIC_CHARGE = 0.004  # relative cycle-to-cycle trapped-charge scatter
CYCLIC_SOI_DEG = 0.3
CELL_ID = "TC01"
DEFAULT_ENGINE = "cell-A"
DEFAULT_STARTED_AT = "2026-03-02T20:00:00Z"


def _random_walk(steps: np.ndarray, decay: float, x0: float) -> np.ndarray:
    """x[k] = decay x[k-1] + steps[k] with x[-1] = x0 (``scipy.signal.lfilter``: a constant coefficient)."""
    if steps.size == 0:
        return np.zeros(0)
    return lfilter([1.0], [1.0, -decay], steps, zi=[decay * x0])[0]


@dataclass
class SimulationOptions:
    test: str
    out: Path
    seed: int = 0
    engine: str = DEFAULT_ENGINE
    egr_mode: str = "nominal"
    duration_s: float | None = None
    start_s: float = 0.0
    points: int | None = None
    window_s: float | None = None
    settle_s: float | None = None
    compression: str = "zstd"
    faults: tuple[str, ...] = ()
    speed_rpm: float | None = None  # free: None is 2000 rpm at the cell engine's mean piston speed
    bmep_bar: float = 8.0
    started_at: str = DEFAULT_STARTED_AT
    can: bool = True
    lab_meters: bool | None = None  # 0x304 TC_AirFuel (contract 1.1); None: on for steady and steps, off for wltp and free
    # the engine (the 'engine' metadata) and the indicating resolution; defaults: the cell's engine
    cylinders: int = 4
    bore_mm: float = 73.5
    stroke_mm: float = 88.3
    conrod_mm: float | None = None  # None: the cell's conrod-to-stroke ratio, 140.5 / 88.3
    compression_ratio: float = 17.0
    evo_deg: float = 150.0
    ivc_deg: float = -150.0
    evc_deg: float = 365.0
    ivo_deg: float = 355.0
    resolution_deg: float = 0.1
    acoustics: str = "classic"  # the chamber's acoustics (trace.py): classic, or realistic as measured traces are
    jobs: int = 1
    chunk_size: int = 1 << 20
    progress: Callable[[float], None] | None = field(default=None, repr=False)


def truth_paths(out: Path) -> dict[str, Path]:
    stem = out.with_suffix("")
    return {
        "truth": stem.with_name(stem.name + ".truth.parquet"),
        "series": stem.with_name(stem.name + ".truth-series.parquet"),
        "sim": stem.with_name(stem.name + ".sim.json"),
    }


def _seed(seed: int, *tags: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(seed) >> 32, *tags])


def _parse_time_ns(iso: str) -> int:
    dt = datetime.fromisoformat(iso.replace("Z", "+00:00"))
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return int(round(dt.timestamp())) * 1_000_000_000


# ---------------------------------------------------------------- physics of one segment
def _segment_physics(task: dict) -> dict:
    """Solve and synthesise the blocks of one segment (runs in a worker process)."""
    engine = Engine(task["engine"], task["geometry"])
    rng = np.random.default_rng(_seed(task["seed"], 0xC7C1E, task["segment"]))
    x = task["inputs"]
    B = x["speed_rpm"].size
    layout = task["layout"]
    results: dict[str, list] = {}
    for lo in range(0, B, PHYSICS_BATCH):
        sl = slice(lo, min(B, lo + PHYSICS_BATCH))
        inputs = CycleInputs(**{k: v[sl] for k, v in x.items()})
        sol = solve_cycles(engine, inputs, cylinder=task["cylinder"][sl])  # the residual: each cylinder's previous cycle
        trace, extras = synthesize(engine, sol, inputs.speed_rpm, task["cylinder"][sl], task["offset_bar"][sl], rng,
                                   layout, task["spike_rate"], task["noise_seed"], task["acoustics"])
        part = {
            "pressure": trace,
            "mass_true_kg": sol.mass_trapped_kg, "t_evo_true_K": sol.T_evo_K, "r_evo_J_per_kg_K": sol.R_evo_J_per_kg_K, "t_exh_cyl_true_K": sol.T_exh_cyl_K,
            "t_exh_massavg_true_K": sol.T_exh_massavg_K, "mass_exhausted_kg": sol.mass_exhausted_kg,
            "mass_air_kg": sol.mass_air_kg, "mass_egr_kg": sol.mass_egr_kg, "mass_residual_kg": sol.mass_residual_kg,
            "t_residual_true_K": sol.T_residual_K,
            "mass_fuel_kg": sol.mass_fuel_kg, "lambda": sol.lambda_, "imep_Pa": sol.imep_Pa, "soc_deg": sol.soc_deg,
            "excitation_bar": extras.excitation_bar, "amplitude_window_bar": extras.amplitude_window_bar,
            "poorly_excited": extras.poorly_excited, "spikes": extras.spikes, "f10_mid_Hz": extras.f10_mid_Hz,
            **{f"f10_{a:g}deg_Hz": extras.f10_at_Hz[:, i] for i, a in enumerate(TRUTH_ANGLES_DEG)},
        }
        for k, v in part.items():
            results.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in results.items()} if results else {}


class _InlineExecutor:
    def submit(self, fn, *args):
        f = cf.Future()
        f.set_result(fn(*args))
        return f

    def shutdown(self, wait=True, cancel_futures=False):
        pass


# ---------------------------------------------------------------- CAN schedule
@dataclass
class CanSchedule:
    times_s: dict[int, np.ndarray]  # per id, every frame the ECU/DAQ sent (true time)
    keep: dict[int, np.ndarray]  # False where a fault dropped the frame
    counters: dict[int, np.ndarray]
    gaps: list[tuple[float, float, list[int]]]


def _can_schedule(duration_s: float, rng: np.random.Generator, faults: FaultSet, optional_ids=()) -> CanSchedule:
    times, keep, counters = {}, {}, {}
    for fid, period in contract.CAN_PERIOD_S.items():
        if fid in contract.OPTIONAL_CAN_IDS and fid not in optional_ids:
            continue  # this cell lacks the equipment (0x304: laboratory flow meters)
        phase = rng.uniform(0.0005, period)
        n = max(0, int(np.floor((duration_s - phase) / period)) + 1)
        k = np.arange(n)
        jitter = np.clip(rng.normal(0.0, 40e-6, n), -0.2 * period, 0.2 * period)
        t = phase + k * period + jitter
        t = t[(t >= 0.0) & (t < duration_s)]
        times[fid] = t
        keep[fid] = np.ones(t.size, dtype=bool)
        counters[fid] = np.arange(t.size) % 16
    gaps = []
    if "can-gap" in faults:
        for _ in range(int(faults.value("can-gap"))):
            t0 = rng.uniform(0.1, 0.9) * duration_s
            length = rng.uniform(0.25, 1.5)
            bus = int(rng.integers(0, 2))
            ids = [fid for fid in times if can.bus_of(fid) == bus]
            gaps.append((float(t0), float(t0 + length), ids))
            for fid in ids:
                keep[fid] &= ~((times[fid] >= t0) & (times[fid] < t0 + length))
        # and a few isolated losses on every id
        for fid in times:
            keep[fid] &= rng.random(times[fid].size) >= 2e-4
    return CanSchedule(times, keep, counters, gaps)


# ---------------------------------------------------------------- the recording
TRUTH_FROM_PHYSICS = ("mass_true_kg", "t_evo_true_K", "r_evo_J_per_kg_K", "t_exh_cyl_true_K", "t_exh_massavg_true_K",
                      "mass_exhausted_kg", "mass_air_kg", "mass_egr_kg", "mass_residual_kg", "t_residual_true_K",
                      "mass_fuel_kg", "lambda", "soc_deg", "excitation_bar", "amplitude_window_bar", "poorly_excited", "spikes",
                      "f10_mid_Hz", *(f"f10_{a:g}deg_Hz" for a in TRUTH_ANGLES_DEG))
SERIES_FROM_EXHAUST = ("t_turbine_true_K", "t_turbine_thermocouple_K", "mdot_exh_true_kg_s", "t_exp_true_K",
                       "t_wall2_true_K", "t_st_true_K", "t_housing_true_K", "t_probe_wall_true_K")
PRESSURE, CAN, AUTOMATION = 0, 1, 2  # message kinds, in this order at equal times


def _validate(opt: SimulationOptions) -> None:
    if opt.test not in contract.TEST_TYPES:
        raise ValueError(f"unknown test {opt.test!r}: expected one of {', '.join(contract.TEST_TYPES)}")
    if opt.egr_mode not in contract.EGR_MODES:
        raise ValueError(f"unknown EGR mode {opt.egr_mode!r}: expected closed or nominal")
    if opt.compression not in COMPRESSION:
        raise ValueError(f"unknown compression {opt.compression!r}: expected zstd, lz4 or none")
    if opt.start_s < 0:
        raise ValueError("--start-s must not be negative")
    if opt.acoustics not in ACOUSTICS:
        raise ValueError(f"unknown acoustics {opt.acoustics!r}: expected {' or '.join(ACOUSTICS)}")
    res = float(opt.resolution_deg)
    lo, hi = RESOLUTION_RANGE_DEG
    if not (np.isfinite(res) and lo - 1e-12 <= res <= hi + 1e-12):
        raise ValueError(f"--resolution-deg {res:g} is outside {lo:g}-{hi:g}")
    if abs(720.0 / res - round(720.0 / res)) > 1e-6:
        raise ValueError(f"--resolution-deg {res:g} does not divide the 720 deg block into whole samples")


def engine_geometry(opt: SimulationOptions) -> Geometry:
    """The engine of the options (``ValueError`` names an option out of range)."""
    geometry = Geometry.build(cylinders=opt.cylinders, bore_mm=opt.bore_mm, stroke_mm=opt.stroke_mm,
                              conrod_mm=opt.conrod_mm, compression_ratio=opt.compression_ratio, evo_deg=opt.evo_deg,
                              ivc_deg=opt.ivc_deg, evc_deg=opt.evc_deg, ivo_deg=opt.ivo_deg)
    return geometry


@dataclass
class _Clock:
    """The logger's clock: ns since the epoch for a true time (s since the programme start)."""

    t0_ns: int
    rec0: float  # when the logger started recording
    step_at: float | None = None
    step_s: float = 0.0

    def ns(self, t_true) -> np.ndarray:
        t = np.asarray(t_true, dtype=float)
        if self.step_at is not None:
            t = t + self.step_s * (t >= self.step_at)
        return self.t0_ns + np.round((t - self.rec0) * 1e9).astype(np.int64)


class _Recording:
    """Everything drawn before streaming, then the per-segment work of :func:`simulate`."""

    def __init__(self, opt: SimulationOptions):
        _validate(opt)
        self.opt = opt
        self.faults = faults = parse_faults(opt.faults)
        self.engine = engine = Engine(opt.engine, engine_geometry(opt))
        g, h = engine.geometry, engine.hidden
        self.layout = TraceLayout.for_resolution(opt.resolution_deg)
        streams = [np.random.default_rng(s) for s in _seed(opt.seed, 0x5EED).spawn(6)]
        rng_plant, rng_blocks, rng_signals, self.rng_exhaust, rng_can, self.rng_faults = streams

        self.rec0 = rec0 = float(opt.start_s)  # the engine runs from 0; the logger records from rec0
        total = None if opt.duration_s is None else rec0 + opt.duration_s
        self.prog = prog = programme.build(opt.test, egr_mode=opt.egr_mode, duration_s=total, points=opt.points,
                                           window_s=opt.window_s, settle_s=opt.settle_s, speed_rpm=opt.speed_rpm,
                                           bmep_bar=opt.bmep_bar, speed_scale=g.speed_scale)
        self.duration = duration = prog.duration_s
        if prog.t_s.size < 2 or duration - rec0 < 0.1:
            raise ValueError("the recording would be empty: give a longer --duration-s or a smaller --start-s")
        span = duration - rec0
        self.plant = plant = simulate_plant(engine, prog, opt.egr_mode, rng_plant)
        self.blocks = blocks = block_timeline(engine, plant)
        nb = len(blocks)
        self.grid = grid_signals(engine, plant, rng_signals, prog.cold_start)
        self.fmep = friction_mep_bar(plant.speed_rpm, g.speed_scale)

        # ---- per-block draws made up front (state that crosses segments)
        self.misfire_share = faults.value("misfire") if "misfire" in faults else 0.0
        self.misfire = rng_blocks.random(nb) < self.misfire_share if self.misfire_share < 1.0 else np.ones(nb, dtype=bool)
        self.offsets = np.empty(nb)
        for c in range(1, g.cylinders + 1):
            sel = blocks.cylinder == c
            walk = rng_blocks.normal(0.0, h.offset_walk_bar, sel.sum())
            self.offsets[sel] = h.offset_bar[c - 1] + _random_walk(walk, 0.995, rng_blocks.normal(0.0, 0.1))
        self.counter0 = int(rng_blocks.integers(1_000, 2_000_000))
        recorded = blocks.t_start_s >= rec0
        # the truth numbers each cylinder's recorded cycles from 0 (cycles.parquet does the same)
        self.first_cycle = np.array([int(blocks.cycle[recorded & (blocks.cylinder == c)].min())
                                     if np.any(recorded & (blocks.cylinder == c)) else 0
                                     for c in range(1, g.cylinders + 1)])
        # cycle-to-cycle variability: shot-to-shot fuel, charge (manifold pulsation), timing
        self.jitter_fuel = 1.0 + CYCLIC_FUEL * rng_blocks.standard_normal(nb)
        self.jitter_charge = 1.0 + CYCLIC_CHARGE * rng_blocks.standard_normal(nb)
        self.jitter_soi = CYCLIC_SOI_DEG * rng_blocks.standard_normal(nb)
        self.spike_rate = faults.value("spikes") if "spikes" in faults else BASELINE_SPIKE_RATE
        self.noise_seed = int(_seed(opt.seed, 0xA015E).generate_state(1)[0])

        # ---- faults on slow signals and on the logger
        self.record: dict = {"faults": faults.names}
        self.tc_drift = np.zeros(plant.t_s.size)
        rng_f = self.rng_faults
        if "thermocouple-drift" in faults:
            onset = rec0 + float(rng_f.uniform(0.3, 0.45) * span)
            rate = faults.value("thermocouple-drift")
            self.tc_drift = np.clip((plant.t_s - onset) * rate, 0.0, 60.0)
            self.record["thermocouple_drift"] = {"onset_s": onset - rec0, "rate_K_per_s": rate, "max_K": 60.0}
        if "lambda-fault" in faults:
            # the fault strikes a warm sensor: after its warm-up, within the recording
            warm_up = LAMBDA_WARMUP_S if prog.cold_start else 0.0
            t0 = max(rec0 + float(rng_f.uniform(0.3, 0.6) * span), min(warm_up + 1.0, duration - 0.5))
            t1 = min(duration, t0 + faults.value("lambda-fault") * span)
            bad = (plant.t_s >= t0) & (plant.t_s < t1)
            self.grid["SensorStatus"] = np.where(bad, 2.0, self.grid["SensorStatus"])
            stuck = self.grid["Lambda"][np.argmax(bad)] if bad.any() else 0.0
            self.grid["Lambda"] = np.where(bad, stuck, self.grid["Lambda"])
            self.record["lambda_fault"] = {"start_s": t0 - rec0, "end_s": t1 - rec0, "stuck_value": float(stuck)}
        from .sensors import lab_meter_signals, lab_meters_default

        self.lab_meters = opt.can and (lab_meters_default(opt.test) if opt.lab_meters is None else bool(opt.lab_meters))
        if self.lab_meters:  # 0x304 TC_AirFuel, its own random stream: every other signal stays as without the meters
            self.grid.update(lab_meter_signals(engine, plant, np.random.default_rng(_seed(opt.seed, 0x304))))
        self.record["lab_meters"] = self.lab_meters
        self.schedule = (_can_schedule(duration, rng_can, faults, (0x304,) if self.lab_meters else ())
                         if opt.can else None)
        self.unknown: dict[int, np.ndarray] = {}
        if opt.can and "unknown-can-id" in faults:
            rate = faults.value("unknown-can-id")
            for fid in UNKNOWN_IDS:
                n = int(rng_f.poisson(rate / len(UNKNOWN_IDS) * span))
                self.unknown[fid] = np.sort(rng_f.uniform(rec0, duration, n))
            self.record["unknown_can_id"] = {"frames": {f"0x{fid:X}": int(v.size) for fid, v in self.unknown.items()}}
        self.clock = _Clock(_parse_time_ns(opt.started_at), rec0)
        if "clock-step" in faults:
            self.clock.step_at = rec0 + float(rng_f.uniform(0.35, 0.65) * span)
            self.clock.step_s = faults.value("clock-step")
        firsts = list(blocks.t_start_s[recorded][:1])
        if self.schedule is not None:
            firsts += [t[t >= rec0][0] for t in self.schedule.times_s.values() if np.any(t >= rec0)]
        firsts += [t for t, _ in prog.events if t >= rec0][:1]
        self.first_ns = int(self.clock.ns(min(firsts) if firsts else rec0))
        if self.clock.step_at is not None:
            self.record["clock_step"] = {"t_s": self.clock.step_at - rec0, "step_s": self.clock.step_s,
                                         "log_time_ns": int(self.clock.ns(self.clock.step_at))}

        # ---- streaming state
        self.edges = np.arange(0.0, duration + SEGMENT_S, SEGMENT_S)
        self.seg_blocks = np.searchsorted(blocks.t_start_s, self.edges)
        self.exhaust = ExhaustState(g.cylinders, warm_start=not prog.cold_start)
        self.pending = {k: np.zeros(0) for k in ("t_s", "cylinder", "T_exh_K", "mass_kg", "imep_Pa", "lambda")}
        self.truth: dict[str, list] = {}
        self.series: dict[str, list] = {}
        self.counts = {"pressure": 0, "can": 0, "automation": 0}
        sent_ids = self.schedule.times_s if self.schedule is not None else contract.CAN_PERIOD_S  # the ids this cell sends
        self.can_sent = {fid: 0 for fid in sent_ids}
        self.can_dropped = {fid: 0 for fid in sent_ids}
        classes = contract.contract_message_classes()
        self.Pressure, self.Frame = classes[contract.PRESSURE_SCHEMA], classes[contract.CAN_SCHEMA]

    @property
    def n_segments(self) -> int:
        return len(self.edges) - 1

    def physics_task(self, i: int) -> dict:
        """The inputs of segment ``i``'s cycles, for :func:`_segment_physics` (picklable)."""
        sl = slice(self.seg_blocks[i], self.seg_blocks[i + 1])
        b, plant, h = self.blocks.take(sl), self.plant, self.engine.hidden
        idx = b.grid_index
        load = np.clip(plant.bmep_demand_bar[idx], 0.0, None)
        inputs = {
            "speed_rpm": 120.0 / b.duration_s,
            "p_int_Pa": plant.p_int_Pa[idx] * self.jitter_charge[sl], "T_int_K": plant.T_int_K[idx],
            "egr_fraction": plant.egr_fraction[idx],
            "fuel_kg": plant.fuel_demand_kg[idx] * (1.0 + np.asarray(h.injector_bias)[b.cylinder - 1]) * self.jitter_fuel[sl],
            "soi_deg": plant.soi_deg[idx] + self.jitter_soi[sl], "p_rail_Pa": plant.p_rail_Pa[idx],
            "p_exh_Pa": plant.p_exh_Pa[idx],
            "T_wall_K": plant.T_coolant_K[idx] + 60.0 + 4.0 * load,
            "misfire": self.misfire[sl],
        }
        return {"engine": self.opt.engine, "geometry": self.engine.geometry, "layout": self.layout,
                "seed": self.opt.seed, "segment": i, "inputs": inputs, "cylinder": b.cylinder,
                "offset_bar": self.offsets[sl], "spike_rate": self.spike_rate, "noise_seed": self.noise_seed,
                "acoustics": self.opt.acoustics}

    def segment_messages(self, i: int, phys: dict, channels: dict[int, int]) -> list[tuple[float, int, int, bytes, int]]:
        """All messages of segment ``i`` as (true time, kind, channel, payload, log time), and its truth rows."""
        T0, T1 = self.edges[i], self.edges[i + 1]
        first = self.seg_blocks[i]
        b = self.blocks.take(slice(first, self.seg_blocks[i + 1]))
        messages = self._pressure(b, first, phys, channels[PRESSURE])
        exh, i0, i1 = self._exhaust(b, phys, T0, T1)
        if self.schedule is not None:
            messages += self._can(exh, T0, T1, i0, i1, channels[CAN])
        if AUTOMATION in channels:
            messages += [(float(t), AUTOMATION, channels[AUTOMATION], json.dumps(ev, separators=(",", ":")).encode(),
                          int(self.clock.ns(t))) for t, ev in self.prog.events if T0 <= t < T1 and t >= self.rec0]
        return messages

    def _pressure(self, b: Blocks, first: int, phys: dict, channel: int) -> list:
        rec = np.flatnonzero(b.t_start_s >= self.rec0)  # blocks before the logger started are not written
        if rec.size == 0:
            return []
        br = b.take(rec)
        starts_ns = self.clock.ns(br.t_start_s)
        counters = self.counter0 + br.cycle
        messages = []
        for j, src in enumerate(rec):
            msg = self.Pressure(cylinder=int(br.cylinder[j]), cycle=int(counters[j]),
                                start_angle_deg=self.layout.start_angle_deg, resolution_deg=self.layout.resolution_deg,
                                duration_s=float(br.duration_s[j]),
                                samples=phys["pressure"][src].astype("<f4").tobytes(), pegged=False)
            messages.append((float(br.t_start_s[j]), PRESSURE, channel, msg.SerializeToString(), int(starts_ns[j])))
        rows = {k: phys[k][rec] for k in TRUTH_FROM_PHYSICS}
        sel = first + rec
        rows.update({
            "imep_bar": phys["imep_Pa"][rec] * 1e-5, "cylinder": br.cylinder,
            "cycle": br.cycle - self.first_cycle[br.cylinder - 1], "cycle_counter": counters,
            "t_s": (starts_ns - self.first_ns) * 1e-9, "t_true_s": br.t_start_s - self.rec0,
            "speed_rpm": 120.0 / br.duration_s, "misfire": self.misfire[sel], "offset_bar": self.offsets[sel],
            "egr_fraction": self.plant.egr_fraction[br.grid_index], "p_int_bar": self.plant.p_int_Pa[br.grid_index] * 1e-5,
        })
        for k, v in rows.items():
            self.truth.setdefault(k, []).append(v)
        return messages

    def _exhaust(self, b: Blocks, phys: dict, T0: float, T1: float):
        """Advance the exhaust truth over [T0, T1) with the cycles whose gas has reached the runner."""
        if len(b):
            new = {"t_s": b.t_exhaust_s, "cylinder": b.cylinder.astype(float), "T_exh_K": phys["t_exh_massavg_true_K"],
                   "mass_kg": phys["mass_exhausted_kg"], "imep_Pa": phys["imep_Pa"], "lambda": phys["lambda"]}
            self.pending = {k: np.concatenate([self.pending[k], new[k]]) for k in self.pending}
        due = self.pending["t_s"] < T1
        events = {k: v[due] for k, v in self.pending.items()}
        self.pending = {k: v[~due] for k, v in self.pending.items()}
        plant = self.plant
        i0, i1 = np.searchsorted(plant.t_s, [T0, T1])
        gs = slice(i0, i1)
        exh = exhaust_segment(self.engine, self.exhaust, plant.t_s[gs], plant.speed_rpm[gs], plant.T_coolant_K[gs],
                              plant.T_ambient_K[gs], self.fmep[gs], {**events, "cylinder": events["cylinder"].astype(int)},
                              self.rng_exhaust, self.tc_drift[gs])
        every = np.arange(i0, i1)
        keep = (every % TRUTH_SERIES_EVERY == 0) & (plant.t_s[every] >= self.rec0)
        t = plant.t_s[every[keep]]
        rows = {"t_s": (self.clock.ns(t) - self.first_ns) * 1e-9, **{k: exh[k][keep] for k in SERIES_FROM_EXHAUST},
                "t_true_s": t - self.rec0, "speed_rpm": plant.speed_rpm[every[keep]]}
        for k, v in rows.items():
            self.series.setdefault(k, []).append(v)
        return exh, i0, i1

    def _can(self, exh: dict, T0: float, T1: float, i0: int, i1: int, channel: int) -> list:
        g = self.engine.geometry
        local = {  # the signals that depend on the cycle-resolved exhaust
            "TurbineInletTemp": exh["t_turbine_measured_K"] - KELVIN,
            "BrakeTorque": displacement_torque_Nm(exh["bmep_actual_bar"], g.displacement_m3),
            # the DBC has RunnerTemp1..4: cylinders 5 and 6 have no runner thermocouple on the bus, and the
            # channels of missing cylinders read the cell air (an unused thermocouple lying in the cell)
            **{f"RunnerTemp{c + 1}": (exh["t_runner_measured_K"][:, c] if c < g.cylinders else self.plant.T_ambient_K[i0:i1])
               - KELVIN for c in range(RUNNER_THERMOCOUPLES)},
        }
        messages = []
        for fid, times in self.schedule.times_s.items():
            a, z = np.searchsorted(times, [T0, T1])
            if a == z:
                continue
            t_frames = times[a:z]
            recorded = t_frames >= self.rec0
            keep = self.schedule.keep[fid][a:z] & recorded
            gi = grid_index(t_frames, self.plant.t_s.size)
            li = np.clip(gi - i0, 0, max(i1 - i0 - 1, 0))
            values = {}
            for sig in can.dbc_database().get_message_by_frame_id(fid).signals:
                if sig.name == "AliveCounter":
                    values[sig.name] = self.schedule.counters[fid][a:z]
                else:
                    values[sig.name] = local[sig.name][li] if sig.name in local else self.grid[sig.name][gi]
            payload = can.encode(fid, values, t_frames.size)
            ns = self.clock.ns(t_frames)
            bus = can.bus_of(fid)
            for j in np.flatnonzero(keep):
                frame = self.Frame(bus=bus, id=fid, data=payload[j].tobytes()).SerializeToString()
                messages.append((float(t_frames[j]), CAN, channel, frame, int(ns[j])))
            self.can_sent[fid] += int(keep.sum())
            self.can_dropped[fid] += int((~keep & recorded).sum())
        for fid, times in self.unknown.items():
            a, z = np.searchsorted(times, [T0, T1])
            ns = self.clock.ns(times[a:z])
            for j in range(z - a):
                data = self.rng_faults.integers(0, 256, 8, dtype=np.uint8).tobytes()
                messages.append((float(times[a + j]), CAN, channel, self.Frame(bus=0, id=fid, data=data).SerializeToString(),
                                 int(ns[j])))
        return messages

    def write(self, stream) -> None:
        """Write the whole MCAP to ``stream``, segment by segment."""
        opt, prog = self.opt, self.prog
        writer = Writer(stream, chunk_size=opt.chunk_size, compression=COMPRESSION[opt.compression])
        writer.start(profile="", library=LIBRARY)
        fds = contract.file_descriptor_set_bytes()
        channels = {PRESSURE: writer.register_channel(contract.PRESSURE_TOPIC, "protobuf",
                                                      writer.register_schema(contract.PRESSURE_SCHEMA, "protobuf", fds))}
        if opt.can:
            channels[CAN] = writer.register_channel(contract.CAN_TOPIC, "protobuf",
                                                    writer.register_schema(contract.CAN_SCHEMA, "protobuf", fds))
        if prog.events:
            schema = writer.register_schema(contract.AUTOMATION_SCHEMA, "jsonschema", contract.automation_schema_bytes())
            channels[AUTOMATION] = writer.register_channel(contract.AUTOMATION_TOPIC, "json", schema)
        writer.add_metadata("test", {
            "test_id": f"{opt.test}-{opt.engine}-s{opt.seed}", "test_type": opt.test, "egr_mode": opt.egr_mode,
            "cell_id": CELL_ID, "engine_id": opt.engine, "started_at": opt.started_at,
        })
        writer.add_metadata("engine", self.engine.geometry.metadata())
        sheet = probe_sheet(self.engine.hidden.probe, exhaust_layout(self.engine).D_m * 1e3, self.engine.hidden.runner_tc_diameter_mm)
        if sheet is not None:  # contract 1.2: the cell's probe sheet, when it keeps one
            writer.add_metadata("probes", sheet)
        if opt.can:
            writer.add_attachment(create_time=self.clock.t0_ns, log_time=self.clock.t0_ns, name=contract.DBC_ATTACHMENT_NAME,
                                  media_type=contract.DBC_MEDIA_TYPE, data=contract.dbc_text().encode("ascii"))
        sequence = {PRESSURE: 0, CAN: 0, AUTOMATION: 0}
        # spawn, not fork: forking a process whose thread pools (BLAS, polars) run can deadlock
        executor = (cf.ProcessPoolExecutor(max_workers=opt.jobs, mp_context=multiprocessing.get_context("spawn"))
                    if opt.jobs > 1 else _InlineExecutor())
        queue: deque = deque()
        ahead, next_submit = 2 * max(1, opt.jobs), 0
        try:
            for i in range(self.n_segments):
                while next_submit < self.n_segments and next_submit < i + ahead:
                    queue.append(executor.submit(_segment_physics, self.physics_task(next_submit)))
                    next_submit += 1
                messages = self.segment_messages(i, queue.popleft().result(), channels)
                # acquisition order (a logger writes what it acquires; a clock step shows in log_time only)
                messages.sort(key=lambda m: (m[0], m[1]))
                for _, kind, channel, data, log_time in messages:
                    writer.add_message(channel, log_time=log_time, data=data, publish_time=log_time, sequence=sequence[kind])
                    sequence[kind] += 1
                if opt.progress is not None:
                    opt.progress((i + 1) / self.n_segments)
        finally:
            executor.shutdown(wait=True, cancel_futures=True)
        self.counts = {"pressure": sequence[PRESSURE], "can": sequence[CAN], "automation": sequence[AUTOMATION]}
        writer.finish()

    def finish_record(self, size_before_faults: int, file_bytes: int) -> tuple[dict, dict, dict]:
        record, faults = self.record, self.faults
        if self.opt.can:
            record["can_frames"] = {f"0x{fid:X}": n for fid, n in self.can_sent.items()}
            if "can-gap" in faults:
                record["can_gap"] = {"gaps": [[a, b, [f"0x{f:X}" for f in ids]] for a, b, ids in self.schedule.gaps],
                                     "dropped_frames": {f"0x{fid:X}": n for fid, n in self.can_dropped.items()}}
        truth = {k: np.concatenate(v) for k, v in self.truth.items()}
        record["spikes"] = {"rate_per_cycle": self.spike_rate,
                            "cycles_with_spikes": int(np.count_nonzero(truth.get("spikes", []))),
                            "spike_samples": int(np.sum(truth.get("spikes", 0)))}
        if "misfire" in faults:
            record["misfire"] = {"share": self.misfire_share, "cycles": int(self.misfire.sum())}
        record.update({"options": {k: v for k, v in asdict(self.opt).items() if k not in ("progress", "out")},
                       "acoustics": self.opt.acoustics,
                       "engine": {**self.engine.geometry.summary(), "resolution_deg": self.layout.resolution_deg,
                                  "samples_per_block": self.layout.n_samples},
                       "counts": self.counts, "duration_s": self.duration, "file_bytes": file_bytes,
                       "file_bytes_before_faults": size_before_faults, "first_log_time_ns": self.first_ns})
        return record, truth, {k: np.concatenate(v) for k, v in self.series.items()}


def simulate(opt: SimulationOptions) -> dict:
    """Write ``opt.out`` (MCAP) and its truth files; returns what was written and injected."""
    recording = _Recording(opt)
    out = Path(opt.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=out.name + ".", suffix=".partial", dir=out.parent)
    try:
        with os.fdopen(fd, "wb") as stream:
            recording.write(stream)
        size = os.path.getsize(tmp_name)
        if "truncate" in recording.faults:
            recording.record["truncate"] = _truncate(tmp_name, recording.faults.value("truncate"), recording.rng_faults)
        _publish(tmp_name, out)
    except BaseException:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
        raise
    record, truth, series = recording.finish_record(int(size), int(os.path.getsize(out)))
    _write_truth(truth_paths(out), truth, series, record)
    return record


def _truncate(path: str, fraction: float, rng: np.random.Generator) -> dict:
    """Cut the file inside a chunk near ``fraction`` of its size (no footer, as an abrupt stop leaves it).

    Records how many pressure messages lie in the chunks that end before the cut: what a
    reader can recover.
    """
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    size = os.path.getsize(path)
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    target = int(size * fraction)
    cut = min(chunks, key=lambda c: abs(c.chunk_start_offset + c.chunk_length // 2 - target))
    # somewhere strictly inside that chunk's record, not on a record boundary
    target = cut.chunk_start_offset + 1 + int(rng.integers(8, max(9, cut.chunk_length - 8)))
    pressure = next(cid for cid, ch in summary.channels.items() if ch.topic == contract.PRESSURE_TOPIC)
    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= target]
    with open(path, "rb") as f:
        recovered = sum(_indexed_messages(f, c.message_index_offsets[pressure]) for c in complete
                        if pressure in c.message_index_offsets)
    with open(path, "r+b") as f:
        f.truncate(target)
    return {"offset_bytes": int(target), "file_bytes_before": int(size), "complete_chunks": len(complete),
            "complete_pressure_messages": int(recovered), "cut_chunk_offset": int(cut.chunk_start_offset)}


def _indexed_messages(f, offset: int) -> int:
    """Number of entries of the MessageIndex record at ``offset`` (MCAP spec: opcode 0x07,
    record length u64, channel id u16, records length u32, then 16 bytes per message)."""
    f.seek(offset)
    head = f.read(1 + 8 + 2 + 4)
    opcode, _length, _channel, records_length = struct.unpack("<BQHI", head)
    if opcode != 0x07:
        raise ValueError(f"no message index at offset {offset}")
    return records_length // 16


def _write_truth(paths: dict[str, Path], truth: dict, series: dict, record: dict) -> None:
    order = ["cylinder", "cycle", "t_s", "mass_true_kg", "t_evo_true_K", "t_exh_cyl_true_K"]
    cols = order + [k for k in truth if k not in order]
    frame = pl.DataFrame({k: truth[k] for k in cols}) if truth else pl.DataFrame(
        {k: [] for k in order}, schema={k: pl.Float64 for k in order})
    if truth:
        frame = frame.with_columns(pl.col("cylinder").cast(pl.Int64), pl.col("cycle").cast(pl.Int64),
                                   pl.col("cycle_counter").cast(pl.Int64), pl.col("spikes").cast(pl.Int64),
                                   pl.col("misfire").cast(pl.Boolean), pl.col("poorly_excited").cast(pl.Boolean))
        frame = frame.sort(["cylinder", "cycle"])
    _atomic(paths["truth"], lambda p: frame.write_parquet(p))
    series_frame = pl.DataFrame(series)
    _atomic(paths["series"], lambda p: series_frame.write_parquet(p))
    _atomic(paths["sim"], lambda p: Path(p).write_text(json.dumps(record, indent=2, default=_json_default) + "\n"))


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


def _publish(tmp: str, path: Path) -> None:
    """Give a finished temporary file the usual permissions (mkstemp makes it 0600) and rename it into place."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def _atomic(path: Path, write: Callable[[str], None]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".partial", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
