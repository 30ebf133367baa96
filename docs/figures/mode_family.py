"""Draws the figures of docs/mode-family.md from a simulated recording (matplotlib).

    .venv/bin/python docs/figures/mode_family.py            # simulate, run, draw into docs/img/
    .venv/bin/python docs/figures/mode_family.py --reuse    # draw from an earlier run in WORK

It writes the recording with ``resotherm simulate`` (the command is SIMULATE below), runs the pipeline on
it (``resotherm run``), then reads only what the tool writes: ``cycles.parquet`` and the simulator's truth
``rec.truth.parquet``. Nothing here recomputes the estimator's pooled evidence: figure B is a plain histogram
of the per-cycle line k_eff the stage writes (see the page's caption).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

from resotherm.stages.resonance import ResonanceParams  # noqa: E402
from resotherm.stages.trapped_mass import TrappedMassParams  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
ENGINE = "docs-mode-family-3"
SIMULATE = ["simulate", "--test", "steady", "--engine", ENGINE, "--points", "3", "--window-s", "4", "--settle-s", "3",
            "--seed", "5", "--acoustics", "realistic", "--cylinders", "1", "--bore-mm", "104", "--stroke-mm", "115",
            "--resolution-deg", "0.2", "--evo-deg", "125", "--ivc-deg", "-150"]
COLOURS = {"1,0": "tab:blue", "2,0": "tab:green", "drifting": "tab:orange", "fixed": "0.6", "other": "tab:red"}
SIZE, DPI = (9.0, 5.0), 100
MODES = ("1,0", "2,0")


def simulate_and_run(work: Path) -> None:
    work.mkdir(parents=True, exist_ok=True)
    resotherm = str(BIN / "resotherm")
    subprocess.run([resotherm, *SIMULATE, "--out", str(work / "rec.mcap"), "--quiet"], check=True)
    subprocess.run([resotherm, "run", str(work / "rec.mcap"), "--out", str(work / "out"), "--no-cache", "--rrd", "none",
                    "--quiet"], check=True)


def load(work: Path) -> pl.DataFrame:
    cycles = pl.read_parquet(work / "out" / "rec" / "cycles.parquet")
    truth = pl.read_parquet(work / "rec.truth.parquet").select("cylinder", "cycle", "f10_mid_Hz")
    return cycles.join(truth, on=["cylinder", "cycle"], how="left").sort("cylinder", "cycle")


def shade_ramps(ax, table: pl.DataFrame) -> None:
    """Shades the cycles where the speed moves by more than 0.2 % a cycle: the ramps between operating points."""
    speed = table["speed_rpm"].to_numpy()
    c = table["cycle"].to_numpy()
    moving = np.r_[False, np.abs(np.diff(speed)) / speed[:-1] > 0.002]
    ax.fill_between(c, 0, 1, where=moving, step="mid", color="0.92", lw=0, zorder=0,
                    transform=ax.get_xaxis_transform())


def per_line(table: pl.DataFrame):
    k = np.array(table["lines_k_eff"].to_list(), dtype=float)
    labels = np.array([s.split(";") for s in table["lines_mode"].to_list()])
    cycle = np.broadcast_to(table["cycle"].to_numpy()[:, None], k.shape)
    return cycle, k, labels


def figure_a(table: pl.DataFrame, out: Path) -> None:
    cycle, k, labels = per_line(table)
    fig, ax = plt.subplots(figsize=SIZE, dpi=DPI)
    for label in ("fixed", "other", "drifting", "2,0", "1,0"):
        m = (labels == label) & np.isfinite(k)
        ax.scatter(cycle[m], k[m], s=6, color=COLOURS[label], label=f"{label} ({m.sum()})", zorder=3 if label in MODES else 2)
    c = table["cycle"].to_numpy()
    k10 = table["family_k_eff"].to_numpy()
    ax.plot(c, k10, color="k", lw=1.2, label="family_k_eff")
    ax.plot(c, k10 * table["family_ratio"].to_numpy(), color="k", lw=1.2, ls="--", label="family_k_eff x family_ratio")
    shade_ramps(ax, table)
    ax.set_yscale("log")
    ax.set_yticks([1.5, 2, 2.5, 3, 4, 5, 6, 8])
    ax.get_yaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.set_ylim(1.1, 9)
    ax.set_xlabel("cycle")
    ax.set_ylabel("line k_eff (median over the window)")
    ax.set_title(f"{ENGINE}: every candidate line's k_eff per cycle, by lines_mode")
    ax.legend(loc="upper left", fontsize=8, ncol=4, markerscale=2)
    fig.tight_layout()
    fig.savefig(out / "mode-family-lines.png")
    plt.close(fig)


def admissible(table: pl.DataFrame) -> tuple[float, float]:
    """The admissible (1,0) k_eff range at the bracket's mass, median over cycles: k_b_range widened by the bracket."""
    lo_kb, hi_kb = ResonanceParams().k_b_range
    lo, hi = table["mass_bracket_lo_kg"].to_numpy(), table["mass_bracket_hi_kg"].to_numpy()
    centre = np.sqrt(lo * hi)
    return (float(np.nanmedian(lo_kb * np.sqrt(centre / hi))), float(np.nanmedian(hi_kb * np.sqrt(centre / lo))))


def figure_b(table: pl.DataFrame, out: Path) -> None:
    _, k, labels = per_line(table)
    finite = np.isfinite(k) & (k > 0)
    edges = np.exp(np.arange(np.log(1.0), np.log(12.0) + 0.01, 0.01))  # the estimator's 1 % bins
    fig, ax = plt.subplots(figsize=SIZE, dpi=DPI)
    lo, hi = admissible(table)
    ax.axvspan(lo, hi, color="tab:blue", alpha=0.12, label=f"admissible (1,0) k_eff {lo:.2f}-{hi:.2f}")
    r_lo, r_hi = TrappedMassParams().family_ratio_range
    k10 = float(np.nanmedian(table["family_k_eff"].to_numpy()))
    ax.axvspan(k10 * r_lo, k10 * r_hi, color="tab:green", alpha=0.08, label=f"(2,0) partner range {r_lo}-{r_hi} x")
    ax.hist(k[finite], bins=edges, color="0.55", label=f"all candidate lines ({finite.sum()})")
    member = finite & np.isin(labels, MODES)
    ax.hist(k[member], bins=edges, color="tab:blue", alpha=0.8, label=f"lines labelled 1,0 or 2,0 ({member.sum()})")
    ax.axvline(k10, color="k", lw=1.2, label=f"family_k_eff {k10:.3f} (median)")
    ratio = float(np.nanmedian(table["family_ratio"].to_numpy()))
    if np.isfinite(ratio):
        ax.axvline(k10 * ratio, color="k", lw=1.2, ls="--", label=f"x family_ratio {ratio:.3f} (median)")
    ax.set_xscale("log")
    ax.set_xticks([1.5, 2, 2.5, 3, 4, 5, 6, 8, 10])
    ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.set_xlim(1.1, 11)
    ax.set_xlabel("line k_eff (median over the window, per cycle)")
    ax.set_ylabel("lines per 1 % bin")
    ax.set_title(f"{ENGINE}: lines_k_eff of all cycles, each line counted once")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "mode-family-histogram.png")
    plt.close(fig)


def figure_c(table: pl.DataFrame, out: Path) -> None:
    c = table["cycle"].to_numpy()
    ratio = table["line_Hz"].to_numpy() / table["f10_mid_Hz"].to_numpy()
    mode = table["mode"].fill_null("").to_numpy()
    reason = table["resonance_reason"].fill_null("").to_numpy()
    fig, (ax, aw) = plt.subplots(2, 1, figsize=SIZE, dpi=DPI, sharex=True, height_ratios=(2, 1))
    for label, m, colour in (("read as 1,0", mode == "1,0", COLOURS["1,0"]), ("read as 2,0", mode == "2,0", COLOURS["2,0"])):
        ax.scatter(c[m], ratio[m], s=8, color=colour, label=f"{label} ({m.sum()})", zorder=3)
    for r, marker in (("not_excited", "x"), ("mode_unconfirmed", "+"), ("not_gas_following", "1"), ("few_slices", "v"),
                      ("impossible_temperature", "^"), ("outside_mass_bracket", "s")):
        m = reason == r
        if m.any():
            ax.scatter(c[m], ratio[m], s=14, marker=marker, color="0.4", lw=0.8, label=f"{r} ({m.sum()})")
    ax.axhline(1.0, color="k", lw=0.8)
    shade_ramps(ax, table)
    shade_ramps(aw, table)
    ax.set_yscale("log")
    ax.set_yticks([0.6, 0.8, 1.0, 1.25, 1.6, 2, 3])
    ax.get_yaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.set_ylim(0.5, 3.3)
    ax.set_ylabel("line_Hz / true f10 at 115 deg")
    ax.set_title(f"{ENGINE}: the line each cycle shows against the simulator's (1,0), and the window")
    ax.legend(loc="upper left", fontsize=7, ncol=4, markerscale=1.5)
    lo, hi = table["window_lo_deg"].to_numpy(), table["window_hi_deg"].to_numpy()
    aw.fill_between(c, lo, hi, step="mid", color="tab:blue", alpha=0.35, lw=0)
    aw.set_ylabel("window, deg aTDC")
    aw.set_xlabel("cycle")
    aw.set_ylim(40, 125)
    fig.tight_layout()
    fig.savefig(out / "mode-family-read.png")
    plt.close(fig)


def numbers(table: pl.DataFrame) -> None:
    """The figures' numbers, for the page's captions."""
    f10 = table["f10_mid_Hz"].to_numpy()
    lines = np.array(table["lines_Hz"].to_list(), dtype=float)
    strongest = lines[:, 0]
    print("cycles", table.height, "family_k_eff median", np.nanmedian(table["family_k_eff"]),
          "range", np.nanmin(table["family_k_eff"]), np.nanmax(table["family_k_eff"]),
          "family_ratio median", np.nanmedian(table["family_ratio"].to_numpy()),
          "family_share median", np.nanmedian(table["family_share"].to_numpy()))
    print("strongest line within 10 % of the true f10:", np.mean(np.abs(strongest / f10 - 1) < 0.10))
    any10 = np.any(np.abs(lines / f10[:, None] - 1) < 0.10, axis=1)
    print("some candidate within 10 % of the true f10:", np.mean(any10))
    ratio = table["line_Hz"].to_numpy() / f10
    mode = table["mode"].fill_null("").to_numpy()
    print("modes", dict(zip(*np.unique(mode, return_counts=True))))
    print("reasons", dict(zip(*np.unique(table["resonance_reason"].fill_null("valid").to_numpy(), return_counts=True))))
    for m in MODES:
        r = ratio[mode == m]
        if r.size:
            print(m, "line_Hz / f10 percentiles 5 50 95:", np.percentile(r, [5, 50, 95]))
    print("window lo/hi median", np.nanmedian(table["window_lo_deg"]), np.nanmedian(table["window_hi_deg"]))
    print("admissible (1,0) k_eff", admissible(table))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "resotherm-mode-family", help="where the recording and the run go")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "img", help="where the PNGs go")
    parser.add_argument("--reuse", action="store_true", help="draw from an earlier run in --work")
    args = parser.parse_args()
    if not args.reuse:
        simulate_and_run(args.work)
    table = load(args.work)
    args.out.mkdir(parents=True, exist_ok=True)
    figure_a(table, args.out)
    figure_b(table, args.out)
    figure_c(table, args.out)
    numbers(table)


if __name__ == "__main__":
    main()
