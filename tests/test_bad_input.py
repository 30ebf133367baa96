"""A corpus of bad recordings through ``resotherm run`` in one batch beside a good one.

Each bad file either fails alone (its own ``failed`` line, one ``error:`` line naming the file, the channel
or stage and the problem, ``error.txt`` and no table in its folder) or, where the data can be recovered,
is processed and says what was lost (``summary.json`` counts the problems, ``recording.json`` lists them).
Never a traceback, never a lost good recording, exit status 1.
"""

import json
import sys
import struct
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import mcap_factory as mf
from ingest import contract
from resotherm.cli import app

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "samples" / "steady-2pt.mcap"
MAGIC = b"\x89MCAP0\r\n"
ENGINE = {"cylinders": "4", "bore_mm": "73.5", "stroke_mm": "88.3", "conrod_mm": "140.5", "compression_ratio": "17",
          "firing_order": "1-3-4-2", "evo_deg": "150", "ivc_deg": "-150"}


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
def corpus(tmp_path_factory):
    d = tmp_path_factory.mktemp("corpus")
    inc = d / "incoming"
    inc.mkdir()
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
    for name, blob in cases.items():
        (inc / f"{name}.mcap").write_bytes(blob)
    (inc / "good.mcap").write_bytes(big)
    r = CliRunner().invoke(app, ["run", str(inc), "--out", str(d / "R"), "--no-cache", "--rrd", "none"])
    return d / "R", cases, r


def test_the_batch_goes_on_and_exits_1(corpus):
    results, cases, r = corpus
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output and "internal" not in r.stderr, r.stderr
    batch = json.loads((results / "batch.json").read_text())
    status = {x["stem"]: x["status"] for x in batch["recordings"]}
    assert status["good"] == "ok" and (results / "good" / "cycles.parquet").exists()
    assert set(status) == set(cases) | {"good"}


def test_each_bad_file_fails_alone_or_says_what_was_lost(corpus):
    results, cases, r = corpus
    batch = json.loads((results / "batch.json").read_text())
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    outcome = {}
    for rec in batch["recordings"]:
        stem = rec["stem"]
        if stem == "good":
            continue
        folder = results / stem
        if rec["status"] == "failed":
            mine = [e for e in errors if f"{stem}.mcap" in e]
            assert len(mine) == 1, (stem, mine)
            assert mine[0].startswith(f"error: {Path(rec['recording'])}: ")  # file, then channel or stage, then what
            assert len(mine[0].split(": ")) >= 4, mine[0]
            assert (folder / "error.txt").is_file() and not list(folder.glob("*.parquet"))
            outcome[stem] = "failed"
        else:
            summary = json.loads((folder / "summary.json").read_text())
            lost = json.loads((folder / "recording.json").read_text())["problems"]
            assert summary["problems"] == len(lost)
            outcome[stem] = "recovered" if lost else "clean"
    # what must fail, and what must be recovered with a report of the loss
    for name in ("empty", "wrong-magic", "only-header", "schema-other-encoding", "metadata-missing-key"):
        assert outcome[name] == "failed", name
    for name in ("crc-flipped", "cut-random-3", "automation-not-schema", "payload-not-protobuf", "dbc-not-parsing"):
        assert outcome[name] == "recovered", (name, outcome[name])
    assert all(outcome[n] != "clean" for n in cases if n.startswith("cut-record-"))
    print({k: v for k, v in sorted(outcome.items())})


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

    from ingest.scan import _decompress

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
