"""The runner across processes: SIGKILL in the middle of writing, and a real Dask cluster."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from resotherm.recordings import SAMPLES_DIR
from resotherm.recordings.simulator.writer import SimulationOptions, simulate

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
RESOTHERM = [str(BIN / "resotherm")] if (BIN / "resotherm").exists() else [sys.executable, "-m", "resotherm.cli"]


def run_cli(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([*RESOTHERM, *args], capture_output=True, text=True, cwd=ROOT, **kw)


def complete_or_absent(folder: Path) -> bool:
    """Either no output folder, or a manifest whose every file is there and readable."""
    if not folder.exists():
        return True
    manifest = json.loads((folder / "manifest.json").read_text())
    for name in manifest["files"]:
        if name.endswith(".parquet"):
            pl.read_parquet(folder / name)
    return manifest["status"] == "ok"


@pytest.fixture(scope="module")
def medium(tmp_path_factory):
    out = tmp_path_factory.mktemp("kill") / "medium.mcap"
    simulate(SimulationOptions(test="free", out=out, duration_s=12.0, seed=4))
    return out


def test_sigkill_during_a_run_never_leaves_a_half_written_output(medium, tmp_path):
    reference = tmp_path / "ref"
    assert run_cli("run", str(medium), "--out", str(reference), "--no-cache", "--quiet").returncode == 0
    ref_table = pl.read_parquet(reference / "medium" / "cycles.parquet")
    out, cache = tmp_path / "out", tmp_path / "cache"
    rng = np.random.default_rng(9)
    for trial in range(10):
        proc = subprocess.Popen([*RESOTHERM, "run", str(medium), "--out", str(out), "--cache", str(cache), "--force",
                                 "--quiet"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(float(rng.uniform(0.4, 2.5)))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert complete_or_absent(out / "medium"), f"trial {trial}"
        visible = [p.name for p in out.iterdir() if not p.name.startswith(".")] if out.exists() else []
        assert set(visible) <= {"medium", "batch.json", "index.html", "trends.html", "catalog", "plotly.min.js"}
    # a rerun recovers: the lock of the killed run is gone, outputs complete and correct, the cache sound
    again = run_cli("run", str(medium), "--out", str(out), "--cache", str(cache), "--quiet")
    assert again.returncode == 0, again.stderr
    assert pl.read_parquet(out / "medium" / "cycles.parquet").equals(ref_table)
    assert not list(out.glob(".medium~*.partial"))


def _wait_for(path: Path, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > end:
            raise TimeoutError(f"{path} did not appear")
        time.sleep(0.1)


def test_a_real_dask_cluster_gives_the_in_process_results_bit_for_bit(tmp_path):
    dask = str(BIN / "dask")
    if not Path(dask).exists():
        pytest.fail("the dask command is not installed with the project")
    sf = tmp_path / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    scheduler = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--scheduler-file", str(sf),
                                  "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    worker = None
    try:
        _wait_for(sf)
        worker = subprocess.Popen([dask, "worker", "--scheduler-file", str(sf), "--nthreads", "1", "--nworkers", "1",
                                   "--no-dashboard", "--host", "127.0.0.1"], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, env=env, cwd=ROOT)
        from dask.distributed import Client

        with Client(scheduler_file=str(sf), timeout="30s") as client:
            client.wait_for_workers(1, timeout=60)
        recs = [str(SAMPLES_DIR / "steady-2pt.mcap"), str(SAMPLES_DIR / "wltp-tipout.mcap")]
        distributed = run_cli("run", *recs, "--executor", "dask", "--scheduler-file", str(sf), "--out",
                              str(tmp_path / "dask"), "--no-cache", "--quiet")
        assert distributed.returncode == 0, distributed.stderr
        local = run_cli("run", *recs, "--out", str(tmp_path / "local"), "--no-cache", "--quiet")
        assert local.returncode == 0, local.stderr
        for stem in ("steady-2pt", "wltp-tipout"):
            a = (tmp_path / "dask" / stem / "cycles.parquet").read_bytes()
            b = (tmp_path / "local" / stem / "cycles.parquet").read_bytes()
            assert a == b
            ma = json.loads((tmp_path / "dask" / stem / "manifest.json").read_text())
            mb = json.loads((tmp_path / "local" / stem / "manifest.json").read_text())
            assert {k: v["cache_key"] for k, v in ma["stages"].items()} == {k: v["cache_key"] for k, v in mb["stages"].items()}
    finally:
        for proc in (worker, scheduler):
            if proc is not None:
                proc.terminate()
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def _children(pid: int) -> set[int]:
    """The processes descended from ``pid`` (Linux /proc): its children and theirs (workers forked from a fork
    server are the server's children)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, todo = set(), [pid]
    while todo:
        parent = todo.pop()
        for child, p in parents.items():
            if p == parent and child not in found:
                found.add(child)
                todo.append(child)
    return found


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has ended (only its exit status waits for its new parent)


def _segments(pid: int) -> list[str]:
    return sorted(p.name for p in Path("/dev/shm").glob(f"resotherm_{pid}_*"))


@pytest.mark.skipif(not Path("/dev/shm").is_dir() or not sys.platform.startswith("linux"), reason="Linux /dev/shm")
def test_sigkill_of_the_main_process_leaves_no_worker_and_no_shared_memory(medium, tmp_path):
    env = {**os.environ, "RESOTHERM_PARALLEL_MIN_BYTES": "0"}  # this recording starts cycle workers
    proc = subprocess.Popen([*RESOTHERM, "run", str(medium), "--out", str(tmp_path / "out"), "--no-cache", "--force",
                             "--quiet", "--cycle-workers", "2"], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 120
        # mid-pass: the slots exist once batches come, the two workers (and the resource tracker, the fork server)
        # once they have started
        expected = 4 if "forkserver" in multiprocessing.get_all_start_methods() else 3
        while not _segments(proc.pid) or len(children := _children(proc.pid)) < expected:
            assert proc.poll() is None, "the run ended before its pass was seen"
            assert time.monotonic() < end, f"no shared-memory slot or no workers appeared: {_children(proc.pid)}"
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    end = time.monotonic() + 10
    while time.monotonic() < end and ([c for c in children if _alive(c)] or _segments(proc.pid)):
        time.sleep(0.1)
    assert not [c for c in children if _alive(c)], "a worker outlived the killed run"
    assert not _segments(proc.pid), "shared memory of the killed run is left in /dev/shm"


def test_run_removes_the_shared_memory_a_dead_run_left(tmp_path):
    from multiprocessing import shared_memory

    from resotherm.runner.parallel import sweep_segments

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid that is no process's any more
    left = shared_memory.SharedMemory(name=f"resotherm_{dead.pid}_feedbeef", create=True, size=4096)
    mine = shared_memory.SharedMemory(name=f"resotherm_{os.getpid()}_cafe", create=True, size=4096)
    try:
        assert f"resotherm_{dead.pid}_feedbeef" in sweep_segments()
        assert not Path(f"/dev/shm/resotherm_{dead.pid}_feedbeef").exists()
        assert Path(f"/dev/shm/resotherm_{os.getpid()}_cafe").exists()  # a live run's slots stay
    finally:
        left.close()
        mine.close()
        mine.unlink()
        try:
            left.unlink()
        except FileNotFoundError:
            pass


@pytest.mark.parametrize("env, expect", [
    ({}, ("dirty_decay_ms:0,muzzy_decay_ms:0", "system", "system")),
    ({"ARROW_DEFAULT_MEMORY_POOL": "mimalloc"}, ("dirty_decay_ms:0,muzzy_decay_ms:0", "mimalloc", "mimalloc")),
    ({"RESOTHERM_ALLOCATORS": "default"}, (None, None, None)),
])
def test_the_console_script_sets_the_allocators_unless_told_not_to(env, expect):
    """runner.allocators.configure (the console script's first step): polars' jemalloc returns freed pages at once and
    pyarrow allocates from the system allocator, unless the environment already says otherwise or
    RESOTHERM_ALLOCATORS=default; release() gives back what they hold free. A library import changes nothing."""
    code = ("import os\nfrom resotherm.runner.allocators import configure, release\nconfigure()\nimport pyarrow as pa\n"
            "release()\nbackend = pa.default_memory_pool().backend_name if os.environ.get('ARROW_DEFAULT_MEMORY_POOL') "
            "else None\nimport json\nprint(json.dumps([os.environ.get('_RJEM_MALLOC_CONF'), "
            "os.environ.get('ARROW_DEFAULT_MEMORY_POOL'), backend]))\n")
    clean = {k: v for k, v in os.environ.items()
             if k not in ("_RJEM_MALLOC_CONF", "ARROW_DEFAULT_MEMORY_POOL", "RESOTHERM_ALLOCATORS")}
    r = subprocess.run([sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert tuple(json.loads(r.stdout)) == expect
    r = subprocess.run([sys.executable, "-c", "import os, resotherm.cli\nprint(os.environ.get('ARROW_DEFAULT_MEMORY_POOL'))"],
                       env=clean, capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "None"
