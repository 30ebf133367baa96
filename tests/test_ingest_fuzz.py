"""Mutated recordings: ingest reads them or raises its own error with a message, never anything else."""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mcap_factory as mf
from resotherm.ingest.errors import IngestError
from resotherm.ingest.recording import Recording


def _small_recordings(tmp):
    rng = np.random.default_rng(1)
    pressure = [(mf.T0_NS + i * 60_000_000, mf.pressure_payload(1 + i % 4, i // 4, rng.normal(size=64) + 1.0,
                                                               resolution_deg=720.0 / 64)) for i in range(12)]
    can = [(mf.T0_NS + i * 10_000_000, mf.can_payload(0, 0x100, bytes(8))) for i in range(20)]
    auto = [(mf.T0_NS + 1, {"point_id": "P", "event": "start", "kind": "nominal"}),
            (mf.T0_NS + 2, {"point_id": "P", "event": "end", "kind": "nominal"})]
    from resotherm.ingest import contract

    files = []
    for i, opts in enumerate([dict(compression="none"), dict(compression="zstd"), dict(compression="lz4", summary=False),
                              dict(chunked=False)]):
        path = mf.write(tmp / f"f{i}.mcap", pressure, can, auto, attach_dbc=contract.dbc_text().encode(), chunk_size=2048,
                        **opts)
        files.append(path.read_bytes())
    return files


@functools.cache
def originals() -> tuple[bytes, ...]:
    with tempfile.TemporaryDirectory() as tmp:
        return tuple(_small_recordings(Path(tmp)))


mutation = st.one_of(
    st.tuples(st.just("flip"), st.lists(st.tuples(st.floats(0, 1), st.integers(1, 255)), min_size=1, max_size=8)),
    st.tuples(st.just("cut"), st.floats(0, 1)),
    st.tuples(st.just("insert"), st.tuples(st.floats(0, 1), st.binary(min_size=1, max_size=64))),
    st.tuples(st.just("repeat"), st.tuples(st.floats(0, 1), st.floats(0, 1))),
)


def mutate(data: bytes, m) -> bytes:
    kind, arg = m
    b = bytearray(data)
    if kind == "flip":
        for where, mask in arg:
            if not b:
                break
            i = int(where * (len(b) - 1))
            b[i] ^= mask
    elif kind == "cut":
        b = b[: int(arg * len(b))]
    elif kind == "insert":
        where, blob = arg
        i = int(where * len(b))
        b[i:i] = blob
    else:
        a, z = sorted(int(x * len(b)) for x in arg)
        b[z:z] = b[a:z]
    return bytes(b)


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.integers(0, 3), mutations=st.lists(mutation, min_size=1, max_size=3))
def test_mutated_recordings_read_or_raise_the_projects_error(tmp_path, which, mutations):
    data = originals()[which]
    for m in mutations:
        data = mutate(data, m)
    path = tmp_path / "m.mcap"
    path.write_bytes(data)
    rec = Recording(path)
    try:
        for batch in rec.stream():
            assert batch.samples.ndim == 2
        rec.can_tables()
        rec.automation_windows()
    except IngestError as err:
        assert str(path) in str(err) and err.what
