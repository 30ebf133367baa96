"""Pipeline stages: pure functions on numpy arrays and polars tables (SI units)."""
