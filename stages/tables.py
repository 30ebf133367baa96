"""Small helpers shared by the table stages."""

from __future__ import annotations

import numpy as np
import polars as pl


def array_column(series: pl.Series) -> np.ndarray:
    """A fixed-width array column as an (n, k) float64 matrix, NaN rows where it is null.

    Goes through ``to_numpy`` (no Python lists: a test hour has millions of values)."""
    if series.null_count() == 0:
        return np.asarray(series.to_numpy(), dtype=np.float64)
    width = series.dtype.size if isinstance(series.dtype, pl.Array) else max(len(v) for v in series.drop_nulls())
    filled = series.fill_null(pl.Series([[np.nan] * width], dtype=series.dtype))
    return np.asarray(filled.to_numpy(), dtype=np.float64)
