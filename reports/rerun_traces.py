"""``traces.rrd``: the run's traces as a Rerun recording, with a blueprint that opens on a useful layout.

Two timelines: ``time`` (seconds since the recording's first message) and ``engine_cycle`` (each
cylinder's cycle number). Everything is sent by columns (``send_columns``), one call per entity,
never one log call per sample. Entities:

- ``cylinders/<c>/mass/{raw,filtered,upper,lower,outliers}``, ``cylinders/<c>/quality``,
  ``cylinders/<c>/temperature/{t_cyl_evo,t_exh_cyl}``, ``cylinders/<c>/resonance/line_Hz``,
  ``cylinders/<c>/mass/residual`` and ``cylinders/<c>/egr_fraction`` (where computed): per cycle;
- ``cylinders/<c>/pressure/{raw,pegged}`` (bar over crank angle), ``cylinders/<c>/t_cyl/{gas_law,eq3_fit}``
  (K over crank angle), ``cylinders/<c>/spectrogram`` (resonance window, frequency x slice) and
  ``cylinders/<c>/resonance/slices`` (the tracked frequency per slice): for the kept blocks;
- ``engine/t_turbine/{model,sensor_model,lut,measured,model_upper,model_lower}``, ``engine/mdot_exh_kg_s``,
  ``engine/can/<signal>``, ``engine/windows`` (the steady windows' start and end as text).
"""

from __future__ import annotations

import functools

import numpy as np
import polars as pl
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from .curves import block_temperatures

APP_ID = "resotherm"
TIME, CYCLE = "time", "engine_cycle"
BLOCK_ROWS = 256  # kept blocks joined and sent at a time (a block at 0.1 deg is about 0.25 MB in the recording)
CAN_SERIES = ("speed_rpm", "imep_bar", "bmep_bar", "lambda", "t_cool_K", "t_amb_K", "t_int_K")


def _f(series: pl.Series) -> np.ndarray:
    return series.cast(pl.Float64).fill_null(np.nan).to_numpy()


def _scalars(rec, path: str, t_s: np.ndarray, values: np.ndarray, cycle: np.ndarray | None = None) -> None:
    ok = np.isfinite(values)
    if not ok.any():
        return
    indexes = [rr.TimeColumn(TIME, duration=t_s[ok])]
    if cycle is not None:
        indexes.append(rr.TimeColumn(CYCLE, sequence=cycle[ok]))
    rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=values[ok]))


def blueprint(cylinders: list[int]) -> rrb.Blueprint:
    """Pressure and spectrum on the left, mass and temperatures on the right (first cylinder in front)."""
    c = cylinders[0] if cylinders else 1
    left = rrb.Vertical(
        rrb.Spatial2DView(name="pressure (bar over deg)", origin=f"/cylinders/{c}/pressure"),
        rrb.TensorView(name="resonance window spectrogram", origin=f"/cylinders/{c}/spectrogram"),
        rrb.Spatial2DView(name="T_cyl and eq. 3 fit (K over deg)", origin=f"/cylinders/{c}/t_cyl"),
    )
    right = rrb.Vertical(
        rrb.TimeSeriesView(name="trapped mass (kg)", origin="/cylinders", contents=[f"/cylinders/{k}/mass/**" for k in cylinders]),
        rrb.TimeSeriesView(name="quality index", origin="/cylinders", contents=[f"/cylinders/{k}/quality" for k in cylinders]),
        rrb.TimeSeriesView(name="turbine-inlet temperature (K)", origin="/engine/t_turbine"),
        rrb.TimeSeriesView(name="exhaust mass flow (kg/s)", origin="/engine/mdot_exh_kg_s"),
    )
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[2, 3]), collapse_panels=True)


def write_rrd(path, cycles: pl.DataFrame, blocks: pl.DataFrame, resonance: pl.DataFrame, temperatures: pl.DataFrame,
              windows: pl.DataFrame, engine, recording_id: str) -> None:
    """The recording, streamed to the RRD file ``path`` as it is built (a test hour's is about 150 MB: it is never
    whole in memory); ``engine`` (``EngineGeometry``) gives the volume and valve timing for T_cyl = p V / (m R)."""
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    rec.save(str(path))
    cylinders = sorted(set(cycles["cylinder"].to_list())) if cycles.height else []
    for c in cylinders:
        _per_cycle(rec, cycles.filter(pl.col("cylinder") == c).sort("cycle"), c)
    if blocks.height and cycles.height:
        for kept in _kept_blocks(blocks, cycles, resonance, BLOCK_ROWS):
            for c in cylinders:
                _blocks(rec, kept.filter(pl.col("cylinder") == c).sort("cycle"), c, engine)
            rec.flush()  # what is sent is on disk before the next chunk is built: memory stays flat
    _engine(rec, temperatures)
    _windows(rec, windows)
    rec.send_blueprint(blueprint(cylinders))
    rec.flush()
    rec.disconnect()


def _kept_blocks(blocks: pl.DataFrame, cycles: pl.DataFrame, resonance: pl.DataFrame, rows: int):
    """The kept blocks with their cycle's mass, pegging and eq. 3 constants (and resonance's tracked slices where it
    has them), ``rows`` blocks at a time in the blocks' order; a block without its cycle is left out. With
    ``--rrd full`` the blocks are every cycle's whole trace, a memory-mapped spill of many chunks: it is only
    sliced (a polars gather on it would copy whole columns), and only one chunk of it is in memory at a time. The
    per-cycle columns and the slices are small beside it and are made contiguous once, then gathered."""
    key = ["cylinder", "log_time_ns"]
    per_cycle = cycles.select(*key, "cycle", "t_s", "offset_bar", "mass_kg", "k1", "k2", "R_J_per_kg_K").rechunk()
    index = blocks.select(key).join(per_cycle.select(key).with_row_index("row"), on=key, how="left", maintain_order="left",
                                   validate="m:1")  # a cycle key twice would pair a block with another cycle's row
    slices = resonance.height > 0
    if slices:
        resonance = resonance.select(*key, "f_slices_Hz", "theta_slices_deg").rechunk()
        index = index.join(resonance.select(key).with_row_index("res"), on=key, how="left", maintain_order="left",
                           validate="m:1")
    for start in range(0, blocks.height, rows):
        part = index.slice(start, rows)
        frames = [blocks.slice(start, rows), per_cycle.drop(key).select(pl.all().gather(part["row"]))]
        if slices:
            frames.append(resonance.drop(key).select(pl.all().gather(part["res"])))
        kept = pl.concat(frames, how="horizontal").filter(part["row"].is_not_null())
        if kept.height:
            yield kept


def _per_cycle(rec, t: pl.DataFrame, c: int) -> None:
    ts, cyc = _f(t["t_s"]), t["cycle"].to_numpy()
    base = f"cylinders/{c}"
    mass, u = _f(t["mass_kg"]), _f(t["mass_u_kg"]) if "mass_u_kg" in t.columns else np.full(t.height, np.nan)
    _scalars(rec, f"{base}/mass/raw", ts, _f(t["mass_raw_kg"]), cyc)
    _scalars(rec, f"{base}/mass/filtered", ts, mass, cyc)
    _scalars(rec, f"{base}/mass/upper", ts, mass + 2.0 * u, cyc)
    _scalars(rec, f"{base}/mass/lower", ts, mass - 2.0 * u, cyc)
    out = t["outlier"].fill_null(False).to_numpy()
    _scalars(rec, f"{base}/mass/outliers", ts[out], _f(t["mass_raw_kg"])[out], cyc[out])
    rec.log(f"{base}/mass/outliers", rr.SeriesPoints(markers="cross", marker_sizes=4.0), static=True)
    rec.log(f"{base}/mass/raw", rr.SeriesLines(widths=0.5), static=True)
    _scalars(rec, f"{base}/quality", ts, _f(t["quality"]), cyc)
    _scalars(rec, f"{base}/temperature/t_cyl_evo", ts, _f(t["t_cyl_evo_K"]), cyc)
    _scalars(rec, f"{base}/temperature/t_exh_cyl", ts, _f(t["t_exh_cyl_K"]), cyc)
    if "line_Hz" in t.columns:
        _scalars(rec, f"{base}/resonance/line_Hz", ts, _f(t["line_Hz"]), cyc)
    for column, path in (("mass_residual_kg", "mass/residual"), ("egr_fraction", "egr_fraction")):
        if column in t.columns and np.isfinite(_f(t[column])).any():
            _scalars(rec, f"{base}/{path}", ts, _f(t[column]), cyc)


def _offsets(rows: int, width: int) -> pa.Array:
    """The int32 offsets of ``rows`` lists of ``width`` items each, as Arrow's list arrays take them."""
    return pa.array(np.arange(rows + 1, dtype=np.int32) * width, type=pa.int32())


@functools.cache
def _strip_type() -> pa.DataType:
    """The Arrow type of Rerun's LineStrip2D component (a list of float32 pairs), as its own batch builds it."""
    return rr.components.LineStrip2DBatch([np.zeros((2, 2), dtype=np.float32)]).as_arrow_array().type


def _strips(rec, path: str, t_s, cyc, x: np.ndarray, y: np.ndarray) -> None:
    """One line strip per row of ``y`` over ``x`` (shared by the rows), sent by columns. The strips go to Rerun as
    one Arrow array built from the (rows, points, 2) float32 array: what LineStrips2D makes of a list of (points, 2)
    arrays, without its Python work per strip (most of a --rrd full run's time)."""
    rows, points = y.shape
    if rows == 0:
        return
    xy = np.empty((rows, points, 2), dtype=np.float32)
    xy[:, :, 0] = x
    xy[:, :, 1] = y
    kind = _strip_type()
    pairs = pa.FixedSizeListArray.from_arrays(pa.array(xy.reshape(-1), type=kind.value_type.value_type), type=kind.value_type)
    strips = pa.ListArray.from_arrays(_offsets(rows, points), pairs, type=kind)
    rec.send_columns(path, indexes=[rr.TimeColumn(TIME, duration=t_s), rr.TimeColumn(CYCLE, sequence=cyc)],
                     columns=rr.LineStrips2D.columns(strips=strips).partition(np.ones(rows, dtype=np.int32)))


@functools.cache
def _tensor_type() -> pa.DataType:
    """The Arrow type of Rerun's TensorData component (shape, names, a union of typed buffers), as rr.Tensor builds it."""
    (data,) = [b for b in rr.Tensor(np.zeros((1, 1), dtype=np.float32), dim_names=["a", "b"]).as_component_batches()
               if b.component_descriptor().component == "Tensor:data"]
    return data.as_arrow_array().type


def _tensors(rec, path: str, t_s, cyc, values: np.ndarray, dim_names: list[str]) -> None:
    """One float32 tensor per row of ``values`` (rows, *shape), sent by columns: the TensorData column built as one
    Arrow array (what rr.Tensor makes of each tensor, a struct of its shape, dimension names and F32 buffer) instead
    of one rr.Tensor and one log call per block."""
    rows, shape = values.shape[0], values.shape[1:]
    if rows == 0:
        return
    kind = _tensor_type()
    size = int(np.prod(shape))
    shapes = pa.ListArray.from_arrays(_offsets(rows, len(shape)), pa.array(np.tile(np.asarray(shape, dtype=np.uint64), rows)),
                                      type=kind.field("shape").type)
    names = pa.ListArray.from_arrays(_offsets(rows, len(dim_names)), pa.array(dim_names * rows, type=pa.string()),
                                     type=kind.field("names").type)
    union = kind.field("buffer").type
    f32 = [f.name for f in union].index("F32")
    children = [pa.nulls(0, type=f.type) for f in union]
    children[f32] = pa.ListArray.from_arrays(_offsets(rows, size), pa.array(np.ascontiguousarray(values, dtype=np.float32).reshape(-1)),
                                             type=union[f32].type)
    buffers = pa.Array.from_buffers(union, rows, [None, pa.array(np.full(rows, union.type_codes[f32], dtype=np.int8)).buffers()[1],
                                                  pa.array(np.arange(rows, dtype=np.int32)).buffers()[1]], children=children)
    data = pa.StructArray.from_arrays([shapes, names, buffers], fields=list(kind))
    rec.send_columns(path, indexes=[rr.TimeColumn(TIME, duration=t_s), rr.TimeColumn(CYCLE, sequence=cyc)],
                     columns=rr.Tensor.columns(data=data).partition(np.ones(rows, dtype=np.int32)))


def _blocks(rec, k: pl.DataFrame, c: int, engine) -> None:
    if k.height == 0:
        return
    base = f"cylinders/{c}"
    ts, cyc = _f(k["t_s"]), k["cycle"].to_numpy()
    raw = np.asarray(k["samples_bar"].to_numpy(), dtype=np.float64)
    theta = k["theta0_deg"][0] + k["resolution_deg"][0] * np.arange(raw.shape[1])
    pegged = raw - _f(k["offset_bar"])[:, None]
    # y grows downwards in a 2D view: plot -p so that pressure rises upwards
    _strips(rec, f"{base}/pressure/raw", ts, cyc, theta, -raw)
    _strips(rec, f"{base}/pressure/pegged", ts, cyc, theta, -pegged)
    # eq. 2 on the valves-closed part and the eq. 3 fit, from the cycle's own mass and (k1, k2)
    th_c, T_gas, th_f, T_fit = block_temperatures(theta, pegged, _f(k["mass_kg"]), _f(k["k1"]), _f(k["k2"]),
                                                  _f(k["R_J_per_kg_K"]), engine)
    _strips(rec, f"{base}/t_cyl/gas_law", ts, cyc, th_c, -T_gas)
    _strips(rec, f"{base}/t_cyl/eq3_fit", ts, cyc, th_f, -T_fit)
    bins = int(k["spec_bins"][0])
    if bins:
        spec = np.asarray(k["spectrogram"].to_numpy(), dtype=np.float32).reshape(k.height, bins, -1)
        f_top = float(np.asarray(k["spec_f_Hz"][0])[-1])
        _tensors(rec, f"{base}/spectrogram", ts, cyc, spec[:, ::-1, :], [f"frequency ({f_top / 1e3:.0f} kHz at top)", "slice"])
    if "f_slices_Hz" in k.columns and k["f_slices_Hz"].null_count() < k.height:
        f = np.asarray(k["f_slices_Hz"].to_numpy(), dtype=np.float64)
        th = np.asarray(k["theta_slices_deg"].to_numpy(), dtype=np.float64)
        pts = [np.column_stack([a[np.isfinite(b)], -b[np.isfinite(b)] / 100.0]) for a, b in zip(th, f)]
        rec.send_columns(f"{base}/resonance/slices", indexes=[rr.TimeColumn(TIME, duration=ts), rr.TimeColumn(CYCLE, sequence=cyc)],
                         columns=rr.Points2D.columns(positions=np.concatenate(pts)).partition([len(p) for p in pts]))


def _engine(rec, t: pl.DataFrame) -> None:
    if t.height == 0:
        return
    ts = _f(t["t_s"])
    for name, col in (("model", "t_turbine_model_K"), ("sensor_model", "t_turbine_sensor_model_K"), ("lut", "t_turbine_lut_K"),
                      ("measured", "t_turbine_measured_K")):
        if col in t.columns:
            _scalars(rec, f"engine/t_turbine/{name}", ts, _f(t[col]))
    if "t_turbine_model_u_K" in t.columns:
        u = _f(t["t_turbine_model_u_K"])
        _scalars(rec, "engine/t_turbine/model_upper", ts, _f(t["t_turbine_model_K"]) + 2.0 * u)
        _scalars(rec, "engine/t_turbine/model_lower", ts, _f(t["t_turbine_model_K"]) - 2.0 * u)
    _scalars(rec, "engine/mdot_exh_kg_s", ts, _f(t["mdot_exh_kg_s"]))
    for col in CAN_SERIES:
        if col in t.columns:
            _scalars(rec, f"engine/can/{col}", ts, _f(t[col]))


def _windows(rec, w: pl.DataFrame) -> None:
    if w.height == 0:
        return
    t = np.concatenate([_f(w["t_start_s"]), _f(w["t_end_s"])])
    text = [f"{p} ({k}) start" for p, k in zip(w["point_id"], w["kind"])] + [f"{p} ({k}) end" for p, k in zip(w["point_id"], w["kind"])]
    order = np.argsort(t, kind="stable")
    rec.send_columns("engine/windows", indexes=[rr.TimeColumn(TIME, duration=t[order])],
                     columns=rr.TextLog.columns(text=[text[i] for i in order]))
