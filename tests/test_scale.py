"""Scale: the chunked per-cycle chain equals one chunk bit for bit, and memory does not grow with the recording."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import polars as pl
import pytest
from polars.testing import assert_frame_equal

from resotherm.recordings import SAMPLES_DIR
from resotherm.recordings.simulator.writer import SimulationOptions, simulate
from resotherm.runner.execute import RunOptions, run_recording
from resotherm.runner.pipeline import load

ROOT = Path(__file__).resolve().parents[1]
STEADY = SAMPLES_DIR / "steady-2pt.mcap"
TABLES = ("cycles.parquet", "temperatures.parquet", "points.parquet", "windows.parquet", "blocks.parquet")


def _run(tmp_path, name, recording, **kw):
    result = run_recording(load(ROOT / "pipeline.yaml"), recording, tmp_path / name, RunOptions(cache_root=None, **kw))
    assert result.status == "ok", result.reason
    return tmp_path / name / result.stem


def test_a_chunked_run_equals_the_unchunked_run_bit_for_bit(tmp_path):
    whole = _run(tmp_path, "whole", STEADY, batch_cycles=1_000_000)
    cycles = pl.read_parquet(whole / "cycles.parquet")
    step = 97
    assert cycles.height % step != 0 and cycles.height > 4 * step  # several chunks, the last one short
    chunked = _run(tmp_path, "chunked", STEADY, batch_cycles=step)
    for name in TABLES:
        assert_frame_equal(pl.read_parquet(chunked / name), pl.read_parquet(whole / name), check_exact=True)
    assert json.loads((chunked / "summary.json").read_text()) == json.loads((whole / "summary.json").read_text())
    # the filter, the outlier memory and the numbering really crossed chunk boundaries
    assert cycles["outlier"].sum() > 0 and cycles["cycle"].max() + 1 > step


def test_a_stateful_stage_sees_one_cylinder_per_chunk_and_a_state_per_cylinder(tmp_path):
    """The rows chain runs two cylinders at a time: every call of a stateful stage holds one cylinder's cycles in
    time order, and its ``state`` is that cylinder's alone, carried from chunk to chunk."""
    import dataclasses
    import threading

    pipe = load(ROOT / "pipeline.yaml")
    pegging = pipe.stages["pegging"]
    calls, lock = [], threading.Lock()

    def watched(cycles, can, info, params, state):
        with lock:
            calls.append((cycles["cylinder"].unique().to_list(), state, cycles["log_time_ns"].is_sorted(),
                          dict(state)))
        return pegging.spec.function(cycles=cycles, can=can, info=info, params=params, state=state)

    pipe.stages["pegging"] = dataclasses.replace(pegging, spec=dataclasses.replace(pegging.spec, function=watched))
    result = run_recording(pipe, STEADY, tmp_path / "out", RunOptions(cache_root=None, batch_cycles=97))
    assert result.status == "ok", result.reason
    assert calls and all(len(cyl) == 1 and in_order for cyl, _, in_order, _ in calls)
    state_of = {}  # the state objects themselves are kept (an id() of a freed one may be reused)
    for (cyl,), state, _, _ in calls:
        assert state_of.setdefault(cyl, state) is state  # one state per cylinder, the same across its chunks
    assert len({id(s) for s in state_of.values()}) == len(state_of) > 1
    # what a chunk's state holds is that cylinder's cycles so far, nothing of the others
    assert all(set(before) <= {cyl} for (cyl,), _, _, before in calls)
    assert max(len([c for c in calls if c[0] == [cyl]]) for cyl in state_of) > 1  # several chunks a cylinder


def test_a_cache_hit_of_the_pass_feeds_a_chunked_chain_the_same_rows(tmp_path):
    """Cycle stages from the cache (their spilled files), the rows stages rerun with another parameter, chunked."""
    cache = str(tmp_path / "cache")
    pipe = load(ROOT / "pipeline.yaml")
    first = run_recording(pipe, STEADY, tmp_path / "a", RunOptions(cache_root=cache))
    assert first.status == "ok"
    changed = pipe.with_overrides({"filtered_mass": {"jump_sigmas": 6.0}})
    again = run_recording(changed, STEADY, tmp_path / "b", RunOptions(cache_root=cache, batch_cycles=61))
    fresh = run_recording(changed, STEADY, tmp_path / "c", RunOptions(cache_root=None))
    assert "resonance" in again.from_cache and "filtered_mass" in again.executed
    for name in TABLES:
        assert_frame_equal(pl.read_parquet(tmp_path / "b" / again.stem / name),
                           pl.read_parquet(tmp_path / "c" / fresh.stem / name), check_exact=True)


PEAK = textwrap.dedent("""
    import json, resource, sys, tempfile
    from pathlib import Path
    from resotherm.runner.execute import RunOptions, run_recording
    from resotherm.runner.pipeline import load
    with tempfile.TemporaryDirectory() as tmp:
        r = run_recording(load(sys.argv[1]), sys.argv[2], Path(tmp), RunOptions(cache_root=None, batch_cycles=1024))
    print(json.dumps({"status": r.status, "reason": r.reason,
                      "peak_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
""")


def _peak_MB(recording: Path) -> float:
    out = subprocess.run([sys.executable, "-c", PEAK, str(ROOT / "pipeline.yaml"), str(recording)], cwd=ROOT,
                         capture_output=True, text=True, check=True)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["status"] == "ok", report["reason"]
    return report["peak_MB"]


@pytest.fixture(scope="module")
def short_and_long(tmp_path_factory):
    folder = tmp_path_factory.mktemp("lengths")
    paths = []
    for seconds in (40.0, 160.0):  # 2,668 and 10,668 blocks of 7,200 samples at 2000 rpm
        path = folder / f"free-{seconds:g}.mcap"
        simulate(SimulationOptions(test="free", out=path, duration_s=seconds, seed=3))
        paths.append(path)
    return paths


def test_peak_memory_does_not_grow_with_the_recording(short_and_long):
    short, long = short_and_long
    assert long.stat().st_size > 3.5 * short.stat().st_size
    peak_short, peak_long = _peak_MB(short), _peak_MB(long)
    print(f"peak RSS: {peak_short:.0f} MB for {short.name}, {peak_long:.0f} MB for {long.name} (4x as long)")
    assert peak_long <= 1.2 * peak_short


def test_worker_processes_give_the_results_of_one_process(tmp_path):
    """The per-block stages in 2 worker processes (through shared memory) against all in this process."""
    here = _run(tmp_path, "here", STEADY, cycle_workers=0)
    workers = _run(tmp_path, "workers", STEADY, cycle_workers=2, parallel_min_bytes=0)
    for name in TABLES:
        assert_frame_equal(pl.read_parquet(workers / name), pl.read_parquet(here / name), check_exact=True)
    manifest = json.loads((workers / "manifest.json").read_text())
    assert manifest["stages"]["resonance"]["wall_s"] > 0  # the workers' stage times come back


@pytest.fixture
def pools_made(monkeypatch):
    """The CyclePools the runner makes, in order (the runner's class is replaced by one that records them)."""
    from resotherm.runner import execute

    made = []

    class Watched(execute.CyclePool):
        def __init__(self, workers):
            made.append(self)
            super().__init__(workers)

    monkeypatch.setattr(execute, "CyclePool", Watched)
    return made


def test_a_batch_spawns_its_cycle_workers_once_and_stops_them_at_its_end(tmp_path, pools_made):
    """Three recordings one after the other: the first's pool (workers and slots) is kept for the second and the
    third, which give the same tables as in this process; the last closes it: no worker and no slot is left."""
    import multiprocessing
    import os
    import shutil

    from resotherm.runner import parallel
    from resotherm.runner.batch import run_batch

    made = pools_made
    files = []
    for name in ("a", "b", "c"):
        files.append(tmp_path / f"{name}.mcap")
        shutil.copyfile(STEADY, files[-1])
    opt = RunOptions(cache_root=None, cycle_workers=1, parallel_min_bytes=0)
    summary = run_batch(load(ROOT / "pipeline.yaml"), files, tmp_path / "out", opt)
    assert summary["counts"]["ok"] == 3 and len(made) == 1  # one pool for the three
    assert not parallel._IDLE and made[0].pool is None and not multiprocessing.active_children()
    shm = Path(parallel.SHM_DIR)
    assert not shm.is_dir() or not list(shm.glob(f"{parallel.SEGMENT_PREFIX}{os.getpid()}_*"))  # no slot left
    here = _run(tmp_path, "here", STEADY, cycle_workers=0)
    for stem in ("a", "c"):
        for name in TABLES:
            assert_frame_equal(pl.read_parquet(tmp_path / "out" / stem / name), pl.read_parquet(here / name),
                               check_exact=True)


def test_the_reader_of_a_run_with_workers_never_imports_scipy_signal(tmp_path):
    """With cycle workers the reading process leaves every batch to them (it waits for a slot when all are in
    flight), so it never imports what only the cycle stages need: ``scipy.signal`` is a second of its CPU."""
    code = textwrap.dedent(f"""
        import sys
        from pathlib import Path
        from resotherm.runner.execute import RunOptions, run_recording
        from resotherm.runner import parallel
        from resotherm.runner.pipeline import load
        parallel.SLOTS_PER_WORKER = 1  # one slot: every batch after the first finds it in flight
        opt = RunOptions(cache_root=None, cycle_workers=1, parallel_min_bytes=0)
        result = run_recording(load(Path({str(ROOT / "pipeline.yaml")!r})), {str(STEADY)!r}, {str(tmp_path / "out")!r}, opt)
        assert result.status == "ok", result.reason
        assert result.timings_s["resonance"] > 0
        print("scipy.signal" in sys.modules)
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False", "the reading process imported scipy.signal"


def test_a_cycle_stage_with_nothing_per_cycle_is_spilled(tmp_path):
    """A trace window too narrow for one spectrogram slice gives width-0 columns: the run still completes."""
    pipe = load(ROOT / "pipeline.yaml").with_overrides({"trace_blocks": {"window_deg": [90.0, 91.0]}})
    result = run_recording(pipe, STEADY, tmp_path / "out", RunOptions(cache_root=None))
    assert result.status == "ok", result.reason
    blocks = pl.read_parquet(tmp_path / "out" / result.stem / "blocks.parquet")
    assert blocks.height > 0 and (blocks["spec_bins"] == 0).all()


def test_a_spilled_table_gives_the_rows_asked_for_in_their_order(tmp_path):
    """``ArrowFile.take`` reads only the record batches that hold the rows; whatever the selection (across batches,
    out of order, a batch visited twice, one row, none) it equals the mapped table's rows."""
    import numpy as np

    from resotherm.runner.spill import Spill

    rng = np.random.default_rng(7)
    spill = Spill(tmp_path / "stage")
    for n in (5, 1, 9, 4):  # record batches of uneven sizes, a per-cycle array column and scalars
        spill.append({"cycle": rng.integers(0, 1000, n), "f_slices_Hz": rng.normal(size=(n, 3)),
                      "ok": rng.random(n) > 0.5})
    table = spill.close()
    whole = table.frame()
    for rows in ([3, 4, 5, 6, 7, 8, 18], [18, 0, 6, 5], [2, 10, 3], [11], [], list(range(19))):
        assert_frame_equal(table.take(np.array(rows, dtype=np.int64)), whole[rows], check_exact=True)


def _mapped_kib(path: Path) -> int | None:
    """Resident KiB of ``path``'s mappings in this process, None when it is not mapped at all (/proc/self/smaps)."""
    kib, inside, seen = 0, False, False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        if line[:1].isdigit() or line[:1] in "abcdef":  # a mapping's header: address range, ..., path
            inside = line.endswith(str(path))
            seen |= inside
        elif inside and line.startswith("Rss:"):
            kib += int(line.split()[1])
    return kib if seen else None


def test_a_spill_is_read_without_mapping_it(tmp_path):
    """What the per-cycle chain and a ``sliced`` input use of a spill (its height, columns, a few whole columns,
    rows, slices, no rows) leaves no mapping of it in the process: a mapping keeps the pages around every record
    batch's header (the kernel maps 64 kB around a fault), 48 MiB per spill of a test hour. The values are the
    mapped table's; a file whose batches' rows nobody gave (from the cache) finds them, also where the spill was
    two parts joined."""
    import numpy as np

    from resotherm.runner.spill import ArrowFile, Spill

    rng = np.random.default_rng(5)
    spill = Spill(tmp_path / "stage")
    for n, width in ((40, 3), (7, 3), (25, 5), (9, 5)):  # a width change: two parts, joined (padded with NaN)
        spill.append({"cylinder": np.full(n, 1), "log_time_ns": rng.integers(0, 10**12, n),
                      "f_slices_Hz": rng.normal(size=(n, width))})
    table = spill.close()
    assert table.height == 81 and table.columns == ["cylinder", "log_time_ns", "f_slices_Hz"]
    keys = table.select(["cylinder", "log_time_ns"], "f_slices_Hz")
    rows = table.take(np.array([0, 39, 40, 47, 80], dtype=np.int64))
    part = table.slice(45, 10)
    none = table.take(np.zeros(0, dtype=np.int64))
    assert _mapped_kib(table.path) is None, "a spill was mapped"
    whole = ArrowFile(table.path).frame()  # the mapped table, to compare with
    assert_frame_equal(keys, whole.select("cylinder", "log_time_ns", "f_slices_Hz"), check_exact=True)
    assert_frame_equal(rows, whole[[0, 39, 40, 47, 80]], check_exact=True)
    assert_frame_equal(part, whole.slice(45, 10), check_exact=True)
    assert_frame_equal(none, whole.clear(), check_exact=True)
    found = ArrowFile(table.path)  # as the cache gives it: the batches' rows read from the file
    assert found.height == 81
    assert_frame_equal(found.take(np.arange(81)), whole, check_exact=True)
    found.open()
    np.testing.assert_array_equal(found._offsets, table._offsets)


def test_a_spilled_table_read_by_slices_keeps_none_of_its_pages(tmp_path):
    """``ArrowFile.slice`` (what a stage's ``sliced`` input is given) equals the table's slice wherever it falls
    (across record batches, past the end, empty), and a pass over every slice leaves none of the file's pages in
    this process, where the same pass over the mapped table keeps them all (/proc/self/smaps)."""
    import numpy as np

    from resotherm.runner.spill import Spill

    rng = np.random.default_rng(11)
    spill = Spill(tmp_path / "stage")
    for n in (300, 7, 500, 193):  # 4 MB of traces in record batches of uneven sizes
        spill.append({"cycle": np.arange(n), "samples_bar": rng.normal(size=(n, 1000)).astype(np.float32)})
    table = spill.close()

    def resident_kib() -> int:  # of the spill file's mappings in this process
        return _mapped_kib(table.path) or 0

    table.select("cycle")
    sums = [float(table.slice(k, 256)["samples_bar"].to_numpy().sum()) for k in range(0, table.height, 256)]
    assert resident_kib() < 1024, resident_kib()  # the small key column's pages at most
    whole = table.frame()
    for offset, length in ((0, 256), (250, 100), (299, 9), (900, 500), (1000, 5), (10, 0)):
        assert_frame_equal(table.slice(offset, length), whole.slice(offset, length), check_exact=True)
    mapped = [float(whole.slice(k, 256)["samples_bar"].to_numpy().sum()) for k in range(0, whole.height, 256)]
    assert mapped == sums and resident_kib() > 3 * 1024, resident_kib()  # the whole 4 MB, mapped and touched


def test_spilled_columns_are_pyarrows_conversion_without_importing_pandas(tmp_path):
    """Every kind a stage gives per cycle (integers, floats of both widths with NaN, bools, a non-contiguous slice,
    per-cycle arrays, a width of 0, byte-swapped floats) is spilled as ``pa.array`` / polars convert it, type and values; and spilling,
    joining parts of two widths among them, does not import pandas (``pa.array`` does on its first call: seconds of a 2-core run's start)."""
    code = textwrap.dedent(f"""
        import sys
        import numpy as np
        from resotherm.runner.spill import Spill
        rng = np.random.default_rng(5)
        f = rng.normal(size=(6, 4)); f[1, 2] = np.nan
        columns = {{"i8": np.arange(6, dtype=np.int8), "u64": np.arange(6, dtype=np.uint64), "i64": rng.integers(-9, 9, 6),
                   "f32": f[:, 0].astype(np.float32), "f64": f[:, 2], "strided": f[:, 1], "ok": f[:, 3] > 0,
                   "arr": f, "arr32": f.astype(np.float32), "iarr": rng.integers(0, 5, (6, 3)), "barr": f > 0,
                   "swapped": f[:, 2].astype(">f8"), "swapped_arr": f.astype(">f4"),
                   "none": np.zeros((6, 0))}}
        spill = Spill({str(tmp_path / "stage")!r})
        spill.append(columns)
        frame = spill.close().frame()
        widths = Spill({str(tmp_path / "widths")!r})  # parts of two widths, joined and padded
        for w in (3, 5):
            widths.append({{"q": rng.integers(0, 5, 4) if w == 3 else rng.random(4), "spec": rng.random((4, w))}})
        assert widths.close().frame()["spec"].to_numpy().shape == (8, 5)
        assert "pandas" not in sys.modules, "the spill imported pandas"
        import polars as pl
        import pyarrow as pa
        for name, v in columns.items():
            v = v.astype(v.dtype.newbyteorder("="))  # what a byte-swapped array holds, in this machine's order
            want = pl.Series(v).to_arrow() if v.ndim == 2 or v.dtype == bool else pa.array(v)
            got = frame[name].to_arrow()
            assert got.type == want.type, (name, got.type, want.type)
            assert np.array_equal(np.asarray(got.to_pylist(), dtype=float), np.asarray(want.to_pylist(), dtype=float),
                                  equal_nan=True), name
        print("ok")
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


def test_a_spill_of_several_widths_is_one_padded_file_on_disk(tmp_path):
    """A per-cycle array whose width changes between batches (the spectrogram's slices follow the speed) starts a
    new part; closing joins the parts into one memory-mapped file, the narrower arrays padded with NaN (integers
    as float64, float32 kept), the scalars in the type that holds every part; nothing is left in memory."""
    import numpy as np

    from resotherm.runner.spill import ArrowFile, Spill

    rng = np.random.default_rng(3)
    parts = [{"cycle": np.arange(n), "spec": rng.normal(size=(n, w)).astype(np.float32), "count": rng.integers(0, 9, (n, w)),
              "q": (rng.random(n) if k else rng.integers(0, 5, n)), "same": rng.normal(size=(n, 2))}
             for k, (n, w) in enumerate([(4, 3), (2, 5), (3, 3), (1, 0)])]
    spill = Spill(tmp_path / "stage")
    for p in parts:
        spill.append(p)
    assert len(spill.parts) == 4
    table = spill.close()
    assert isinstance(table, ArrowFile) and [f.name for f in tmp_path.iterdir()] == ["stage.arrow"]
    frame = table.frame()

    def padded(name, dtype):
        return np.concatenate([np.pad(p[name].astype(dtype), ((0, 0), (0, 5 - p[name].shape[1])), constant_values=np.nan)
                               for p in parts])

    np.testing.assert_array_equal(frame["spec"].to_numpy(), padded("spec", np.float32))
    assert frame["spec"].dtype == pl.Array(pl.Float32, 5) and frame["count"].dtype == pl.Array(pl.Float64, 5)
    np.testing.assert_array_equal(frame["count"].to_numpy(), padded("count", np.float64))
    np.testing.assert_array_equal(frame["q"].to_numpy(), np.concatenate([p["q"] for p in parts]))
    assert frame["q"].dtype == pl.Float64 and frame["cycle"].dtype == pl.Int64
    np.testing.assert_array_equal(frame["same"].to_numpy(), np.concatenate([p["same"] for p in parts]))
    # written out as Parquet record batch by record batch (here a row group each), read back the same table
    table.write_parquet(tmp_path / "out.parquet", row_group_bytes=1)
    import pyarrow.parquet as pq

    assert pq.ParquetFile(tmp_path / "out.parquet").num_row_groups == 4
    assert_frame_equal(pl.read_parquet(tmp_path / "out.parquet"), frame, check_exact=True)


@pytest.mark.parametrize("damage", ["file", "parts"])
def test_a_damaged_cache_entry_is_recomputed_not_trusted(tmp_path, damage):
    cache = tmp_path / "cache"
    pipe = load(ROOT / "pipeline.yaml")
    first = run_recording(pipe, STEADY, tmp_path / "a", RunOptions(cache_root=str(cache)))
    assert first.status == "ok"
    victim = (next(cache.rglob("rrd.bin")) if damage == "file"  # traces.rrd, or a chunk of cycle_table's table
              else next(p for p in sorted(cache.rglob("*.parquet"))
                        if p.parent.name == "cycles" and "mass_sensor_kg" in pl.read_parquet_schema(p)))
    victim.unlink()
    again = run_recording(pipe, STEADY, tmp_path / "b", RunOptions(cache_root=str(cache), force=False))
    assert again.status == "ok", again.reason
    assert ("traces" if damage == "file" else "cycle_table") in again.executed  # not read back short or missing
    for name in ("cycles.parquet", "temperatures.parquet"):
        assert_frame_equal(pl.read_parquet(tmp_path / "b" / again.stem / name),
                           pl.read_parquet(tmp_path / "a" / first.stem / name), check_exact=True)
    assert (tmp_path / "b" / again.stem / "traces.rrd").stat().st_size > 1000


def test_a_block_repeated_under_another_cycle_counter_is_a_duplicate(tmp_path):
    """One cylinder starts one block at a time: the same start time under a new counter is a repeat (the per-cycle
    tables are joined on cylinder and start time)."""
    import numpy as np
    from mcap_factory import T0_NS, pressure_payload, write

    from resotherm.ingest.recording import Recording

    samples = np.linspace(1.0, 2.0, 7200)
    path = write(tmp_path / "dup.mcap", pressure=[(T0_NS, pressure_payload(1, 5, samples)),
                                                  (T0_NS, pressure_payload(1, 6, samples)),
                                                  (T0_NS + 60_000_000, pressure_payload(1, 7, samples))])
    rec = Recording(path)
    assert sum(len(b) for b in rec.stream()) == 2
    assert [p.count for p in rec.problems if p.kind == "duplicate"] == [1]


def test_a_recording_without_one_usable_block_fails_saying_so(tmp_path):
    from mcap_factory import T0_NS, pressure_payload, write

    cls_bytes = pressure_payload(1, 1, [1.0, 2.0])[:-3]  # samples cut inside a float: every block unusable
    path = write(tmp_path / "none.mcap", pressure=[(T0_NS + i * 60_000_000, cls_bytes) for i in range(3)])
    result = run_recording(load(ROOT / "pipeline.yaml"), path, tmp_path / "out", RunOptions(cache_root=None))
    assert result.status == "failed" and "internal" not in result.reason
    assert "/indicating/pressure" in result.reason and "no usable pressure block" in result.reason, result.reason


def test_prestarted_workers_are_taken_by_the_next_pool_or_stopped_at_once(monkeypatch):
    """Where workers are spawned, prestart spawns them at once for the next pool to take, and discard stops the
    ones nobody took at once."""
    import multiprocessing

    from resotherm.runner import parallel

    monkeypatch.setattr(parallel, "_context", lambda: multiprocessing.get_context("spawn"))
    parallel.prestart(1)
    executor, processes = parallel._PRESTARTED[1]
    assert len(processes) == 1 and processes[0].is_alive()  # spawned at once, before any pool asks
    pool = parallel.CyclePool(1)
    assert pool.pool is executor and 1 not in parallel._PRESTARTED  # taken, not started again
    pool.close()
    parallel.prestart(1)
    _, processes = parallel._PRESTARTED[1]
    parallel.discard_prestarted()  # nobody took them: stopped, even while they may still be importing
    assert not parallel._PRESTARTED and not any(p.is_alive() for p in processes)


@pytest.mark.skipif("forkserver" not in __import__("multiprocessing").get_all_start_methods(), reason="no fork server")
def test_workers_fork_from_a_server_that_imported_once():
    """Where there is a fork server, the workers are forked from it when the first batch comes: their parent is the
    server, and a worker has used well under the second of CPU that importing the stages costs when its first
    batch arrives (a spawned worker imports them itself); each batch comes back in order."""
    import os

    import toy_stages

    from resotherm.ingest.recording import Recording
    from resotherm.runner import parallel

    pool = parallel.CyclePool(2)
    assert pool.pool is None and not parallel._PRESTARTED  # nothing spawned: forked at the first batch
    batches = list(Recording(STEADY).stream())
    tasks = [parallel.CycleTask("probe", toy_stages.worker_probe, None, {"batch": "recording.pressure"})]
    got = [out["probe"] for out, _ in pool.map(tasks, iter(batches), {})]
    pool.close()
    assert [int(g["n"][0]) for g in got] == [len(b) for b in batches]
    parents = {int(g["parent"][0]) for g in got}
    assert len(parents) == 1 and os.getpid() not in parents  # the fork server
    assert min(float(g["cpu_s"][0]) for g in got) < 0.5, [float(g["cpu_s"][0]) for g in got]


def test_the_reader_goes_on_while_the_workers_start(monkeypatch):
    """The workers start in a thread (forking waits for the fork server's imports): the reader goes on filling the
    slots meanwhile, and the batches it read come back in read order once the workers are there."""
    import threading

    import toy_stages

    from resotherm.ingest.recording import Recording
    from resotherm.runner import parallel

    batches = list(Recording(STEADY).stream())
    assert len(batches) >= 3
    read_on = threading.Event()  # set when the reader has given a third batch
    made = parallel._executor

    read_first = []

    def slow_executor(workers):  # the workers are only there once the reader has read on
        read_first.append(read_on.wait(timeout=10))  # False: the reader waited for the workers
        return made(workers)

    def reading():
        for k, batch in enumerate(batches):
            if k == 2:
                read_on.set()
            yield batch

    monkeypatch.setattr(parallel, "_executor", slow_executor)
    monkeypatch.setattr(parallel, "prestart", lambda workers: None)  # no spawned executor waiting to be taken
    tasks = [parallel.CycleTask("probe", toy_stages.worker_probe, None, {"batch": "recording.pressure"})]
    pool = parallel.CyclePool(1)
    got = list(pool.map(tasks, reading(), {}))
    pool.close()
    assert read_first == [True]
    assert [int(out["probe"]["n"][0]) for out, _ in got] == [len(b) for b in batches]


@pytest.mark.skipif("forkserver" not in __import__("multiprocessing").get_all_start_methods(), reason="no fork server")
@pytest.mark.parametrize("broken", ["ensure_running", "connect_to_new_process"])
def test_workers_are_spawned_when_the_fork_server_fails(monkeypatch, broken):
    """A fork server that cannot start or fork (a sandbox without Unix sockets) costs nothing but its speed: the
    workers are spawned instead, say why, and give the batches back in order."""
    import multiprocessing.forkserver
    import os

    import toy_stages

    from resotherm.ingest.recording import Recording
    from resotherm.runner import parallel

    def fail(*args, **kwargs):
        raise OSError("no Unix sockets here")

    monkeypatch.setattr(parallel, "_NO_FORKSERVER", [])
    monkeypatch.setattr(multiprocessing.forkserver, broken, fail)
    batches = list(Recording(STEADY).stream())
    tasks = [parallel.CycleTask("probe", toy_stages.worker_probe, None, {"batch": "recording.pressure"})]
    with pytest.warns(RuntimeWarning, match="cycle workers are spawned.*no Unix sockets here"):
        pool = parallel.CyclePool(1)
        got = [out["probe"] for out, _ in pool.map(tasks, iter(batches), {})]
    pool.close()
    assert [int(g["n"][0]) for g in got] == [len(b) for b in batches]
    assert {int(g["parent"][0]) for g in got} == {os.getpid()}  # spawned by this process
    assert parallel._NO_FORKSERVER == ["OSError: no Unix sockets here"]


def test_no_worker_processes_start_when_the_pass_comes_from_the_cache(tmp_path, pools_made):
    """A rerun after a change downstream of the pass (a rows parameter) takes the cycle stages from the cache: no
    worker processes are started for it. A change of a cycle stage's parameter starts them again."""
    def started():
        return [pool.workers for pool in pools_made]

    opt = RunOptions(cache_root=str(tmp_path / "cache"), cycle_workers=2, parallel_min_bytes=0)
    pipe = load(ROOT / "pipeline.yaml")
    assert run_recording(pipe, STEADY, tmp_path / "out", opt).status == "ok" and started() == [2]
    downstream = pipe.with_overrides({"filtered_mass": {"jump_sigmas": 6.0}})
    again = run_recording(downstream, STEADY, tmp_path / "out", opt)
    assert again.status == "ok" and "resonance" in again.from_cache and "filtered_mass" in again.executed
    assert started() == [2]  # nothing started for a pass served by the cache
    upstream = downstream.with_overrides({"resonance": {"hop_fraction": 0.125}})
    third = run_recording(upstream, STEADY, tmp_path / "out", opt)
    assert third.status == "ok" and "resonance" in third.executed and started() == [2, 2]


def test_the_traces_get_the_spilled_blocks_to_read_by_slices(tmp_path, monkeypatch):
    """The traces stage's blocks (with --rrd full every cycle's trace) come as the spill itself, read a slice at a
    time when traces.rrd is written, not as a mapping of the whole file."""
    from resotherm.runner.spill import ArrowFile
    from resotherm.stages import traces

    given = []
    built = traces.RrdOutput.__init__

    def record(self, *args, recording_id):
        given.append(type(args[1]))
        built(self, *args, recording_id=recording_id)

    monkeypatch.setattr(traces.RrdOutput, "__init__", record)
    result = run_recording(load(ROOT / "pipeline.yaml"), STEADY, tmp_path / "out", RunOptions(cache_root=None))
    assert result.status == "ok", result.reason
    assert given == [ArrowFile]
