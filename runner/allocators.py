"""How the three allocators of a run give memory back, set before polars and pyarrow are loaded (the console script,
``resotherm.cli.run_cli``, calls :func:`configure` first; a program that imports resotherm as a library keeps its own).

A run's main process frees most of what it allocates within a phase (a chunk of the per-cycle chain, an output
writer), and without this each allocator keeps its high-water mark resident, so the process's peak grew with the
recording's length (a 600 s recording's main PSS peaked about 88 MiB above a 150 s one's, nearly all of it anonymous
memory the allocators held free, not data):

- polars' jemalloc keeps freed pages for 10 s (``dirty_decay_ms``): returned at once instead;
- pyarrow's default pool (mimalloc) keeps the segments a thread freed, the rows threads' among them: pyarrow uses
  the system allocator instead (no slower for the run's few, large buffers);
- glibc raises its mmap threshold to the size of a freed large block (up to 32 MiB), so that NumPy arrays of a chunk
  then come from the heap and their holes stay resident: the threshold is fixed at 4 MiB (and the heap's top is
  trimmed beyond 4 MiB free).

A setting already in the environment is left as it is; ``RESOTHERM_ALLOCATORS=default`` leaves all three alone.
None changes a value, only where freed memory goes.
"""

from __future__ import annotations

import os

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
THRESHOLD = 4 << 20  # 128 or 256 KiB: the same memory, but trapped_mass's arrays then cost page faults (1.5 -> 3.4 s at 600 s)


def configure() -> None:
    if os.environ.get("RESOTHERM_ALLOCATORS") == "default":
        return
    # read when the libraries' allocators start (at their first allocation): before polars or pyarrow is imported;
    # inherited by the cycle workers' fork server
    os.environ.setdefault("_RJEM_MALLOC_CONF", "dirty_decay_ms:0,muzzy_decay_ms:0")
    os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")
    if "MALLOC_MMAP_THRESHOLD_" in os.environ or "MALLOC_TRIM_THRESHOLD_" in os.environ:
        return  # glibc read them itself
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        libc.mallopt(_M_MMAP_THRESHOLD, THRESHOLD)  # a fixed threshold: no dynamic raising
        libc.mallopt(_M_TRIM_THRESHOLD, THRESHOLD)
    except (OSError, AttributeError):  # not glibc
        pass


def release() -> None:
    """Give back what the allocators hold free now (after a phase that churned through much memory): pyarrow's
    pool, and with it glibc's free pages inside its arenas (``malloc_trim``); a few milliseconds."""
    import pyarrow as pa

    pa.default_memory_pool().release_unused()
    try:
        import ctypes

        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass
