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

from ingest import contract
from stages.physics.recurrence import linear_recurrence

from . import can, programme
from .cycle import CycleInputs, solve_cycles
from .engine import Engine
from .exhaust import ExhaustState, exhaust_segment
from .faults import BASELINE_SPIKE_RATE, FaultSet, parse_faults
from .plant import friction_mep_bar, simulate_plant
from .programme import DT_S
from .sensors import KELVIN, LAMBDA_WARMUP_S, displacement_torque_Nm, grid_index, grid_signals
from .timeline import Blocks, block_timeline
from .trace import TraceLayout, synthesize

LIBRARY = "resotherm-simulator/1"  # not the package version: samples stay byte-identical across releases
SEGMENT_S = 4.0
PHYSICS_BATCH = 128
TRUTH_SERIES_EVERY = 10  # 100 Hz grid -> 10 Hz truth series
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
UNKNOWN_IDS = (0x7DF, 0x18F, 0x6A0)
CYCLIC_FUEL = 0.012  # relative shot-to-shot fuel scatter
CYCLIC_CHARGE = 0.004  # relative cycle-to-cycle trapped-charge scatter
CYCLIC_SOI_DEG = 0.3
CELL_ID = "TC01"
DEFAULT_ENGINE = "cell-A"
DEFAULT_STARTED_AT = "2026-03-02T20:00:00Z"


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
    speed_rpm: float = 2000.0
    bmep_bar: float = 8.0
    started_at: str = DEFAULT_STARTED_AT
    can: bool = True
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
    engine = Engine(task["engine"])
    rng = np.random.default_rng(_seed(task["seed"], 0xC7C1E, task["segment"]))
    x = task["inputs"]
    B = x["speed_rpm"].size
    layout = TraceLayout()
    results: dict[str, list] = {}
    for lo in range(0, B, PHYSICS_BATCH):
        sl = slice(lo, min(B, lo + PHYSICS_BATCH))
        inputs = CycleInputs(**{k: v[sl] for k, v in x.items()})
        sol = solve_cycles(engine, inputs)
        trace, extras = synthesize(engine, sol, inputs.speed_rpm, task["cylinder"][sl], task["offset_bar"][sl], rng,
                                   layout, task["spike_rate"], task["noise_seed"])
        part = {
            "pressure": trace,
            "mass_true_kg": sol.mass_trapped_kg, "t_evo_true_K": sol.T_evo_K, "r_evo_J_per_kg_K": sol.R_evo_J_per_kg_K, "t_exh_cyl_true_K": sol.T_exh_cyl_K,
            "t_exh_massavg_true_K": sol.T_exh_massavg_K, "mass_exhausted_kg": sol.mass_exhausted_kg,
            "mass_air_kg": sol.mass_air_kg, "mass_egr_kg": sol.mass_egr_kg, "mass_residual_kg": sol.mass_residual_kg,
            "mass_fuel_kg": sol.mass_fuel_kg, "lambda": sol.lambda_, "imep_Pa": sol.imep_Pa, "soc_deg": sol.soc_deg,
            "excitation_bar": extras.excitation_bar, "amplitude_window_bar": extras.amplitude_window_bar,
            "poorly_excited": extras.poorly_excited, "spikes": extras.spikes,
        }
        for k, v in part.items():
            results.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in results.items()} if results else {}


class _InlineExecutor:
    def submit(self, fn, *args):
        f = cf.Future()
        f.set_result(fn(*args))
        return f

    def shutdown(self, wait=True):
        pass


# ---------------------------------------------------------------- CAN schedule
@dataclass
class CanSchedule:
    times_s: dict[int, np.ndarray]  # per id, every frame the ECU/DAQ sent (true time)
    keep: dict[int, np.ndarray]  # False where a fault dropped the frame
    counters: dict[int, np.ndarray]
    gaps: list[tuple[float, float, list[int]]]


def _can_schedule(duration_s: float, rng: np.random.Generator, faults: FaultSet) -> CanSchedule:
    times, keep, counters = {}, {}, {}
    for fid, period in contract.CAN_PERIOD_S.items():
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
def simulate(opt: SimulationOptions) -> dict:
    """Write ``opt.out`` (MCAP) and its truth files; returns what was written and injected."""
    if opt.test not in contract.TEST_TYPES:
        raise ValueError(f"unknown test {opt.test!r}: expected one of {', '.join(contract.TEST_TYPES)}")
    if opt.egr_mode not in contract.EGR_MODES:
        raise ValueError(f"unknown EGR mode {opt.egr_mode!r}: expected closed or nominal")
    if opt.compression not in COMPRESSION:
        raise ValueError(f"unknown compression {opt.compression!r}: expected zstd, lz4 or none")
    faults = parse_faults(opt.faults)
    engine = Engine(opt.engine)
    g, h = engine.geometry, engine.hidden
    streams = [np.random.default_rng(s) for s in _seed(opt.seed, 0x5EED).spawn(6)]
    rng_plant, rng_blocks, rng_signals, rng_exhaust, rng_can, rng_faults = streams

    if opt.start_s < 0:
        raise ValueError("--start-s must not be negative")
    rec0 = float(opt.start_s)  # the engine runs from 0; the logger records from rec0
    total = None if opt.duration_s is None else rec0 + opt.duration_s
    prog = programme.build(opt.test, egr_mode=opt.egr_mode, duration_s=total, points=opt.points,
                           window_s=opt.window_s, settle_s=opt.settle_s, speed_rpm=opt.speed_rpm, bmep_bar=opt.bmep_bar)
    duration = prog.duration_s
    if prog.t_s.size < 2 or duration - rec0 < 0.1:
        raise ValueError("the recording would be empty: give a longer --duration-s or a smaller --start-s")
    span = duration - rec0
    plant = simulate_plant(engine, prog, opt.egr_mode, rng_plant)
    blocks = block_timeline(engine, plant)
    nb = len(blocks)
    grid = grid_signals(engine, plant, rng_signals, prog.cold_start)
    fmep = friction_mep_bar(plant.speed_rpm)

    # ---- per-block draws made up front (state across segments)
    misfire_share = faults.value("misfire") if "misfire" in faults else 0.0
    misfire = rng_blocks.random(nb) < misfire_share if misfire_share < 1.0 else np.ones(nb, dtype=bool)
    offsets = np.empty(nb)
    for c in range(1, g.cylinders + 1):
        sel = blocks.cylinder == c
        mean = h.offset_bar[c - 1]
        walk = rng_blocks.normal(0.0, h.offset_walk_bar, sel.sum())
        offsets[sel] = mean + linear_recurrence(np.full(sel.sum(), 0.995), walk, x0=rng_blocks.normal(0.0, 0.1))
    counter0 = int(rng_blocks.integers(1_000, 2_000_000))
    recorded = blocks.t_start_s >= rec0
    first_cycle = np.array([blocks.cycle[recorded & (blocks.cylinder == c)].min(initial=0) if np.any(recorded & (blocks.cylinder == c)) else 0
                            for c in range(1, g.cylinders + 1)])
    # cycle-to-cycle variability: shot-to-shot fuel, charge (manifold pulsation), timing
    jitter_fuel = 1.0 + CYCLIC_FUEL * rng_blocks.standard_normal(nb)
    jitter_charge = 1.0 + CYCLIC_CHARGE * rng_blocks.standard_normal(nb)
    jitter_soi = CYCLIC_SOI_DEG * rng_blocks.standard_normal(nb)
    spike_rate = faults.value("spikes") if "spikes" in faults else BASELINE_SPIKE_RATE
    noise_seed = int(_seed(opt.seed, 0xA015E).generate_state(1)[0])

    # ---- faults on slow signals
    record: dict = {"faults": faults.names}
    tc_drift = np.zeros(plant.t_s.size)
    if "thermocouple-drift" in faults:
        onset = rec0 + float(rng_faults.uniform(0.3, 0.45) * span)
        rate = faults.value("thermocouple-drift")
        tc_drift = np.clip((plant.t_s - onset) * rate, 0.0, 60.0)
        record["thermocouple_drift"] = {"onset_s": onset - rec0, "rate_K_per_s": rate, "max_K": 60.0}
    if "lambda-fault" in faults:
        # the fault strikes a warm sensor: after its warm-up, within the recording
        warm_up = LAMBDA_WARMUP_S * (1.5 if prog.cold_start else 1.0)
        t0 = max(rec0 + float(rng_faults.uniform(0.3, 0.6) * span), min(warm_up + 1.0, duration - 0.5))
        t1 = min(duration, t0 + faults.value("lambda-fault") * span)
        bad = (plant.t_s >= t0) & (plant.t_s < t1)
        grid["SensorStatus"] = np.where(bad, 2.0, grid["SensorStatus"])
        stuck = grid["Lambda"][np.argmax(bad)] if bad.any() else 0.0
        grid["Lambda"] = np.where(bad, stuck, grid["Lambda"])
        record["lambda_fault"] = {"start_s": t0 - rec0, "end_s": t1 - rec0, "stuck_value": float(stuck)}

    schedule = _can_schedule(duration, rng_can, faults) if opt.can else None
    unknown: dict[int, np.ndarray] = {}
    if opt.can and "unknown-can-id" in faults:
        rate = faults.value("unknown-can-id")
        for fid in UNKNOWN_IDS:
            n = int(rng_faults.poisson(rate / len(UNKNOWN_IDS) * span))
            unknown[fid] = np.sort(rng_faults.uniform(rec0, duration, n))
        record["unknown_can_id"] = {"frames": {f"0x{fid:X}": int(v.size) for fid, v in unknown.items()}}
    step_at, step_s = None, 0.0
    if "clock-step" in faults:
        step_at = rec0 + float(rng_faults.uniform(0.35, 0.65) * span)
        step_s = faults.value("clock-step")

    t0_ns = _parse_time_ns(opt.started_at)
    firsts = list(blocks.t_start_s[blocks.t_start_s >= rec0][:1])
    if schedule is not None:
        firsts += [t[t >= rec0][0] for t in schedule.times_s.values() if np.any(t >= rec0)]
    firsts += [t for t, _ in prog.events if t >= rec0][:1]
    t_first = float(min(firsts)) if firsts else rec0

    def file_ns(t_true) -> np.ndarray:
        t = np.asarray(t_true, dtype=float)
        shifted = t + (step_s if step_at is not None else 0.0) * (t >= (step_at if step_at is not None else np.inf))
        return t0_ns + np.round((shifted - rec0) * 1e9).astype(np.int64)

    first_ns = int(file_ns(t_first))
    if step_at is not None:
        record["clock_step"] = {"t_s": step_at - rec0, "step_s": step_s, "log_time_ns": int(file_ns(step_at))}

    paths = truth_paths(Path(opt.out))
    out = Path(opt.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=out.name + ".", suffix=".partial", dir=out.parent)
    classes = contract.contract_message_classes()
    Pressure, Frame = classes[contract.PRESSURE_SCHEMA], classes[contract.CAN_SCHEMA]
    truth_cols: dict[str, list] = {}
    series_cols: dict[str, list] = {}
    counts = {"pressure": 0, "can": 0, "automation": 0}
    can_sent = {fid: 0 for fid in contract.CAN_PERIOD_S}
    can_dropped = {fid: 0 for fid in contract.CAN_PERIOD_S}
    chunk_pressure: list[int] = []
    try:
        with os.fdopen(fd, "wb") as stream:
            writer = Writer(stream, chunk_size=opt.chunk_size, compression=COMPRESSION[opt.compression])
            writer.start(profile="", library=LIBRARY)
            fds = contract.file_descriptor_set_bytes()
            ch_p = writer.register_channel(contract.PRESSURE_TOPIC, "protobuf",
                                           writer.register_schema(contract.PRESSURE_SCHEMA, "protobuf", fds))
            ch_c = writer.register_channel(contract.CAN_TOPIC, "protobuf",
                                           writer.register_schema(contract.CAN_SCHEMA, "protobuf", fds)) if opt.can else None
            ch_a = writer.register_channel(contract.AUTOMATION_TOPIC, "json",
                                           writer.register_schema(contract.AUTOMATION_SCHEMA, "jsonschema",
                                                                  contract.automation_schema_bytes())) if prog.events else None
            writer.add_metadata("test", {
                "test_id": f"{opt.test}-{opt.engine}-s{opt.seed}", "test_type": opt.test, "egr_mode": opt.egr_mode,
                "cell_id": CELL_ID, "engine_id": opt.engine, "started_at": opt.started_at,
            })
            writer.add_metadata("engine", g.metadata())
            if opt.can:
                writer.add_attachment(create_time=t0_ns, log_time=t0_ns, name=contract.DBC_ATTACHMENT_NAME,
                                      media_type=contract.DBC_MEDIA_TYPE, data=contract.dbc_text().encode("ascii"))
            sequence = {"p": 0, "c": 0, "a": 0}
            exh_state = ExhaustState(g.cylinders, warm_start=not prog.cold_start)
            pending = {k: np.zeros(0) for k in ("t_s", "cylinder", "T_exh_K", "mass_kg", "imep_Pa", "lambda")}
            edges = np.arange(0.0, duration + SEGMENT_S, SEGMENT_S)
            seg_blocks = np.searchsorted(blocks.t_start_s, edges)
            executor = cf.ProcessPoolExecutor(max_workers=opt.jobs) if opt.jobs > 1 else _InlineExecutor()
            queue: deque = deque()

            def task(i: int) -> dict:
                sl = slice(seg_blocks[i], seg_blocks[i + 1])
                b = blocks.take(sl)
                idx = b.grid_index
                cyl = b.cylinder - 1
                inputs = {
                    "speed_rpm": 120.0 / b.duration_s,
                    "p_int_Pa": plant.p_int_Pa[idx] * jitter_charge[sl], "T_int_K": plant.T_int_K[idx], "egr_fraction": plant.egr_fraction[idx],
                    "fuel_kg": plant.fuel_demand_kg[idx] * (1.0 + np.asarray(h.injector_bias)[cyl]) * jitter_fuel[sl],
                    "soi_deg": plant.soi_deg[idx] + jitter_soi[sl], "p_rail_Pa": plant.p_rail_Pa[idx], "p_exh_Pa": plant.p_exh_Pa[idx],
                    "T_wall_K": plant.T_coolant_K[idx] + 60.0 + 4.0 * np.clip(plant.bmep_demand_bar[idx], 0.0, None),
                    "T_residual_K": 620.0 + 18.0 * np.clip(plant.bmep_demand_bar[idx], 0.0, None),
                    "misfire": misfire[sl],
                }
                return {"engine": opt.engine, "seed": opt.seed, "segment": i, "inputs": inputs, "cylinder": b.cylinder,
                        "offset_bar": offsets[sl], "spike_rate": spike_rate,
                        "noise_seed": noise_seed}

            n_segments = len(edges) - 1
            ahead = 2 * max(1, opt.jobs)
            next_submit = 0
            for i in range(n_segments):
                while next_submit < n_segments and next_submit < i + ahead:
                    queue.append(executor.submit(_segment_physics, task(next_submit)))
                    next_submit += 1
                phys = queue.popleft().result()
                T0, T1 = edges[i], edges[i + 1]
                b = blocks.take(slice(seg_blocks[i], seg_blocks[i + 1]))
                messages: list[tuple[float, int, int, bytes, int]] = []  # (true time, kind, channel, data, log_time)
                rec = np.flatnonzero(b.t_start_s >= rec0)  # blocks before the logger started are not written
                if rec.size:
                    br = b.take(rec)
                    starts_ns = file_ns(br.t_start_s)
                    counters = counter0 + br.cycle
                    for j, src in enumerate(rec):
                        msg = Pressure(cylinder=int(br.cylinder[j]), cycle=int(counters[j]), start_angle_deg=-360.0,
                                       resolution_deg=0.1, duration_s=float(br.duration_s[j]),
                                       samples=phys["pressure"][src].astype("<f4").tobytes(), pegged=False)
                        messages.append((float(br.t_start_s[j]), 0, ch_p, msg.SerializeToString(), int(starts_ns[j])))
                    for k in ("mass_true_kg", "t_evo_true_K", "r_evo_J_per_kg_K", "t_exh_cyl_true_K", "t_exh_massavg_true_K",
                              "mass_exhausted_kg", "mass_air_kg", "mass_egr_kg", "mass_residual_kg", "mass_fuel_kg",
                              "lambda", "soc_deg", "excitation_bar", "amplitude_window_bar", "poorly_excited", "spikes"):
                        truth_cols.setdefault(k, []).append(phys[k][rec])
                    block_sel = seg_blocks[i] + rec
                    truth_cols.setdefault("imep_bar", []).append(phys["imep_Pa"][rec] * 1e-5)
                    truth_cols.setdefault("cylinder", []).append(br.cylinder)
                    truth_cols.setdefault("cycle", []).append(br.cycle - first_cycle[br.cylinder - 1])
                    truth_cols.setdefault("cycle_counter", []).append(counters)
                    truth_cols.setdefault("t_s", []).append((starts_ns - first_ns) * 1e-9)
                    truth_cols.setdefault("t_true_s", []).append(br.t_start_s - rec0)
                    truth_cols.setdefault("speed_rpm", []).append(120.0 / br.duration_s)
                    truth_cols.setdefault("misfire", []).append(misfire[block_sel])
                    truth_cols.setdefault("offset_bar", []).append(offsets[block_sel])
                    truth_cols.setdefault("egr_fraction", []).append(plant.egr_fraction[br.grid_index])
                    truth_cols.setdefault("p_int_bar", []).append(plant.p_int_Pa[br.grid_index] * 1e-5)
                if len(b):
                    new = {"t_s": b.t_exhaust_s, "cylinder": b.cylinder.astype(float), "T_exh_K": phys["t_exh_cyl_true_K"],
                           "mass_kg": phys["mass_exhausted_kg"], "imep_Pa": phys["imep_Pa"], "lambda": phys["lambda"]}
                    pending = {k: np.concatenate([pending[k], new[k]]) for k in pending}
                due = pending["t_s"] < T1
                events = {k: v[due] for k, v in pending.items()}
                pending = {k: v[~due] for k, v in pending.items()}
                i0, i1 = np.searchsorted(plant.t_s, [T0, T1])
                gs = slice(i0, i1)
                exh = exhaust_segment(engine, exh_state, plant.t_s[gs], plant.speed_rpm[gs], plant.T_coolant_K[gs],
                                      plant.T_ambient_K[gs], fmep[gs], {**events, "cylinder": events["cylinder"].astype(int)},
                                      rng_exhaust, tc_drift[gs])
                every = np.arange(i0, i1)
                keep10 = (every % TRUTH_SERIES_EVERY == 0) & (plant.t_s[every] >= rec0)
                series_cols.setdefault("t_s", []).append((file_ns(plant.t_s[every[keep10]]) - first_ns) * 1e-9)
                for k in ("t_turbine_true_K", "t_turbine_thermocouple_K", "mdot_exh_true_kg_s", "t_exp_true_K", "t_wall2_true_K",
                          "t_st_true_K"):
                    series_cols.setdefault(k, []).append(exh[k][keep10])
                series_cols.setdefault("t_true_s", []).append(plant.t_s[every[keep10]] - rec0)
                series_cols.setdefault("speed_rpm", []).append(plant.speed_rpm[every[keep10]])

                if schedule is not None:
                    local = {
                        "TurbineInletTemp": exh["t_turbine_measured_K"] - KELVIN,
                        "BrakeTorque": displacement_torque_Nm(exh["bmep_actual_bar"], g.displacement_m3),
                        **{f"RunnerTemp{c + 1}": exh["t_runner_measured_K"][:, c] - KELVIN for c in range(g.cylinders)},
                    }
                    for fid, times in schedule.times_s.items():
                        a, z = np.searchsorted(times, [T0, T1])
                        if a == z:
                            continue
                        t_frames = times[a:z]
                        recorded_frames = t_frames >= rec0
                        keep = schedule.keep[fid][a:z] & recorded_frames
                        gi = grid_index(t_frames, plant.t_s.size)
                        li = np.clip(gi - i0, 0, max(i1 - i0 - 1, 0))
                        message = contract.dbc_database().get_message_by_frame_id(fid)
                        values = {}
                        for sig in message.signals:
                            if sig.name == "AliveCounter":
                                values[sig.name] = schedule.counters[fid][a:z]
                            elif sig.name in local:
                                values[sig.name] = local[sig.name][li]
                            else:
                                values[sig.name] = grid[sig.name][gi]
                        payload = can.encode(fid, values, t_frames.size)
                        ns = file_ns(t_frames)
                        bus = can.bus_of(fid)
                        for j in np.flatnonzero(keep):
                            frame = Frame(bus=bus, id=fid, data=payload[j].tobytes()).SerializeToString()
                            messages.append((float(t_frames[j]), 1, ch_c, frame, int(ns[j])))
                        can_sent[fid] += int(keep.sum())
                        can_dropped[fid] += int((~keep & recorded_frames).sum())
                    for fid, times in unknown.items():
                        a, z = np.searchsorted(times, [T0, T1])
                        ns = file_ns(times[a:z])
                        for j in range(z - a):
                            data = rng_faults.integers(0, 256, 8, dtype=np.uint8).tobytes()
                            messages.append((float(times[a + j]), 1, ch_c, Frame(bus=0, id=fid, data=data).SerializeToString(), int(ns[j])))
                if ch_a is not None:
                    for t_ev, ev in prog.events:
                        if T0 <= t_ev < T1 and t_ev >= rec0:
                            messages.append((float(t_ev), 2, ch_a, json.dumps(ev, separators=(",", ":")).encode(), int(file_ns(t_ev))))
                # acquisition order (a logger writes what it acquires; a clock step shows in log_time only)
                messages.sort(key=lambda m: (m[0], m[1]))
                for _, kind, channel, data, log_time in messages:
                    key = "pca"[kind]
                    writer.add_message(channel, log_time=log_time, data=data, publish_time=log_time, sequence=sequence[key])
                    sequence[key] += 1
                counts["pressure"] += sum(1 for m in messages if m[1] == 0)
                counts["can"] += sum(1 for m in messages if m[1] == 1)
                counts["automation"] += sum(1 for m in messages if m[1] == 2)
                if opt.progress is not None:
                    opt.progress((i + 1) / n_segments)
            executor.shutdown(wait=True)
            writer.finish()
        size = os.path.getsize(tmp_name)
        if "truncate" in faults:
            record["truncate"] = _truncate(tmp_name, faults.value("truncate"), rng_faults)
        _publish(tmp_name, out)
    except BaseException:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
        raise

    if opt.can:
        record["can_frames"] = {f"0x{fid:X}": n for fid, n in can_sent.items()}
        if "can-gap" in faults:
            record["can_gap"] = {"gaps": [[a, b, [f"0x{f:X}" for f in ids]] for a, b, ids in schedule.gaps],
                                 "dropped_frames": {f"0x{fid:X}": n for fid, n in can_dropped.items()}}
    truth = {k: np.concatenate(v) for k, v in truth_cols.items()}
    record["spikes"] = {"rate_per_cycle": spike_rate,
                            "cycles_with_spikes": int(np.count_nonzero(truth.get("spikes", []))),
                            "spike_samples": int(np.sum(truth.get("spikes", 0)))}
    if "misfire" in faults:
        record["misfire"] = {"share": misfire_share, "cycles": int(misfire.sum())}
    record.update({"options": {k: v for k, v in asdict(opt).items() if k not in ("progress", "out")}, "counts": counts,
                   "duration_s": duration, "file_bytes": int(os.path.getsize(out)), "file_bytes_before_faults": int(size),
                   "first_log_time_ns": first_ns})
    _write_truth(paths, truth, {k: np.concatenate(v) for k, v in series_cols.items()}, record)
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
