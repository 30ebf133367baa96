"""Fuzzing ingest: mutated recordings must be read or refused with the project's error, in bounded time and memory.

Takes the small recordings of ``tests/test_ingest_fuzz.py`` (four writer layouts) and the bundled
``steady-2pt`` sample, applies random mutations (byte flips, cuts, insertions, repeated spans; 1-3 per
input) and reads each result in a worker process as ``resotherm run`` would (stream every pressure batch,
decode CAN, pair the automation windows). The worker runs under an address-space limit (``--memory-mb``)
and each input under a time limit (``--timeout-s``, enforced by the parent, which restarts a hung
worker). Prints: inputs tried, read, refused with an ``IngestError``, uncaught exceptions (goal 0), hangs
(goal 0), memory blow-ups (goal 0), and the slowest input.

    .venv/bin/python bench/fuzz.py [--inputs 10000] [--seed 0] [--timeout-s 10] [--memory-mb 2048]
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# bench/ingest.py is named like the package it measures: keep this folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]
sys.path.insert(0, str(HERE.parent / "tests"))  # the mutation strategy and the small recordings of the test

import argparse  # noqa: E402
import multiprocessing as mp  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from collections import Counter  # noqa: E402

import numpy as np  # noqa: E402


def _worker(inbox, outbox, memory_mb: int) -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (memory_mb << 20, memory_mb << 20))
    from resotherm.ingest.errors import IngestError
    from resotherm.ingest.recording import Recording

    while True:
        item = inbox.get()
        if item is None:
            return
        index, path = item
        t0 = time.perf_counter()
        try:
            rec = Recording(path)
            for _ in rec.stream():
                pass
            rec.can_tables()
            rec.automation_windows()
            outcome = "read"
        except IngestError:
            outcome = "refused"
        except MemoryError:
            outcome = "memory"
        except Exception as exc:  # noqa: BLE001 - that is what we count
            where = traceback.extract_tb(exc.__traceback__)[-1]
            outcome = f"uncaught: {type(exc).__name__}: {exc} at {Path(where.filename).name}:{where.lineno} ({where.name})"
        outbox.put((index, outcome, time.perf_counter() - t0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--inputs", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout-s", type=float, default=10.0)
    parser.add_argument("--memory-mb", type=int, default=2048)
    args = parser.parse_args()
    from test_ingest_fuzz import mutate, originals

    sources = list(originals()) + [(HERE.parent / "recordings" / "samples" / "steady-2pt.mcap").read_bytes()]
    rng = np.random.default_rng(args.seed)
    ctx = mp.get_context("spawn")
    counts: Counter = Counter()
    uncaught: Counter = Counter()
    slowest = (0.0, -1)
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        inbox, outbox = ctx.Queue(), ctx.Queue()
        worker = ctx.Process(target=_worker, args=(inbox, outbox, args.memory_mb), daemon=True)
        worker.start()
        for i in range(args.inputs):
            data = sources[int(rng.integers(len(sources)))]
            for _ in range(int(rng.integers(1, 4))):
                kind = ("flip", "cut", "insert", "repeat")[int(rng.integers(4))]
                arg = {"flip": [(float(rng.random()), int(rng.integers(1, 256))) for _ in range(int(rng.integers(1, 9)))],
                       "cut": float(rng.random()),
                       "insert": (float(rng.random()), rng.bytes(int(rng.integers(1, 65)))),
                       "repeat": (float(rng.random()), float(rng.random()))}[kind]
                data = mutate(data, (kind, arg))
            path = Path(tmp) / f"in{i % 4}.mcap"
            path.write_bytes(data)
            inbox.put((i, str(path)))
            try:
                _, outcome, seconds = outbox.get(timeout=args.timeout_s)
            except Exception:  # queue.Empty: the worker hangs (or died)
                counts["hang"] += 1
                worker.kill()
                worker.join()
                inbox, outbox = ctx.Queue(), ctx.Queue()
                worker = ctx.Process(target=_worker, args=(inbox, outbox, args.memory_mb), daemon=True)
                worker.start()
                continue
            if outcome.startswith("uncaught"):
                counts["uncaught"] += 1
                uncaught[outcome] += 1
            else:
                counts[outcome] += 1
            slowest = max(slowest, (seconds, i))
            if (i + 1) % 1000 == 0:
                print(f"  {i + 1} inputs, {time.perf_counter() - t_start:.0f} s: {dict(counts)}", flush=True)
        inbox.put(None)
        worker.join(timeout=5)
    print(f"inputs {args.inputs}: read {counts['read']}, refused with the project's error {counts['refused']}, "
          f"uncaught exceptions {counts['uncaught']} (goal 0), hangs over {args.timeout_s:g} s {counts['hang']} (goal 0), "
          f"memory blow-ups over {args.memory_mb} MB {counts['memory']} (goal 0)")
    print(f"slowest input: #{slowest[1]} in {slowest[0]:.2f} s; wall {time.perf_counter() - t_start:.0f} s")
    for what, n in uncaught.most_common(10):
        print(f"  {n} x {what}")


if __name__ == "__main__":
    main()
