"""Benchmark: ingest of a recording against the plain mcap floor and the decompression floor.

Prints, in one run: (a) the floor, reading every message's raw bytes with python-mcap's
own reader and doing nothing else; (z) the decompression floor: reading the file and
decompressing every chunk (zstd or lz4), nothing else; (b) ``ingest.Recording``: pressure
arrays batch by batch (consumed and dropped, as the stages will), CAN frames, decoded CAN
tables, the automation windows and the quality record; with ``--baseline TREE`` also (b0)
the same ingest from another checkout (``git worktree add TREE <commit>``), so that before
and after are measured in the same run. Each is measured in a fresh subprocess, the kinds
interleaved, ``--repeat`` times; the ratios are medians of the per-round ratios (this
machine is shared: a ratio within one round is what is comparable). The recording is
simulated once and kept in ``bench/out/`` (``--recording`` to use another file);
``--write`` keeps the figures in ``bench/results/ingest.json``.

    .venv/bin/python bench/ingest.py [--recording FILE] [--baseline TREE] [--repeat 5] [--write]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

# this script is named like the package it measures: keep its own folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
OUT = Path(__file__).resolve().parent / "out"


def floor(path: str) -> dict:
    from mcap.reader import make_reader

    start = time.perf_counter()
    n = size = 0
    with open(path, "rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages():
            n += 1
            size += len(message.data)
    return {"seconds": time.perf_counter() - start, "messages": n, "payload_bytes": size}


def decompress(path: str) -> dict:
    """Every chunk read and decompressed, every other record skipped: what no reader of the file can avoid."""
    import lz4.frame
    import zstandard

    start = time.perf_counter()
    chunks = size = 0
    with open(path, "rb") as f:
        f.read(8)  # magic
        while True:
            head = f.read(9)
            if len(head) < 9:
                break
            opcode, length = struct.unpack("<BQ", head)
            if opcode != 0x06:
                if opcode == 0x02:  # footer
                    break
                f.seek(length, os.SEEK_CUR)
                continue
            body = f.read(length)
            usize = struct.unpack_from("<Q", body, 16)[0]
            (clen,) = struct.unpack_from("<I", body, 28)
            compression = body[32:32 + clen].decode()
            off = 32 + clen + 8
            data = body[off:]
            if compression == "zstd":
                out = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize + 1)
            elif compression == "lz4":
                out = lz4.frame.decompress(data)
            else:
                out = data
            chunks += 1
            size += len(out)
    return {"seconds": time.perf_counter() - start, "chunks": chunks, "uncompressed_bytes": size}


def ingest(path: str) -> dict:
    if (Path.cwd() / "resotherm" / "ingest").exists():  # the run's own tree, or a baseline checkout (its cwd)
        from resotherm.ingest.recording import Recording
    else:  # a baseline checkout from before the packages were installed as resotherm.*: its top-level ingest/
        from ingest.recording import Recording

    start = time.perf_counter()
    rec = Recording(path)
    blocks = 0
    for batch in rec.stream():
        blocks += len(batch)
    tables = rec.can_tables()
    windows = rec.automation_windows()
    return {"seconds": time.perf_counter() - start, "blocks": blocks, "can_frames": len(rec.can),
            "can_rows": sum(t.height for t in tables.values()), "windows": windows.height, "problems": len(rec.problems)}


def child(kind: str, path: str) -> None:
    start = time.process_time()
    result = {"floor": floor, "decompress": decompress, "ingest": ingest}[kind](path)
    result["cpu_seconds"] = time.process_time() - start
    result["peak_rss_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(result))


def measure(kind: str, path: str, tree: Path | None = None) -> dict:
    """One measurement in a fresh process; ``tree``: import ``ingest`` from that checkout instead."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    out = subprocess.run([sys.executable, __file__, "--child", kind, path], capture_output=True, text=True, check=True,
                         env=env, cwd=tree or Path(__file__).resolve().parent.parent)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _median(values: list[float]) -> float:
    return statistics.median(values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recording", type=Path, default=None)
    parser.add_argument("--baseline", type=Path, default=None, help="a checkout to measure the same ingest from (before)")
    parser.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    parser.add_argument("--repeat", type=int, default=5, help="rounds (each kind once per round, interleaved)")
    parser.add_argument("--write", action="store_true", help="write bench/results/ingest.json")
    args = parser.parse_args()
    if args.child:
        child(*args.child)
        return
    path = args.recording
    if path is None:
        from resotherm.recordings import bench_recording

        path = bench_recording(OUT)
    print(f"recording: {path} ({path.stat().st_size / 1e6:.0f} MB)")
    kinds = ["floor", "decompress", "ingest"] + (["baseline"] if args.baseline else [])
    runs: dict[str, list[dict]] = {k: [] for k in kinds}
    for _ in range(args.repeat):
        for k in kinds:
            runs[k].append(measure("ingest", str(path), args.baseline) if k == "baseline" else measure(k, str(path)))
    med = {k: {m: _median([r[m] for r in v]) for m in ("seconds", "cpu_seconds", "peak_rss_MB")} for k, v in runs.items()}

    def ratio(a: str, b: str, m: str = "seconds") -> float:  # median over rounds of a / b within each round
        return _median([ra[m] / rb[m] for ra, rb in zip(runs[a], runs[b])])

    a, z, b = runs["floor"][0], runs["decompress"][0], runs["ingest"][0]
    print(f"(a) floor, plain mcap reader, raw bytes of {a['messages']} messages: {med['floor']['seconds']:.2f} s "
          f"(median of {args.repeat}), peak RSS {med['floor']['peak_rss_MB']:.0f} MB")
    print(f"(z) decompression floor, {z['chunks']} chunks to {z['uncompressed_bytes'] / 1e6:.0f} MB: "
          f"{med['decompress']['seconds']:.2f} s")
    print(f"(b) ingest, {b['blocks']} pressure blocks + {b['can_frames']} CAN frames decoded into {b['can_rows']} rows: "
          f"{med['ingest']['seconds']:.2f} s, peak RSS {med['ingest']['peak_rss_MB']:.0f} MB")
    figures = {
        "recording": str(path), "recording_MB": round(path.stat().st_size / 1e6, 1), "rounds": args.repeat,
        "messages": a["messages"], "chunks": z["chunks"], "pressure_blocks": b["blocks"], "can_frames": b["can_frames"],
        "median_seconds": {k: round(v["seconds"], 3) for k, v in med.items()},
        "median_cpu_seconds": {k: round(v["cpu_seconds"], 3) for k, v in med.items()},
        "median_peak_rss_MB": {k: round(v["peak_rss_MB"], 1) for k, v in med.items()},
        "ingest_over_floor": round(ratio("ingest", "floor"), 3),
        "ingest_over_decompress": round(ratio("ingest", "decompress"), 3),
        "ingest_over_floor_cpu": round(ratio("ingest", "floor", "cpu_seconds"), 3),
        "ingest_over_decompress_cpu": round(ratio("ingest", "decompress", "cpu_seconds"), 3),
        "seconds_per_round": {k: [round(r["seconds"], 3) for r in v] for k, v in runs.items()},
    }
    print(f"(c) ratios (median of per-round ratios; wall, CPU): ingest / floor {figures['ingest_over_floor']:.2f}, "
          f"{figures['ingest_over_floor_cpu']:.2f}; ingest / decompression {figures['ingest_over_decompress']:.2f}, "
          f"{figures['ingest_over_decompress_cpu']:.2f}")
    if args.baseline:
        figures["baseline_tree"] = str(args.baseline)
        figures["baseline_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=args.baseline, capture_output=True,
                                                    text=True).stdout.strip()
        for name, (x, y) in {"baseline_over_floor": ("baseline", "floor"),
                             "baseline_over_decompress": ("baseline", "decompress"),
                             "ingest_over_baseline": ("ingest", "baseline")}.items():
            figures[name] = round(ratio(x, y), 3)
            figures[name + "_cpu"] = round(ratio(x, y, "cpu_seconds"), 3)
        print(f"(b0) baseline {figures['baseline_commit'][:10]}: {med['baseline']['seconds']:.2f} s; baseline / floor "
              f"{figures['baseline_over_floor']:.2f}, / decompression {figures['baseline_over_decompress']:.2f}; "
              f"ingest / baseline {figures['ingest_over_baseline']:.2f} (CPU {figures['ingest_over_baseline_cpu']:.2f})")
    if args.write:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_results import write_result

        print(f"wrote {write_result('ingest', figures)}")


if __name__ == "__main__":
    main()
