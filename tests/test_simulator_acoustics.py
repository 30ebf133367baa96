"""``resotherm simulate --acoustics``: classic stays the recordings of before, realistic is as hard as measured traces.

The realistic acoustics (``recordings/simulator/trace.py``, constants ``engine.RealisticAcoustics``) must reproduce
what the method notes (contract 1.2) report from measured engines: the strongest post-combustion line is not the
(1,0), the (1,0) stands only 1.5-3 x above its band at the mirrored compression angles, the (2,0) sits at a
bowl-shifted ratio, the ADC is 12-16 bits.
"""

import dataclasses
import hashlib
import json

import numpy as np
import polars as pl
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from resotherm.cli import app
from resotherm.ingest import contract
from resotherm.recordings.simulator.cycle import CycleInputs, solve_cycles
from resotherm.recordings.simulator.engine import Engine, RealisticAcoustics, hidden_constants
from resotherm.recordings.simulator.trace import (
    ADC_STEP_BAR, BESSEL_10, BESSEL_20, TraceLayout, comp_frequency_factor, cubic_resample, early_distortion,
    mode10_frequency_Hz, reference_f10_Hz, synthesize,
)
from resotherm.recordings.simulator.writer import SimulationOptions, simulate, truth_paths

# sha256 of this recording's MCAP: the classic acoustics stay what they were before --acoustics came (efa9120). Issue 32
# changed the simulator's exhaust (the probe installation and its sheet, Woschni's gas-exchange constant after EVO), not
# its acoustics; the hash is this one since (before it: 3becce38e155...). Issue 32's exhaust stroke then drew each
# engine's gas-exchange heat transfer over Woschni's (the residual gas moves, and the trapped mass with it), again not
# the acoustics (before it: 807b916e04fc...)
CLASSIC_ARGS = dict(test="free", duration_s=2.0, engine="acoustic-probe", seed=3)
CLASSIC_SHA256 = "29cf17fb8ce19014332729683e7fe53f2b9df32d3072ddc1162c7e5c2a00b366"
SPEED = 2000.0
DT = 0.1 / (6.0 * SPEED)  # s per sample at 0.1 deg


def inputs(B, misfire=False):
    full = lambda v: np.full(B, float(v))  # noqa: E731
    return CycleInputs(speed_rpm=full(SPEED), p_int_Pa=full(1.5e5), T_int_K=full(315.0), egr_fraction=full(0.1),
                       fuel_kg=full(22e-6), soi_deg=full(-4.0), p_rail_Pa=full(1000e5), p_exh_Pa=full(1.7e5),
                       T_wall_K=full(450.0), T_residual_K=full(800.0), misfire=np.full(B, misfire))


def acoustic_part(engine, B=48, acoustics="realistic", misfire=False, seed=1):
    """The synthesised trace minus the thermodynamic pressure, the trace itself, the cycle solution and the extras."""
    x = inputs(B, misfire)
    sol = solve_cycles(engine, x)
    layout = TraceLayout()
    trace, extras = synthesize(engine, sol, x.speed_rpm, np.ones(B, int), np.zeros(B), np.random.default_rng(seed),
                               layout, 0.0, 1, acoustics)
    smooth = cubic_resample(sol.p_Pa * 1e-5, sol.theta_deg, layout.theta_deg)
    return trace - smooth, trace, sol, extras, layout.theta_deg


def quiet(name, **realistic):
    """The engine without instrument lines and sensor noise, its realistic constants replaced by ``realistic``."""
    h = hidden_constants(name)
    return Engine(name, hidden_override=dataclasses.replace(
        h, mount_line_bar=0.0, mount_line2_bar=0.0, noise_band_bar=0.0, sensor_noise_bar=0.0, gain=(1.0,) * 6,
        poor_excitation_share=0.0, realistic=dataclasses.replace(h.realistic, **realistic)))


def band_amplitude(signal, theta, centre_deg, f_Hz, width_deg=16.0, rel=0.05):
    """Per row, the largest Hann-slice amplitude (bar) between (1 -+ rel) f_Hz over ``width_deg`` around ``centre_deg``."""
    sel = np.abs(theta - centre_deg) <= width_deg / 2.0
    seg = signal[:, sel] - signal[:, sel].mean(axis=1, keepdims=True)
    w = np.hanning(seg.shape[1])
    t = np.arange(seg.shape[1]) * DT
    f = np.asarray(f_Hz, dtype=float)[:, None] * np.linspace(1.0 - rel, 1.0 + rel, 11)[None, :]
    lock = np.exp(-2j * np.pi * f[:, :, None] * t[None, None, :])
    return np.abs((lock * (seg * w)[:, None, :]).sum(axis=2)).max(axis=1) * 2.0 / w.sum()


def peak_Hz(signal, lo_Hz, hi_Hz, n=1 << 17):
    """The strongest line between lo and hi of one row (Hann, zero-padded, parabolic interpolation)."""
    spec = np.abs(np.fft.rfft((signal - signal.mean()) * np.hanning(signal.size), n))
    f = np.fft.rfftfreq(n, DT)
    band = np.flatnonzero((f >= lo_Hz) & (f <= hi_Hz))
    k = band[int(np.argmax(spec[band]))]
    a, b, c = np.log(spec[k - 1:k + 2])
    return f[k] + 0.5 * (a - c) / (a - 2 * b + c) * (f[1] - f[0])


def read_blocks(path):
    Pressure = contract.contract_message_classes()[contract.PRESSURE_SCHEMA]
    with open(path, "rb") as f:
        rows = [Pressure.FromString(m.data) for _, _, m in make_reader(f).iter_messages(topics=[contract.PRESSURE_TOPIC])]
    return {(m.cylinder, m.cycle): np.frombuffer(m.samples, "<f4") for m in rows}


# ---------------------------------------------------------------- classic: the recordings of before
def test_classic_is_bit_identical_to_the_simulator_before_the_option(tmp_path):
    out = tmp_path / "classic.mcap"
    simulate(SimulationOptions(out=out, **CLASSIC_ARGS))  # the default acoustics
    assert hashlib.sha256(out.read_bytes()).hexdigest() == CLASSIC_SHA256
    assert json.loads(truth_paths(out)["sim"].read_text())["acoustics"] == "classic"


def test_realistic_constants_are_drawn_after_the_others_within_their_ranges():
    names = [f"acoustics-{i}" for i in range(300)]
    drawn = [hidden_constants(n).realistic for n in names]
    assert all(hidden_constants(n).realistic == d for n, d in zip(names, drawn))  # the name alone decides
    assert RealisticAcoustics() == Engine("x", hidden_override=dataclasses.replace(
        hidden_constants("x"), realistic=RealisticAcoustics())).hidden.realistic
    get = lambda k: np.array([getattr(d, k) for d in drawn])  # noqa: E731
    ratio = get("struct_ratio")
    assert np.all(((ratio >= 2.2) & (ratio <= 3.2)) | ((ratio >= 1.15) & (ratio <= 1.45)))
    assert 0.15 < np.mean(ratio < 2.0) < 0.45  # some engines' structural line lies between the (1,0) and the (2,0)
    assert np.all((get("struct_gain") >= 1.5) & (get("struct_gain") <= 4.0)) and np.all(np.abs(get("struct_drift")) <= 0.03)
    comp = get("comp_ratio")
    assert np.all((comp >= 0.8) & (comp <= 1.3))
    deficit = get("early_deficit")
    assert 0.3 < np.mean(deficit > 0) < 0.5 and np.all((deficit == 0) | ((deficit >= 0.05) & (deficit <= 0.15)))
    assert np.all((get("clean_from_deg") >= 80) & (get("clean_from_deg") <= 110))
    assert np.all((get("mode20_freq_ratio") >= 1.49) & (get("mode20_freq_ratio") <= 1.62))
    gain20 = get("mode20_gain")
    assert 0.45 < np.mean(gain20 > 0) < 0.75 and np.all((gain20 == 0) | ((gain20 >= 0.2) & (gain20 <= 0.8)))
    assert set(get("adc_bits")) == {12, 13, 14, 15, 16}
    assert np.all((get("adc_full_scale_bar") >= 200) & (get("adc_full_scale_bar") <= 250))


# ---------------------------------------------------------------- realistic
@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("acoustics")
    paths = {}
    for acoustics in ("classic", "realistic"):
        out = d / f"{acoustics}.mcap"
        args = ["simulate", "--test", "free", "--duration-s", "2", "--engine", "acoustic-probe", "--seed", "5",
                "--acoustics", acoustics, "--out", str(out), "--quiet"]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        paths[acoustics] = out
    return paths


def _strongest_is_mode10(path, truth):
    blocks = read_blocks(path)
    theta = -360.0 + 0.1 * np.arange(7200)
    win = (theta >= 90.0) & (theta <= 140.0)
    hits = []
    for row in truth.iter_rows(named=True):
        p = blocks[(row["cylinder"], row["cycle_counter"])][win].astype(float)
        p -= np.polyval(np.polyfit(theta[win], p, 3), theta[win])  # the thermodynamic pressure
        f = peak_Hz(p, 2000.0, 0.8 * 3.0 * row["speed_rpm"] / 0.1, n=1 << 14)
        hits.append(abs(f / row["f10_mid_Hz"] - 1.0) < 0.08)
    return np.array(hits)


def test_realistic_recording_the_strongest_expansion_line_is_not_the_mode(recording):
    truth = {k: pl.read_parquet(truth_paths(p)["truth"]) for k, p in recording.items()}
    assert json.loads(truth_paths(recording["realistic"])["sim"].read_text())["acoustics"] == "realistic"
    # the cycle solution and the (1,0) truth are the same with either acoustics
    for col in ("mass_true_kg", "f10_mid_Hz", "t_exh_cyl_true_K"):
        assert np.array_equal(truth["classic"][col].to_numpy(), truth["realistic"][col].to_numpy()), col
    classic = _strongest_is_mode10(recording["classic"], truth["classic"])
    realistic = _strongest_is_mode10(recording["realistic"], truth["realistic"])
    assert classic.mean() > 0.6  # the easy acoustics: the (1,0) mostly wins
    assert realistic.mean() < 0.2, realistic.mean()  # measured: another line in > 90 % of cycles


@pytest.mark.parametrize("name", ["acoustic-probe", "x1", "e3"])
def test_realistic_mode10_stands_only_a_little_above_its_compression_band(name):
    engine = Engine(name)
    signal, _, _, extras, theta = acoustic_part(engine)
    f10 = extras.f10_mid_Hz
    expansion = np.median([band_amplitude(signal, theta, c, f10) for c in (100.0, 115.0, 130.0)], axis=0)
    compression = np.median([band_amplitude(signal, theta, -c, f10) for c in (100.0, 115.0, 130.0)], axis=0)
    ratio = np.median(expansion) / np.median(compression)
    assert 1.3 <= ratio <= 4.0, ratio
    classic, _, _, _, _ = acoustic_part(engine, acoustics="classic")
    easy = (np.median([band_amplitude(classic, theta, 115.0, f10)]) / np.median([band_amplitude(classic, theta, -115.0, f10)]))
    assert easy > 2.0 * ratio  # classic: the mode stands far above


def test_realistic_adc_step_is_the_drawn_bits_over_the_full_scale():
    for name in ("acoustic-probe", "x1"):
        engine = Engine(name)
        ra = engine.hidden.realistic
        _, trace, _, _, theta = acoustic_part(engine, B=8)
        steps = trace.astype(np.float64) / ra.adc_step_bar
        assert np.max(np.abs(steps - np.round(steps))) < 0.02
        assert 0.3 < np.mean(np.round(steps) % 2 == 1) < 0.7  # odd multiples: the step is not a coarser one
        assert ra.adc_step_bar == pytest.approx(ra.adc_full_scale_bar / 2**ra.adc_bits)
        assert ra.adc_step_bar != ADC_STEP_BAR
    _, classic, _, _, _ = acoustic_part(Engine("x1"), B=4, acoustics="classic")
    assert np.max(np.abs(classic / ADC_STEP_BAR - np.round(classic / ADC_STEP_BAR))) < 1e-3


def test_realistic_mode20_sits_at_the_drawn_bowl_shifted_ratio():
    engine = quiet("cell-A", struct_gain=0.0, comp_gain=0.0, comp_noise_share=0.0, dropout_share=0.0, mode20_gain=0.6)
    ra = engine.hidden.realistic
    assert abs(ra.mode20_freq_ratio - BESSEL_20 / BESSEL_10) > 0.03  # drawn 1.49-1.62, a flat chamber's 1.659
    signal, _, _, extras, theta = acoustic_part(engine, B=6)
    win = (theta >= 110.0) & (theta < 130.0)
    for i in range(signal.shape[0]):
        f10 = peak_Hz(signal[i, win], 0.85 * extras.f10_mid_Hz[i], 1.15 * extras.f10_mid_Hz[i])
        f20 = peak_Hz(signal[i, win], 1.4 * f10, 1.75 * f10)
        assert f20 / f10 == pytest.approx(ra.mode20_freq_ratio, rel=0.01)


def test_realistic_structural_line_is_fixed_and_the_compression_line_moves_against_the_gas():
    # the structural line alone: its frequency moves by at most 3 % while the gas cools by a third
    engine = quiet("x1", comp_gain=0.0, comp_noise_share=0.0, mode20_gain=0.0, dropout_share=0.0, struct_gain=4.0)
    ra = engine.hidden.realistic
    signal, _, sol, _, theta = acoustic_part(engine, B=4)
    f_s = ra.struct_ratio * reference_f10_Hz(engine)
    early, late = (theta >= 30.0) & (theta < 60.0), (theta >= 120.0) & (theta < 150.0)
    for i in range(4):
        a, b = (peak_Hz(signal[i, sel], 0.9 * f_s, 1.1 * f_s) for sel in (early, late))
        assert abs(b / a - 1.0) <= 0.03
    T = sol.T_K[0]
    assert T[np.argmin(np.abs(sol.theta_deg - 135.0))] < 0.8 * T[np.argmin(np.abs(sol.theta_deg - 45.0))]
    # the compression line, motored: stronger in the compression stroke, its frequency falling while the gas heats
    engine = quiet("x1", struct_gain=0.0, comp_noise_share=0.0, comp_slope=0.25)
    signal, _, sol, _, theta = acoustic_part(engine, B=4, misfire=True)
    f_c = engine.hidden.realistic.comp_ratio * reference_f10_Hz(engine)
    first, last = (theta >= -150.0) & (theta < -110.0), (theta >= -50.0) & (theta < -10.0)
    for i in range(4):
        fa, fb = (peak_Hz(signal[i, sel], 0.8 * f_c, 1.2 * f_c) for sel in (first, last))
        assert fb < 0.95 * fa
    at = lambda deg: f_c * comp_frequency_factor(engine, np.array([deg]))[0] * np.ones(4)  # noqa: E731
    compression, expansion = (band_amplitude(signal, theta, deg, at(deg), 30.0) for deg in (-120.0, 120.0))
    assert np.all(expansion < 0.75 * compression) and np.all(compression > 0.01)
    assert comp_frequency_factor(engine, np.array([-20.0]))[0] < comp_frequency_factor(engine, np.array([-140.0]))[0]


def test_realistic_early_mode10_is_below_draper_until_it_is_clean():
    name = "cell-A"
    ra = hidden_constants(name).realistic
    assert ra.early_deficit > 0.0
    theta = np.array([20.0, 50.0, ra.clean_from_deg - 1.0, ra.clean_from_deg + 1.0, 115.0])
    factor = early_distortion(ra, theta)
    assert factor[0] == pytest.approx(1.0 - ra.early_deficit) and np.all(np.diff(factor[:4]) > 0.0)
    assert factor[3] - factor[2] > 0.4 * ra.early_deficit and factor[-1] == 1.0  # the step; clean at 115 deg
    engine = quiet(name, struct_gain=0.0, comp_gain=0.0, comp_noise_share=0.0, mode20_gain=0.0, dropout_share=0.0)
    signal, _, sol, extras, th = acoustic_part(engine, B=4)
    f_draper = mode10_frequency_Hz(engine, sol)
    early, late = (th >= 45.0) & (th < 65.0), (th >= 110.0) & (th < 130.0)
    at = lambda lo, hi: f_draper[:, (sol.theta_deg >= lo) & (sol.theta_deg < hi)].mean(axis=1)  # noqa: E731
    for i in range(4):
        assert peak_Hz(signal[i, early], 0.6 * at(45, 65)[i], 1.2 * at(45, 65)[i]) < (1.0 - 0.5 * ra.early_deficit) * at(45, 65)[i]
        assert peak_Hz(signal[i, late], 0.8 * at(110, 130)[i], 1.2 * at(110, 130)[i]) == pytest.approx(at(110, 130)[i], rel=0.015)


def test_unknown_acoustics_is_refused(tmp_path):
    result = CliRunner().invoke(app, ["simulate", "--test", "free", "--duration-s", "1", "--acoustics", "loud",
                                      "--out", str(tmp_path / "x.mcap"), "--quiet"])
    assert result.exit_code != 0 and "acoustics" in result.output


def test_the_simulators_can_packer_is_cantools_own_encoding_of_the_dbc():
    """The simulator parses the DBC with cantools itself (not the reader's contract module) and its vectorised packer
    gives cantools' encode_message bytes for the same physical values (rounded to the raw step as an ECU sends them)."""
    import ast
    import inspect

    from resotherm.recordings.simulator import can

    tree = ast.parse(inspect.getsource(can))
    imported = {a.name for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not any("contract" in m for m in imported if m), imported
    db = can.dbc_database()
    rng = np.random.default_rng(31)
    n = 50
    for message in db.messages:
        values = {s.name: rng.uniform(s.minimum if s.minimum is not None else 0.0,
                                      s.maximum if s.maximum is not None else 1.0, n) for s in message.signals}
        raw = {k: np.rint((v - message.get_signal_by_name(k).offset) / message.get_signal_by_name(k).scale)
               for k, v in values.items()}
        phys = {k: r * message.get_signal_by_name(k).scale + message.get_signal_by_name(k).offset for k, r in raw.items()}
        payload = can.encode(message.frame_id, phys, n)
        for i in range(n):
            expected = db.encode_message(message.frame_id, {k: float(v[i]) for k, v in phys.items()}, strict=False)
            assert payload[i].tobytes() == expected, (message.name, i)
