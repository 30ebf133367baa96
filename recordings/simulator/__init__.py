"""A physics-grounded simulator of the engine test cell.

It writes recordings that follow the test-cell contract (``ingest/contract``) and,
beside them, the ground truth. Entry point: :func:`resotherm.recordings.simulator.writer.simulate`.
"""
