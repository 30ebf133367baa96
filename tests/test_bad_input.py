"""A corpus of bad recordings through ``resotherm run``: each case alone, with its outcome pinned in ``EXPECTED``, and all
of them in one batch beside a good one.

Each bad file either fails alone (exit status 1, one ``error: <file>: <channel>: <what>`` line, ``error.txt`` and
nothing else in its folder) or, where the data can be recovered, is processed (exit status 0, the full set of outputs)
and says what was lost (``recording.json`` lists each problem with its channel, ``summary.json`` counts them).
Never a traceback, never a lost good recording; the batch exits 1.
"""

import json
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import mcap_factory as mf
from resotherm.ingest import contract
from resotherm.cli import app

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "samples" / "steady-2pt.mcap"
MAGIC = b"\x89MCAP0\r\n"
ENGINE = {"cylinders": "4", "bore_mm": "73.5", "stroke_mm": "88.3", "conrod_mm": "140.5", "compression_ratio": "17",
          "firing_order": "1-3-4-2", "evo_deg": "150", "ivc_deg": "-150"}

PRESSURE, AUTOMATION, CAN = contract.PRESSURE_TOPIC, contract.AUTOMATION_TOPIC, contract.CAN_TOPIC
# what a recording that was processed leaves in its folder (with --rrd none)
FULL = {"blocks.parquet", "cycles.parquet", "manifest.json", "points.csv", "points.parquet", "recording.json", "report.html",
        "summary.json", "temperatures.parquet", "windows.parquet"}
FAILED_FILES = {"error.txt"}


@dataclass(frozen=True)
class Outcome:
    """What ``resotherm run <case>.mcap`` does. ``exit`` 1: failed, one ``error: <file>: <channel>: ...`` line holding
    ``words``, only ``error.txt`` in the folder. ``exit`` 0: recovered, the full set, and a problem of ``kind`` on
    ``channel`` whose detail holds ``words`` in ``recording.json`` (counted in ``summary.json``). ``{size}`` in a word:
    the file's length in bytes. ``xfail``: today's outcome is wrong, why (strict: the fix makes the test pass)."""

    exit: int
    channel: str
    words: tuple[str, ...]
    kind: str | None = None
    xfail: str | None = None


CUT_BEFORE_CHANNEL = Outcome(1, PRESSURE, ("the file is cut at byte {size}", "before its pressure channel is defined"))
NO_FOOTER = Outcome(0, "-", ("the file ends without a footer",), "truncated")
CUT_CHUNK = Outcome(0, "-", ("record 0x06 of", "runs past the end of the file"), "truncated")
EXPECTED: dict[str, Outcome] = {
    "empty": Outcome(1, "-", ("the file is empty",)),
    "wrong-magic": Outcome(1, "-", ("not an MCAP file", "bad magic")),
    "only-header": CUT_BEFORE_CHANNEL,
    # the small file: header, schema, channel, metadata (4 records) before its pressure channel; then every cut keeps
    # the chunk of 8 blocks and loses only what follows it (indexes, summary, footer)
    **{f"cut-record-{k:02d}": CUT_BEFORE_CHANNEL for k in range(4)},
    **{f"cut-record-{k:02d}": NO_FOOTER for k in range(4, 19)},
    **{f"cut-random-{k}": CUT_CHUNK for k in range(4)},
    "crc-flipped": Outcome(0, "-", ("fails its CRC", "its messages are skipped"), "crc"),
    "chunk-beyond-file": Outcome(0, "-", ("record 0x06 declares 1099511627776 bytes", "limit"), "corrupt"),
    "unknown-compression": Outcome(0, "-", ("uses unknown compression 'xxxx'", "skipped"), "compression"),
    "schema-other-encoding": Outcome(1, PRESSURE, ("message encoding 'ros2'", "the contract says 'protobuf'")),
    "payload-not-protobuf": Outcome(0, PRESSURE, ("1 messages that do not parse", "skipped"), "unparsable"),
    "automation-not-schema": Outcome(0, AUTOMATION, ("do not follow testpoint.schema.json", "skipped"), "invalid"),
    "metadata-missing-key": Outcome(1, "metadata engine", ("the 'engine' metadata has no 'bore_mm'",)),
    "inconsistent-samples": Outcome(0, PRESSURE, ("1 blocks", "do not span the 720 deg cycle", "skipped"), "bad-block-span"),
    "nan-and-inf": Outcome(0, PRESSURE, ("8 blocks with NaN or infinite samples",), "non-finite"),
    "dbc-not-parsing": Outcome(0, CAN, ("the attached testcell.dbc does not parse", "decoded with the contract's DBC"),
                               "dbc-unparsable"),
}


def record_boundaries(data: bytes) -> list[int]:
    """Offsets where a top-level record starts (after the magic), up to the footer."""
    pos, out = len(MAGIC), []
    while pos + 9 <= len(data) - len(MAGIC):
        out.append(pos)
        _, length = struct.unpack_from("<BQ", data, pos)
        pos += 9 + length
    return out


def factory(path: Path, *, samples=None, n_samples=7200, pressure_encoding="protobuf", pressure_schema=None, payload=None,
            automation=None, engine=ENGINE, dbc=None, can=False) -> Path:
    """A small recording of 8 blocks written with python-mcap, with what the test asks for changed."""
    from mcap.writer import Writer

    rng = np.random.default_rng(0)
    theta = -360.0 + 0.1 * np.arange(7200)
    trace = 1.0 + 60.0 * np.exp(-(theta / 40.0) ** 2)
    blocks = []
    for i in range(8):
        s = (trace + rng.normal(0, 0.01, 7200)) if samples is None else samples(i)
        s = np.asarray(s, dtype=float)[:n_samples] if n_samples != 7200 and i == 3 else s
        blocks.append((mf.T0_NS + i * 15_000_000, mf.pressure_payload(1 + i % 4, i // 4, s, duration_s=0.06)))
    if payload is not None:
        blocks[2] = (blocks[2][0], payload)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        fds = contract.file_descriptor_set_bytes()
        name, enc, data = pressure_schema or (contract.PRESSURE_SCHEMA, "protobuf", fds)
        ch = w.register_channel(contract.PRESSURE_TOPIC, pressure_encoding, w.register_schema(name, enc, data))
        w.add_metadata("test", {"test_id": "t", "test_type": "free", "egr_mode": "nominal", "cell_id": "X", "engine_id": "e",
                                "started_at": "2026-03-02T20:00:00Z"})
        if engine is not None:
            w.add_metadata("engine", engine)
        if dbc is not None:
            w.add_attachment(mf.T0_NS, mf.T0_NS, contract.DBC_ATTACHMENT_NAME, contract.DBC_MEDIA_TYPE, dbc)
        if automation is not None:
            ca = w.register_channel(contract.AUTOMATION_TOPIC, "json", w.register_schema(
                contract.AUTOMATION_SCHEMA, "jsonschema", contract.automation_schema_bytes()))
            for k, msg in enumerate(automation):
                w.add_message(ca, log_time=mf.T0_NS + k, data=json.dumps(msg).encode(), publish_time=mf.T0_NS + k)
        for t, p in blocks:
            w.add_message(ch, log_time=t, data=p, publish_time=t)
        if can:
            cc = w.register_channel(contract.CAN_TOPIC, "protobuf", w.register_schema(contract.CAN_SCHEMA, "protobuf", fds))
            for k in range(12):
                t = mf.T0_NS + k * 10_000_000
                w.add_message(cc, log_time=t, data=mf.can_payload(0, 0x100, bytes([0x40, 0x1F, 0, 0, 0, 0, 0, k % 16 << 4])),
                              publish_time=t)
        w.finish()
    return path


@pytest.fixture(scope="module")
def cases(tmp_path_factory) -> dict[str, bytes]:
    """The corpus: name -> the bytes of the file."""
    d = tmp_path_factory.mktemp("cases")
    big = SAMPLE.read_bytes()
    small = factory(d / "small.mcap").read_bytes()
    cases: dict[str, bytes] = {
        "empty": b"", "wrong-magic": b"PK\x03\x04" + big[8:4096], "only-header": big[: record_boundaries(big)[1]],
    }
    for k, off in enumerate(record_boundaries(small)):
        cases[f"cut-record-{k:02d}"] = small[:off]
    rng = np.random.default_rng(5)
    for k, off in enumerate(sorted(rng.integers(len(big) // 20, len(big) - 16, 4))):
        cases[f"cut-random-{k}"] = big[:off]
    # a chunk's CRC flipped; a chunk's length beyond the file; an unknown compression
    data = bytearray(big)
    chunks = [o for o in record_boundaries(big) if big[o] == 0x06]
    c0 = chunks[len(chunks) // 2]
    # chunk body: start u64, end u64, size u64, crc u32, compression str, records (u64 length + bytes)
    crc_at = c0 + 9 + 24
    cases["crc-flipped"] = bytes(data[:crc_at]) + bytes([data[crc_at] ^ 0xFF]) + bytes(data[crc_at + 1:])
    cases["chunk-beyond-file"] = bytes(data[:c0 + 1]) + struct.pack("<Q", 2**40) + bytes(data[c0 + 9:])
    comp_len_at = crc_at + 4
    (n,) = struct.unpack_from("<I", big, comp_len_at)
    name = big[comp_len_at + 4: comp_len_at + 4 + n]
    cases["unknown-compression"] = big[: comp_len_at + 4] + b"x" * len(name) + big[comp_len_at + 4 + len(name):]
    # structure: what another writer might do
    cases["schema-other-encoding"] = factory(d / "a.mcap", pressure_encoding="ros2", pressure_schema=(
        contract.PRESSURE_SCHEMA, "ros2msg", b"float32[] samples")).read_bytes()
    cases["payload-not-protobuf"] = factory(d / "b.mcap", payload=b"\xff\xff\xff\x0fnot protobuf").read_bytes()
    cases["automation-not-schema"] = factory(d / "c.mcap", automation=[{"point_id": 7, "event": "begin"}]).read_bytes()
    cases["metadata-missing-key"] = factory(d / "e.mcap", engine={k: v for k, v in ENGINE.items() if k != "bore_mm"}).read_bytes()
    cases["inconsistent-samples"] = factory(d / "f.mcap", n_samples=5000).read_bytes()
    cases["nan-and-inf"] = factory(d / "g.mcap", samples=lambda i: np.where(np.arange(7200) % 997 == 0, np.nan if i % 2 else np.inf,
                                                                            1.0 + np.zeros(7200))).read_bytes()
    cases["dbc-not-parsing"] = factory(d / "h.mcap", dbc=b"BO_ this is ( not a DBC", can=True).read_bytes()
    return cases


@pytest.fixture(scope="module")
def corpus(tmp_path_factory, cases):
    """Every case and the good sample in one batch."""
    d = tmp_path_factory.mktemp("corpus")
    inc = d / "incoming"
    inc.mkdir()
    for name, blob in cases.items():
        (inc / f"{name}.mcap").write_bytes(blob)
    (inc / "good.mcap").write_bytes(SAMPLE.read_bytes())
    r = CliRunner().invoke(app, ["run", str(inc), "--out", str(d / "R"), "--no-cache", "--rrd", "none"])
    return d / "R", cases, r


def test_the_batch_goes_on_and_exits_1(corpus):
    results, cases, r = corpus
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output and "internal" not in r.stderr, r.stderr
    batch = json.loads((results / "batch.json").read_text())
    status = {x["stem"]: x["status"] for x in batch["recordings"]}
    assert status["good"] == "ok" and {p.name for p in (results / "good").iterdir()} == FULL
    assert set(status) == set(cases) | {"good"}
    # in a batch as alone: the failed ones fail, the others are processed, each with its one error line
    assert {n for n, st in status.items() if st == "failed"} == {n for n, o in EXPECTED.items() if o.exit == 1}
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert sorted(e.split(": ")[1] for e in errors) == sorted(str(results.parent / "incoming" / f"{n}.mcap")
                                                              for n, o in EXPECTED.items() if o.exit == 1)


def test_every_case_of_the_corpus_has_a_pinned_outcome(cases):
    assert set(cases) == set(EXPECTED)


def _params():
    return [pytest.param(name, marks=pytest.mark.xfail(strict=True, reason=o.xfail)) if o.xfail else name
            for name, o in EXPECTED.items()]


@pytest.mark.parametrize("name", _params())
def test_a_bad_file_alone_has_its_pinned_outcome(cases, name, tmp_path):
    """``resotherm run`` on the file alone: the exit status, the key words of its error line (the file, the channel,
    what is wrong) or of its recorded problem, and which files its folder holds afterwards."""
    expected = EXPECTED[name]
    path = tmp_path / f"{name}.mcap"
    path.write_bytes(cases[name])
    words = [w.format(size=len(cases[name])) for w in expected.words]
    r = CliRunner().invoke(app, ["run", str(path), "--out", str(tmp_path / "R"), "--no-cache", "--rrd", "none", "--quiet"])
    assert "Traceback" not in r.output and (r.exception is None or isinstance(r.exception, SystemExit)), r.output
    assert r.exit_code == expected.exit, r.output
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    folder = tmp_path / "R" / name
    files = {p.name for p in folder.iterdir()}
    if expected.exit == 1:
        assert len(errors) == 1, errors
        channel = "file" if expected.channel == "-" else expected.channel  # the line names the whole file "file"
        assert errors[0].startswith(f"error: {path}: {channel}: "), errors[0]  # the file, the channel, then what
        assert all(w in errors[0] for w in words), (errors[0], words)
        assert files == FAILED_FILES, files  # no table, no summary: nothing half-written
        assert errors[0].removeprefix("error: ") in (folder / "error.txt").read_text()
    else:
        assert errors == [], errors
        assert files == FULL, files ^ FULL
        problems = json.loads((folder / "recording.json").read_text())["problems"]
        assert json.loads((folder / "summary.json").read_text())["problems"] == len(problems) >= 1
        mine = [p for p in problems if p["kind"] == expected.kind and p["channel"] == expected.channel
                and all(w in p["detail"] for w in words)]
        assert mine, (expected, problems)


def test_a_bad_file_where_a_good_result_was_leaves_that_result_whole(cases, tmp_path):
    """The same stem good, then failed, then recovered: the failure keeps the previous set byte for byte with its
    error.txt beside it (never a half-written set); the recovered run replaces both with its own full set."""
    path, out = tmp_path / "x.mcap", tmp_path / "R"
    folder = out / "x"

    def run(blob: bytes) -> int:
        path.write_bytes(blob)
        return CliRunner().invoke(app, ["run", str(path), "--out", str(out), "--no-cache", "--rrd", "none", "--quiet"]).exit_code

    assert run(factory(tmp_path / "good.mcap").read_bytes()) == 0
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    assert set(before) == FULL
    assert run(cases["metadata-missing-key"]) == 1
    assert {p.name for p in folder.iterdir()} == FULL | FAILED_FILES
    assert all((folder / name).read_bytes() == data for name, data in before.items())
    assert "the 'engine' metadata has no 'bore_mm'" in (folder / "error.txt").read_text()
    assert run(cases["payload-not-protobuf"]) == 0
    assert {p.name for p in folder.iterdir()} == FULL
    assert json.loads((folder / "summary.json").read_text())["problems"] == 1


def test_a_recovered_file_names_what_was_lost_on_the_console(cases, tmp_path):
    path = tmp_path / "payload-not-protobuf.mcap"
    path.write_bytes(cases["payload-not-protobuf"])
    r = CliRunner().invoke(app, ["run", str(path), "--out", str(tmp_path / "R"), "--no-cache", "--rrd", "none"])
    assert r.exit_code == 0, r.output
    assert any(line.startswith(f"warning: {path}: {PRESSURE}: ") and "do not parse" in line for line in r.output.splitlines())


def _peak_rss_mb_of_run(*args: str) -> tuple[int, float, str]:
    """Exit status, peak RSS (MB) and stderr of a ``resotherm`` subprocess."""
    import subprocess

    code = ("import resource, sys\nfrom resotherm.cli import run_cli\nsys.argv = ['resotherm', *sys.argv[1:]]\n"
            "try:\n    run_cli()\nfinally:\n"
            "    print('RSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n")
    p = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    rss = [line for line in p.stderr.splitlines() if line.startswith("RSS ")]
    return p.returncode, int(rss[-1].split()[1]) / 1024 if rss else float("nan"), p.stderr


def test_declared_sizes_beyond_the_limits_are_refused_not_allocated(tmp_path):
    """A message that declares 10^8 samples (400 MB) and a chunk that declares 1 TiB uncompressed: refused with a
    message, in the memory of a small run (no allocation of what was declared)."""
    good = factory(tmp_path / "g.mcap").read_bytes()
    at = record_boundaries(good)[-1]  # before the data end / footer: a bogus top-level message record
    huge_message = good[:at] + struct.pack("<BQ", 0x05, 4 * 10**8 + 22) + b"\x00" * 64 + good[at:]
    (tmp_path / "huge-message.mcap").write_bytes(huge_message)
    chunks = [o for o in record_boundaries(good) if good[o] == 0x06]
    c0 = chunks[0]
    bomb = good[:c0 + 9 + 16] + struct.pack("<Q", 1 << 40) + good[c0 + 9 + 24:]
    (tmp_path / "bomb.mcap").write_bytes(bomb)
    for name in ("huge-message", "bomb"):
        code, rss, err = _peak_rss_mb_of_run("run", str(tmp_path / f"{name}.mcap"), "--out", str(tmp_path / "R"), "--no-cache",
                                             "--quiet", "--rrd", "none")
        assert code in (0, 1), err
        assert "Traceback" not in err
        assert rss < 600, (name, rss)  # a run of a small file, not 400 MB or 1 TiB
        problems = json.loads((tmp_path / "R" / name / "recording.json").read_text())["problems"] if code == 0 else []
        assert code == 1 or any("declares" in p["detail"] or "size" in p["detail"] for p in problems), (name, problems, err)


def test_two_runs_on_one_cache_at_once_agree(tmp_path):
    import subprocess

    cmd = [str(Path(sys.executable).parent / "resotherm")]
    procs = [subprocess.Popen([*cmd, "run", str(SAMPLE), "--out", str(tmp_path / f"out{k}"), "--cache", str(tmp_path / "cache"),
                               "--quiet", "--rrd", "none"], cwd=ROOT, stderr=subprocess.PIPE, text=True) for k in (0, 1)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    import polars as pl

    a = pl.read_parquet(tmp_path / "out0" / "steady-2pt" / "cycles.parquet")
    b = pl.read_parquet(tmp_path / "out1" / "steady-2pt" / "cycles.parquet")
    assert a.equals(b)
    # the cache they shared is sound: a third run takes everything from it and gives the same table
    p = subprocess.run([*cmd, "run", str(SAMPLE), "--out", str(tmp_path / "out2"), "--cache", str(tmp_path / "cache"), "--quiet",
                        "--rrd", "none"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    manifest = json.loads((tmp_path / "out2" / "steady-2pt" / "manifest.json").read_text())
    assert not any(s["executed"] for s in manifest["stages"].values())
    assert pl.read_parquet(tmp_path / "out2" / "steady-2pt" / "cycles.parquet").equals(a)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_a_compression_bomb_is_refused_before_it_is_inflated(tmp_path, compression):
    """300 MB of zeros compress to kilobytes: declared, it exceeds the limit; understated, the read stops at the
    declared size. Either way the chunk is a recorded problem and the memory stays small."""
    import tracemalloc

    import lz4.frame
    import zstandard

    from resotherm.ingest.scan import _decompress

    zeros = bytes(300 << 20)
    packed = zstandard.ZstdCompressor().compress(zeros) if compression == "zstd" else lz4.frame.compress(zeros)
    del zeros
    tracemalloc.start()
    with pytest.raises(ValueError, match="limit"):
        _decompress(compression, packed, 300 << 20)
    out = _decompress(compression, packed, 1000)  # a chunk that understates its size
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert len(out) == 1001 and peak < 64 << 20  # the bounded read, not 300 MB
