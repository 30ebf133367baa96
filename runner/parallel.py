"""The cycle stages on both cores: this process reads and decodes the recording, worker processes compute.

Reading (decompression, protobuf, CAN) and the cycle stages (filters, spectra) each take a core's
worth of a test hour; in one process they add up. Here each pressure batch is copied once into a
shared-memory slot and handed to a pool of worker processes, which run the cycle stages on it and
send back the per-cycle columns (a few kB per block); the batches come back in the order they were
read, so the spilled tables are the same as a serial pass, row for row. A bounded ring of slots
bounds the memory: when every slot is in flight the reader waits for the oldest. It never computes a batch
itself, so it never imports what only the cycle stages need (``scipy.signal``: a second of CPU); with two workers
and the reader on two cores, the kernel shares the cores among the three whichever is the slower.

Workers are forked from a fork server that imported the stages once (where there is one: Linux, macOS), else
spawned. A run killed outright (SIGKILL, the OOM killer, a scheduler's timeout) leaves nothing behind: each
worker asks the kernel for a signal when its parent dies (Linux ``PR_SET_PDEATHSIG``; the parent is the run,
or its fork server, which ends with the run) and watches its parent's and the run's pid besides, and then
removes the dead run's slots and exits; the slots are named
``resotherm_<owner pid>_<random>`` in ``/dev/shm``, so :func:`sweep_segments` (``resotherm run``
calls it at start) removes whatever a dead run still left there.
"""

from __future__ import annotations

import atexit
import concurrent.futures as cf
import importlib
import multiprocessing
import os
import secrets
import signal
import sys
import threading
import time
import warnings
from collections import deque
from dataclasses import dataclass
from multiprocessing import forkserver, resource_tracker, shared_memory
from typing import Any, Iterator

import numpy as np

from resotherm.ingest.batch import PressureBatch

STAGE_ERRORS = (ValueError, KeyError, TypeError, ArithmeticError)  # a stage's failure on bad data, not a bug
# Shared-memory slots per worker. The batches of all cylinders fill up together, so they come in bursts of one per
# cylinder; with too few slots the reader waits in each burst and the workers then run dry while it reads on.
# Measured on a test hour (batches of 7.4 MB, 2 workers, when the reader computed a batch itself where it now waits):
# 2 slots per worker 39.3-40.1 s, 4: 34.0-35.1 s, 8: 32.9-33.3 s, for at most 118 MB of slots.
SLOTS_PER_WORKER = 8


class StageFailure(Exception):
    """A stage failed: its name and what went wrong (raised in the runner, or in a cycle worker and carried back:
    the arguments pickle as they are)."""

    def __init__(self, stage: str, what: str):
        super().__init__(stage, what)
        self.stage, self.what = stage, what

    def __str__(self) -> str:
        return f"{self.stage}: {self.what}"


@dataclass(frozen=True)
class CycleTask:
    name: str
    function: Any
    params: Any
    inputs: dict[str, str]


_ATTACHED: dict[int, shared_memory.SharedMemory] = {}  # in a worker: slot index -> its mapping


def numpy_friendly_allocator() -> None:
    """Keep glibc from handing every freed array back to the system and faulting the next one in afresh.

    The stages allocate and free arrays of megabytes per pressure batch. glibc maps blocks above its mmap
    threshold one by one and trims the heap above its trim threshold; dask's nanny even starts workers with
    ``MALLOC_TRIM_THRESHOLD_=65536`` (``distributed.nanny.pre-spawn-environ``), under which resonance took 4.1 s
    instead of 2.0 s on 20,000 blocks. Here arrays below 16 MiB come from the heap and up to 64 MiB of free heap
    is kept for reuse (measured: cycle_metrics 0.82 s -> 0.58 s on the same blocks, peak memory unchanged).
    glibc only; elsewhere nothing changes."""
    import ctypes
    import ctypes.util

    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    mallopt(M_MMAP_THRESHOLD, 16 << 20)
    mallopt(M_TRIM_THRESHOLD, 64 << 20)


SEGMENT_PREFIX = "resotherm_"  # shared-memory slots: resotherm_<owner pid>_<random>
SHM_DIR = "/dev/shm"


def _segment_name() -> str:
    return f"{SEGMENT_PREFIX}{os.getpid()}_{secrets.token_hex(6)}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def sweep_segments(owner: int | None = None) -> list[str]:
    """Remove the slots in /dev/shm of runs that are dead (or of ``owner``, given: a run known dead); the names
    removed. Nothing happens where there is no /dev/shm (not Linux)."""
    try:
        names = os.listdir(SHM_DIR)
    except OSError:
        return []
    removed = []
    for name in names:
        if not name.startswith(SEGMENT_PREFIX):
            continue
        pid = name[len(SEGMENT_PREFIX):].split("_", 1)[0]
        if not pid.isdigit() or (int(pid) != owner and (int(pid) == os.getpid() or _alive(int(pid)))):
            continue
        try:
            os.unlink(os.path.join(SHM_DIR, name))
            removed.append(name)
        except OSError:  # gone already, or not ours to remove
            pass
    return removed


_PARENT_GONE = signal.SIGUSR1  # what the kernel sends a worker whose parent died (the default ends it, too)


def _parent_died(parent: int) -> None:
    """The run that started this worker is gone: free its slots and end (no one will send work or read results)."""
    sweep_segments(parent)
    os._exit(1)


def _watch_parent(parent: int) -> None:
    """End this worker when the run (``parent``) dies: a parent-death signal (Linux), and a thread that notices
    the parent pid change (any system, and a parent-death signal is sent when the parent's *thread* ends, not only
    the process: the handler checks). The worker's own parent is the run, or the fork server the run started,
    which ends with the run."""
    ppid = os.getppid()

    def orphaned() -> bool:
        return os.getppid() != ppid or not _alive(parent)

    def on_signal(signum, frame):
        if orphaned():
            _parent_died(parent)

    signal.signal(_PARENT_GONE, on_signal)
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(_PARENT_GONE), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if orphaned():  # died before the signal was asked for
        _parent_died(parent)

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if orphaned():
                _parent_died(parent)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


# what a worker imports before work comes (the cycle stages spend their import time on scipy.signal): in the fork
# server once, where there is one, and the workers forked from it share the pages
WORKER_IMPORTS = ("scipy.signal", "resotherm.stages.registry", "resotherm.runner.parallel")


def _context() -> multiprocessing.context.BaseContext:
    """How workers start: forked from a fork server that imported :data:`WORKER_IMPORTS` once (Linux, macOS), so
    that a worker costs no second or two of imports of its own; else spawned. Never forked from the run itself:
    a fork of a process whose polars threads already run can deadlock (the fork server is a fresh process that
    imports polars but never runs it)."""
    if "forkserver" in multiprocessing.get_all_start_methods() and not _NO_FORKSERVER:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(WORKER_IMPORTS))
        return ctx
    return multiprocessing.get_context("spawn")


_NO_FORKSERVER: list[str] = []  # why the fork server could not be used in this process (then workers are spawned)


def _without_forkserver(exc: BaseException) -> None:
    """The fork server failed to start or to fork (a sandbox without Unix sockets, say): spawn from now on, and
    say so once (each worker then imports the stages itself, a second or two)."""
    _NO_FORKSERVER.append(f"{type(exc).__name__}: {exc}")
    warnings.warn(f"cycle workers are spawned, not forked from a fork server: {_NO_FORKSERVER[0]}", RuntimeWarning,
                  stacklevel=2)


def _init(parent: int | None = None) -> None:
    if parent is not None:
        _watch_parent(parent)
    numpy_friendly_allocator()
    for name in WORKER_IMPORTS:  # nothing to do when forked from the fork server
        importlib.import_module(name)


def _started() -> None:
    """Nothing: submitted once per worker when the pool starts, so that the executor starts them all now (forked, or
    spawned to import while the reader still loads the pipeline and hashes the recording)."""


def _executor(workers: int) -> cf.ProcessPoolExecutor:
    ctx = _context()
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init, initargs=(os.getpid(),))
    try:
        for _ in range(workers):  # the executor starts a worker per submission until it has them all
            pool.submit(_started)
    except (OSError, EOFError) as exc:
        if ctx.get_start_method() != "forkserver":
            raise
        pool.shutdown(wait=True, cancel_futures=True)
        _without_forkserver(exc)
        return _executor(workers)
    return pool


_PRESTARTED: dict[int, tuple[cf.ProcessPoolExecutor, list]] = {}  # workers -> (executor, its processes)


def prestart(workers: int) -> None:
    """Get the workers' imports going now, overlapping the caller's own start (loading the pipeline): the fork
    server starts and imports (the workers are forked from it when the first :class:`CyclePool` maps); without
    one, ``workers`` worker processes are spawned for the next pool of that size to take. Workers nobody takes
    are stopped by :func:`discard_prestarted` (or at exit); the fork server ends with this process."""
    if workers <= 0:
        return
    resource_tracker.ensure_running()  # before the workers start, so that they share it
    if _context().get_start_method() == "forkserver":
        try:
            forkserver.ensure_running()  # returns at once: the server imports on its own
            return
        except (OSError, EOFError) as exc:
            _without_forkserver(exc)
    if workers not in _PRESTARTED:
        before = set(multiprocessing.active_children())
        pool = _executor(workers)  # its processes start in the submissions
        _PRESTARTED[workers] = pool, [p for p in multiprocessing.active_children() if p not in before]


def discard_prestarted() -> None:
    """Stop the workers nobody took at once: they may still be importing, and a cached night should not wait
    for that; and close the pool a batch kept for a next recording (:func:`close_idle`)."""
    close_idle()
    while _PRESTARTED:
        pool, processes = _PRESTARTED.popitem()[1]
        for p in processes:
            p.terminate()
        # the executor's own thread reaps its processes: waiting for it, not reaping beside it, leaves no process
        # that a race of the two calls to waitpid reports alive when it is gone
        pool.shutdown(wait=True, cancel_futures=True)
        for p in processes:
            p.join()


atexit.register(discard_prestarted)


def _attach(index: int, name: str) -> shared_memory.SharedMemory:
    """Slot ``index`` mapped in this worker. A slot the reader replaced (a larger batch: another recording of a
    batch, whose pool this is too) is unmapped here, so that its memory goes when the reader unlinks it."""
    shm = _ATTACHED.get(index)
    if shm is None or shm.name.lstrip("/") != name.lstrip("/"):
        if shm is not None:
            shm.close()
        # spawned workers share the reader's resource tracker: the reader unlinks the slot, the worker only maps it
        shm = _ATTACHED[index] = shared_memory.SharedMemory(name=name)
    return shm


def run_tasks(tasks: list[CycleTask], batch: PressureBatch, values: dict[str, Any]) -> tuple[dict, dict[str, float]]:
    """Every cycle stage on one batch: ({stage: columns}, {stage: seconds})."""
    outputs, seconds = {}, {}
    for task in tasks:
        args = {arg: (batch if ref == "recording.pressure" else values[ref]) for arg, ref in task.inputs.items()}
        t0 = time.perf_counter()
        try:
            outputs[task.name] = task.function(**args, params=task.params)
        except STAGE_ERRORS as exc:
            raise StageFailure(task.name, str(exc)) from None
        seconds[task.name] = time.perf_counter() - t0
    return outputs, seconds


def _compute(index: int, slot: str, shape: tuple[int, int], meta: dict, tasks: list[CycleTask],
             values: dict[str, Any]) -> tuple[dict[str, dict], dict[str, float]]:
    samples = np.ndarray(shape, dtype="<f4", buffer=_attach(index, slot).buf)
    samples.flags.writeable = False
    outputs, seconds = run_tasks(tasks, PressureBatch(samples=samples, **meta), values)
    # nothing sent back may point into the slot: it is reused once this returns
    return {name: {k: np.array(v, copy=True) for k, v in out.items()} for name, out in outputs.items()}, seconds


_IDLE: dict[int, "CyclePool"] = {}  # workers -> the pool a finished recording left for the next one of its batch


def close_idle() -> None:
    """Close the pool kept for a next recording (its workers and slots): the batch is over."""
    while _IDLE:
        _IDLE.popitem()[1]._shutdown()


class CyclePool:
    """``workers`` processes running the cycle stages on each batch of :meth:`map`, results in input order. They
    are forked from the fork server at the first batch, or were spawned by :func:`prestart` (a second or two of
    imports each); or the whole pool is the one the previous recording of a batch kept (:meth:`get`,
    :meth:`close` with ``keep``)."""

    def __init__(self, workers: int):
        self.workers = workers
        prestart(workers)  # the fork server's imports begin (nothing when it runs), or the workers are spawned
        # the executor: from prestart, else made at the first batch (forking waits for the fork server's imports)
        self.pool: cf.ProcessPoolExecutor | None = _PRESTARTED.pop(workers, (None,))[0]
        self._starting: cf.Future | None = None  # the executor being made in a thread (:meth:`start`)
        self._closed = False
        self.slots: list[shared_memory.SharedMemory] = []
        self._finished = False  # the last map ran to its end: nothing in flight, no worker lost

    @classmethod
    def get(cls, workers: int) -> "CyclePool":
        """The pool the previous recording kept, workers and slots (nothing to spawn, import or map again: a
        second or two of CPU per worker and recording on a night of many), else a new one."""
        return _IDLE.pop(workers, None) or cls(workers)

    def start(self) -> None:
        """Start the workers (:meth:`map` does at its first batch), in a thread: forking from the fork server
        waits until the server has imported :data:`WORKER_IMPORTS`, 1.2 s into the reading of a 150 s WLTP on
        2 cores, and the reader goes on filling the slots meanwhile. :meth:`_ready` takes the executor."""
        if self.pool is None and self._starting is None and not self._closed:
            starting = self._starting = cf.Future()

            def make() -> None:
                try:
                    starting.set_result(_executor(self.workers))
                except BaseException as exc:  # given to the reader by _ready
                    starting.set_exception(exc)

            threading.Thread(target=make, name="resotherm-workers-start", daemon=True).start()

    def _ready(self, wait: bool) -> bool:
        """Whether the executor is there, taking it from :meth:`start`'s thread once made (waiting for it with
        ``wait``); a failure to start is raised here."""
        if self.pool is None and self._starting is not None and (wait or self._starting.done()):
            starting, self._starting = self._starting, None
            self.pool = starting.result()
        return self.pool is not None

    def map(self, tasks: list[CycleTask], batches: Iterator[PressureBatch],
            values: dict[str, Any]) -> Iterator[tuple[dict, dict[str, float]]]:
        """({stage: columns}, {stage: seconds}) of ``tasks`` for every batch, in order. A batch goes to a worker when
        a slot is free; when every slot is in flight the oldest batch's result is waited for (and given) first. What
        the tasks read besides the batch is taken from ``values`` when the first batch comes."""
        self._finished = False
        free = deque(range(SLOTS_PER_WORKER * self.workers))
        queue: deque[tuple[int, cf.Future]] = deque()  # (slot, future), in read order
        waiting: deque[tuple] = deque()  # (slot, _compute's arguments) read while the workers still start
        shared = None
        for batch in batches:
            if shared is None:  # the first batch: the workers start now (reading has begun), not before
                shared = {ref: values[ref] for t in tasks for ref in t.inputs.values() if ref != "recording.pressure"}
                self.start()
            while not free:  # every slot in flight: the workers have the cores, this process only reads
                self._submit(waiting, queue, wait=True)
                yield self._pop(queue, free)
            slot = free.popleft()
            shm = self._slot(slot, batch.samples.nbytes)
            np.ndarray(batch.samples.shape, dtype="<f4", buffer=shm.buf)[...] = batch.samples
            meta = {f: getattr(batch, f) for f in ("cylinder", "start_angle_deg", "resolution_deg", "cycle",
                                                  "log_time_ns", "duration_s", "pegged")}
            waiting.append((slot, (slot, shm.name, batch.samples.shape, meta, tasks, shared)))
            del batch  # the samples are in the slot: nothing queued holds a batch
            self._submit(waiting, queue, wait=False)
            while queue and queue[0][1].done():
                yield self._pop(queue, free)
        self._submit(waiting, queue, wait=True)
        while queue:
            yield self._pop(queue, free)
        self._finished = True

    def _submit(self, waiting: deque, queue: deque, wait: bool) -> None:
        """Hand the batches read while the workers started to them, in read order, once they are there."""
        if waiting and self._ready(wait):
            while waiting:
                slot, args = waiting.popleft()
                queue.append((slot, self.pool.submit(_compute, *args)))

    @staticmethod
    def _pop(queue: deque, free: deque):
        slot, work = queue.popleft()
        result = work.result()
        free.append(slot)
        return result

    def _slot(self, index: int, nbytes: int) -> shared_memory.SharedMemory:
        while len(self.slots) <= index:
            self.slots.append(None)
        shm = self.slots[index]
        if shm is None or shm.size < nbytes:
            if shm is not None:
                shm.close()
                shm.unlink()
            shm = self.slots[index] = shared_memory.SharedMemory(name=_segment_name(), create=True,
                                                                 size=max(nbytes, 1 << 20))
        return shm

    def close(self, keep: bool = False) -> None:
        """Stop the workers and free the slots (again: nothing). With ``keep`` (another recording of the batch comes)
        a pool whose last map ran to its end is kept whole for :meth:`get` instead; :func:`close_idle` closes it."""
        if _IDLE.get(self.workers) is self:
            return  # kept already: the caller's own close at the end of the recording
        if keep and self._finished and self.workers not in _IDLE and not self._closed:
            _IDLE[self.workers] = self
            return
        self._shutdown()

    def _shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._starting is not None:  # a map that ended before the workers were there
            try:
                self._ready(wait=True)
            except Exception:  # they never started: nothing to stop
                pass
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
        self.pool = None
        for shm in self.slots:
            if shm is not None:
                shm.close()
                shm.unlink()
        self.slots = []
