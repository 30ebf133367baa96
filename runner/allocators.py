"""How the three allocators of a run give memory back, set before polars and pyarrow are loaded (the console script,
``resotherm.cli.run_cli``, calls :func:`configure` first; a program that imports resotherm as a library keeps its own).

A run's main process frees most of what it allocates within a phase (a chunk of the per-cycle chain, an output
writer), and without this each allocator keeps its high-water mark resident, so the process's peak grew with the
recording's length (a 600 s recording's main PSS peaked about 88 MiB above a 150 s one's, nearly all of it anonymous
memory the allocators held free, not data):

- polars' jemalloc keeps freed pages for 10 s (``dirty_decay_ms``): returned at once instead;
- pyarrow's default pool (mimalloc) keeps the segments a thread freed, the rows threads' among them: pyarrow uses
  the system allocator instead (no slower for the run's few, large buffers);
- glibc raises its mmap threshold to the size of a freed large block (up to 32 MiB), so that the heap a phase grew
  stays as it was left: the thresholds are fixed at that 32 MiB from the start, and :func:`release` trims the heap
  after each phase. A 4 MiB threshold held the peak lower (316 / 339 MiB main at 150 / 600 s, against 353 / 368)
  but grew more with the length (+10 % above the baseline against +6 %) and cost about 0.5 s of system time on
  the 5-minute WLTP (mmap and page faults for every large array; 1.65-1.86 s against 1.14-1.27 s); 128-256 KiB
  tripled trapped_mass's time.

A setting already in the environment is left as it is; ``RESOTHERM_ALLOCATORS=default`` leaves all three alone.
None changes a value, only where freed memory goes.
"""

from __future__ import annotations

import functools
import os

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
THRESHOLD = 32 << 20  # glibc's own upper bound for its dynamic mmap threshold (64-bit)


def configure() -> None:
    if os.environ.get("RESOTHERM_ALLOCATORS") == "default":
        return
    # read when the libraries' allocators start (at their first allocation): before polars or pyarrow is imported;
    # inherited by the cycle workers' fork server
    os.environ.setdefault("_RJEM_MALLOC_CONF", "dirty_decay_ms:0,muzzy_decay_ms:0")
    os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")
    if "MALLOC_MMAP_THRESHOLD_" in os.environ or "MALLOC_TRIM_THRESHOLD_" in os.environ:
        return  # glibc read them itself
    libc = _glibc()
    if libc is not None:
        libc.mallopt(_M_MMAP_THRESHOLD, THRESHOLD)  # a fixed threshold: no dynamic raising
        libc.mallopt(_M_TRIM_THRESHOLD, THRESHOLD)


def release() -> None:
    """Give back what the allocators hold free now (after a phase that churned through much memory): pyarrow's
    pool, and with it glibc's free pages inside its arenas (``malloc_trim``); a few milliseconds."""
    import pyarrow as pa

    pa.default_memory_pool().release_unused()
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)


@functools.cache
def _glibc():
    """The C library when it is glibc (it has mallopt and malloc_trim), else None."""
    import ctypes

    try:
        libc = ctypes.CDLL(None)
        libc.mallopt, libc.malloc_trim  # noqa: B018: AttributeError where the C library has none
    except (OSError, AttributeError):
        return None
    return libc
