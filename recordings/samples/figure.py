"""The README's figure (``docs/img/samples-wltp.png``) from a run of the README's first line.

Reads ``results/wltp-tipout/`` (the calibrated sample run) and draws, over the excerpt's tip-out into fuel
cut, the per-cycle trapped mass (raw from the resonance, the cycles rejected, filtered, and its 95 % band) of the first cylinder
and the turbine-inlet temperatures (the thermocouple, the model seen through the thermocouple's lag, the
model's gas, the look-up table). Needs matplotlib (the ``docs`` extra).

    .venv/bin/resotherm run --out results && .venv/bin/python recordings/samples/figure.py [--results results]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import polars as pl

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "img" / "samples-wltp.png"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=ROOT / "results")
    args = parser.parse_args()
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("error: resotherm: figure: needs matplotlib: .venv/bin/pip install -e '.[docs]'") from None
    folder = args.results / "wltp-tipout"
    if not (folder / "cycles.parquet").is_file() or not (folder / "temperatures.parquet").is_file():
        raise SystemExit(f"error: resotherm: figure: {folder}: no cycles.parquet and temperatures.parquet there; "
                         f"run the samples first: .venv/bin/resotherm run --out {args.results}")
    cycles = pl.read_parquet(folder / "cycles.parquet").filter(pl.col("cylinder") == 1).sort("cycle")
    temps = pl.read_parquet(folder / "temperatures.parquet")
    fig, (ax_m, ax_t) = plt.subplots(2, 1, figsize=(8.0, 5.2), sharex=True, constrained_layout=True)
    t, m, u = cycles["t_s"], cycles["mass_kg"] * 1e3, cycles["mass_u_kg"] * 1e3
    ax_m.fill_between(t, m - 1.96 * u, m + 1.96 * u, color="tab:blue", alpha=0.2, lw=0, label="filtered, 95 % band")
    raw, out = cycles["mass_raw_kg"] * 1e3, cycles["outlier"]
    ax_m.plot(t.filter(~out), raw.filter(~out), ".", color="0.3", ms=4, label="raw (resonance, eq. 1)")
    ax_m.plot(t.filter(out), raw.filter(out), "x", color="0.65", ms=4, label="rejected (in fuel cut: not excited)")
    ax_m.plot(t, m, "-", color="tab:blue", lw=1.6, label="filtered (eq. 16-19)")
    ax_m.set_ylabel("trapped mass, cyl. 1 (g)")
    ax_m.legend(loc="lower left", fontsize=8, frameon=False)
    ts = temps["t_s"]
    for col, label, style in (("t_turbine_measured_K", "thermocouple", dict(color="k", lw=2.0)),
                              ("t_turbine_sensor_model_K", "model, as the thermocouple sees it", dict(color="tab:red", lw=1.6)),
                              ("t_turbine_model_K", "model, gas (eq. 11)", dict(color="tab:red", lw=1.0, ls="--")),
                              ("t_turbine_lut_sensor_K", "look-up table (eq. 15)", dict(color="tab:green", lw=1.2, ls=":"))):
        if col in temps.columns and temps[col].null_count() < temps.height:
            ax_t.plot(ts, temps[col] - 273.15, label=label, **style)
    ax_t.set_ylabel("turbine inlet (degC)")
    ax_t.set_xlabel("time (s)")
    ax_t.legend(loc="lower left", fontsize=8, frameon=False)
    fig.suptitle("resotherm on the calibrated sample wltp-tipout.mcap: a tip-out into fuel cut", fontsize=10)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=100)
    print(f"wrote {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
