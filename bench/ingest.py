"""Benchmark: ingest of a 5,000-cycle x 4-cylinder recording against the plain mcap floor.

Prints, in one run: (a) the floor, reading every message's raw bytes with python-mcap's
own reader and doing nothing else; (b) ``ingest.Recording``: pressure arrays batch by
batch (consumed and dropped, as the stages will), CAN frames, decoded CAN tables, the
automation windows and the quality record; (c) the ratio b / a and each one's peak RSS
(each measured in a fresh subprocess). The recording is simulated once and kept in
``bench/out/`` (``--recording`` to use another file).

    .venv/bin/python bench/ingest.py
"""

from __future__ import annotations

import argparse
import json
import resource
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


def ingest(path: str) -> dict:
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
    result = {"floor": floor, "ingest": ingest}[kind](path)
    result["peak_rss_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(result))


def measure(kind: str, path: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", kind, path], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recording", type=Path, default=None)
    parser.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    parser.add_argument("--repeat", type=int, default=3, help="best of N runs each")
    args = parser.parse_args()
    if args.child:
        child(*args.child)
        return
    path = args.recording
    if path is None:
        from recordings import bench_recording

        path = bench_recording(OUT)
    print(f"recording: {path} ({path.stat().st_size / 1e6:.0f} MB)")
    runs = {k: [measure(k, str(path)) for _ in range(args.repeat)] for k in ("floor", "ingest")}
    best = {k: min(v, key=lambda r: r["seconds"]) for k, v in runs.items()}
    a, b = best["floor"], best["ingest"]
    print(f"(a) floor, plain mcap reader, raw bytes of {a['messages']} messages: {a['seconds']:.2f} s, "
          f"peak RSS {a['peak_rss_MB']:.0f} MB")
    print(f"(b) ingest, {b['blocks']} pressure blocks + {b['can_frames']} CAN frames decoded into {b['can_rows']} rows: "
          f"{b['seconds']:.2f} s, peak RSS {b['peak_rss_MB']:.0f} MB")
    print(f"(c) ratio b / a = {b['seconds'] / a['seconds']:.2f} (goal <= 1.3); peak RSS of ingest "
          f"{b['peak_rss_MB']:.0f} MB (goal < 400 MB)")


if __name__ == "__main__":
    main()
