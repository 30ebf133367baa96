"""Small helpers shared by the table stages."""

from __future__ import annotations

import numpy as np
import polars as pl


def by_row(reduce, x: np.ndarray) -> np.ndarray:
    """``reduce(x, axis=1)`` (``np.nanmean``; the median is ``physics.robust.nanmedian_rows``) of each row of a 2-D
    array, NaN for a row of NaN only, without the warning NumPy gives for those rows: the rows stages run two
    cylinders at a time in threads, and ``warnings.catch_warnings`` is not thread-safe (one thread's exit restores
    the filters under the other)."""
    x = np.asarray(x, dtype=float)
    out = np.full(x.shape[0], np.nan)
    some = ~np.isnan(x).all(axis=1) if x.shape[1] else np.zeros(x.shape[0], dtype=bool)
    if some.any():
        out[some] = reduce(x[some], axis=1)
    return out


def array_column(series: pl.Series) -> np.ndarray:
    """A fixed-width array column as an (n, k) float64 matrix, NaN rows where it is null.

    Goes through ``to_numpy`` (no Python lists: a test hour has millions of values)."""
    if series.null_count() == 0:
        return np.asarray(series.to_numpy(), dtype=np.float64)
    width = series.dtype.size if isinstance(series.dtype, pl.Array) else max(len(v) for v in series.drop_nulls())
    filled = series.fill_null(pl.Series([[np.nan] * width], dtype=series.dtype))
    return np.asarray(filled.to_numpy(), dtype=np.float64)


# The CAN signals the stages use: (DBC message, column of ``Recording.can_tables``)
INTAKE_PRESSURE_KPA = ("ECU_AirPath", "IntakePressure_kPa")
INTAKE_TEMP_DEGC = ("ECU_AirPath", "IntakeTemp_degC")
INTAKE_TEMP_TC_DEGC = ("TC_Dyno", "IntakeAirTempTC_degC")
MASS_AIR_FLOW_KG_H = ("ECU_AirPath", "MassAirFlow_kg_per_h")
LAMBDA = ("TC_Lambda", "Lambda")
LAMBDA_STATUS = ("TC_Lambda", "SensorStatus")
COOLANT_DEGC = ("ECU_Temperatures", "CoolantTemp_degC")
AMBIENT_DEGC = ("TC_ExhaustTemps", "AmbientTemp_degC")
TURBINE_INLET_DEGC = ("TC_ExhaustTemps", "TurbineInletTemp_degC")
EXHAUST_PRESSURE_KPA = ("TC_ExhaustTemps", "ExhaustPressure_kPa")
BRAKE_TORQUE_NM = ("TC_Dyno", "BrakeTorque_Nm")
# contract 1.1, optional: the cell's laboratory air-flow and fuel-mass meters (0x304)
AIR_MASS_FLOW_REF_KG_H = ("TC_AirFuel", "AirMassFlowRef_kg_per_h")
FUEL_MASS_FLOW_KG_H = ("TC_AirFuel", "FuelMassFlow_kg_per_h")
REF_STATUS = ("TC_AirFuel", "RefStatus")


def signal_at(can: dict | None, signal: tuple[str, str], t_s: np.ndarray) -> np.ndarray | None:
    """A decoded CAN signal held at the times ``t_s`` (s since the first message); None without it."""
    from resotherm.ingest.resample import sample_at

    table = (can or {}).get(signal[0])
    if table is None or table.height == 0 or signal[1] not in table.columns:
        return None
    return sample_at(table["t_s"].to_numpy(), table[signal[1]].to_numpy(), t_s)


def lambda_at(can: dict | None, t_s: np.ndarray) -> np.ndarray:
    """Exhaust lambda at ``t_s``, NaN wherever the sensor does not report valid (status 0) or is absent."""
    lam = signal_at(can, LAMBDA, t_s)
    status = signal_at(can, LAMBDA_STATUS, t_s)
    if lam is None or status is None:
        return np.full(np.shape(t_s), np.nan)
    return np.where((status == 0) & (lam > 0.0), lam, np.nan)


def take_rows(frame: pl.DataFrame, rows: np.ndarray) -> pl.DataFrame:
    """``frame[rows]`` as a new in-memory table, reading only those rows of a memory-mapped one (a gather over the
    whole frame would page in every column): consecutive rows are taken as slices."""
    rows = np.asarray(rows, dtype=np.int64)
    if rows.size == 0:
        return frame.clear()
    breaks = np.flatnonzero(np.diff(rows) != 1) + 1
    starts = np.concatenate([[0], breaks])
    ends = np.concatenate([breaks, [rows.size]])
    parts = [frame.slice(int(rows[s]), int(e - s)) for s, e in zip(starts, ends)]
    return pl.concat(parts, rechunk=True) if len(parts) > 1 else parts[0].rechunk()


def rows_matching(table: pl.DataFrame, keys: pl.DataFrame) -> pl.DataFrame:
    """The rows of ``table`` whose key columns (those of ``keys``) occur in ``keys``, read row by row: only the key
    columns of a memory-mapped table are scanned."""
    on = list(keys.columns)
    index = table.select(on).with_row_index("_row").join(keys.unique(), on=on, how="inner")["_row"].to_numpy()
    return take_rows(table, np.sort(index))
