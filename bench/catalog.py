"""Benchmark: a per-night aggregate over a catalogue of 1,000 recordings x 342 points (synthetic rows).

Writes (once, into ``bench/out/catalog/``) 1,000 ``points/<stem>.parquet`` and ``recordings/<stem>.parquet``
files with the catalogue's own schema (``resotherm.runner.catalog``), 4 cells over 250 nights, then times, each as
the best of 3: the per-night, per-cell mean |error| of model and LUT and the point count, with polars
(``scan_parquet`` over the glob) and with DuckDB (``select ... from 'points/*.parquet'``); and the join of
the two tables for the thermocouple residual per night. Goal: under 1 s for the per-night aggregate.

    .venv/bin/python bench/catalog.py [--recordings 1000] [--points 342]
"""

from __future__ import annotations

import sys
from pathlib import Path

# bench/ingest.py is named like the package it measures: keep this folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse  # noqa: E402
import datetime as dt  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

from resotherm.runner.catalog import POINT_SCHEMA, RECORDING_SCHEMA, SCHEMA_VERSION  # noqa: E402

OUT = Path(__file__).resolve().parent / "out" / "catalog"


def synthesise(root: Path, n_rec: int, n_pts: int) -> None:
    rng = np.random.default_rng(0)
    (root / "points").mkdir(parents=True, exist_ok=True)
    (root / "recordings").mkdir(parents=True, exist_ok=True)
    kinds = np.array(["nominal", "SOI", "EGR", "p_int", "p_rail"])
    for i in range(n_rec):
        stem = f"rec{i:05d}"
        cell = f"TC0{i % 4 + 1}"
        started = dt.datetime(2026, 1, 1, 20, tzinfo=dt.timezone.utc) + dt.timedelta(days=i // 4)
        measured = rng.uniform(500.0, 1000.0, n_pts)
        model = measured * (1 + rng.normal(0, 0.01, n_pts))
        lut = measured * (1 + rng.normal(0, 0.05, n_pts))
        pts = pl.DataFrame({
            "schema_version": SCHEMA_VERSION, "recording": stem, "content_sha256": f"{i:064x}", "cell_id": cell, "engine_id": "E1",
            "started_at": started, "night": started.date(), "point_id": [f"P{k:03d}" for k in range(n_pts)],
            "kind": kinds[rng.integers(0, 5, n_pts)], "cluster": rng.integers(1, 13, n_pts), "speed_rpm": rng.uniform(1000, 3000, n_pts),
            "bmep_bar": rng.uniform(2, 20, n_pts), "measured_K": measured, "model_K": model, "lut_K": lut,
            "err_model_pct": 100 * (model / measured - 1), "err_lut_pct": 100 * (lut / measured - 1), "lut_adapted_K": lut,
            "err_lut_adapted_pct": 100 * (lut / measured - 1)}).cast(POINT_SCHEMA)
        pts.write_parquet(root / "points" / f"{stem}.parquet")
        row = {k: None for k in RECORDING_SCHEMA} | {"schema_version": SCHEMA_VERSION, "recording": stem, "cell_id": cell,
                                                   "started_at": started, "night": started.date(), "status": "ok",
                                                   "thermocouple_residual_mean_K": float(rng.normal(0, 2)),
                                                   "valid_share": float(rng.uniform(0.6, 0.9))}
        pl.DataFrame([row], schema=RECORDING_SCHEMA).write_parquet(root / "recordings" / f"{stem}.parquet")


def best_of(f, n: int = 3) -> tuple[float, object]:
    times, out = [], None
    for _ in range(n):
        t0 = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recordings", type=int, default=1000)
    parser.add_argument("--points", type=int, default=342)
    args = parser.parse_args()
    root = OUT / f"{args.recordings}x{args.points}" / "catalog"
    if not (root / "points").exists() or len(list((root / "points").glob("*.parquet"))) != args.recordings:
        t0 = time.perf_counter()
        synthesise(root, args.recordings, args.points)
        print(f"wrote {args.recordings} recordings x {args.points} points in {time.perf_counter() - t0:.1f} s")
    glob = str(root / "points" / "*.parquet")
    size = sum(p.stat().st_size for p in (root / "points").glob("*.parquet")) / 1e6
    t_pl, res_pl = best_of(lambda: pl.scan_parquet(glob).group_by("night", "cell_id").agg(
        pl.len().alias("n"), pl.col("err_model_pct").abs().mean().alias("model"),
        pl.col("err_lut_pct").abs().mean().alias("lut")).sort("night", "cell_id").collect())
    print(f"catalogue: {args.recordings * args.points} points in {args.recordings} files ({size:.0f} MB)")
    print(f"per-night aggregate, polars: {t_pl:.3f} s ({res_pl.height} groups)  goal < 1 s -> {'met' if t_pl < 1 else 'not met'}")
    try:
        import duckdb
    except ImportError:
        print("duckdb not installed: pip install duckdb")
        return
    con = duckdb.connect()
    sql = (f"select night, cell_id, count(*) as n, avg(abs(err_model_pct)) as model, avg(abs(err_lut_pct)) as lut "
           f"from '{glob}' group by night, cell_id order by night, cell_id")
    t_db, res_db = best_of(lambda: con.sql(sql).pl())
    print(f"per-night aggregate, DuckDB: {t_db:.3f} s ({res_db.height} groups)  goal < 1 s -> {'met' if t_db < 1 else 'not met'}")
    assert res_db["n"].to_list() == res_pl["n"].to_list()
    rec_glob = str(root / "recordings" / "*.parquet")
    t_join, _ = best_of(lambda: pl.scan_parquet(glob).group_by("recording").agg(pl.col("err_model_pct").abs().mean())
                        .join(pl.scan_parquet(rec_glob).select("recording", "night", "thermocouple_residual_mean_K"), on="recording")
                        .group_by("night").agg(pl.all().exclude("recording").mean()).collect())
    print(f"points x recordings join per night, polars: {t_join:.3f} s")


if __name__ == "__main__":
    main()
