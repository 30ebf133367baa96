"""The unit the reader yields and the cycle workers compute on: a batch of one cylinder's pressure blocks.

Its own module, of numpy only, so that a cycle worker (``runner/parallel.py``) imports no reader: no mcap,
protobuf or jsonschema in the fork server.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PressureBatch:
    """Consecutive pressure blocks of one cylinder with one sample layout (arrays of length n)."""

    cylinder: int
    start_angle_deg: float
    resolution_deg: float
    cycle: np.ndarray  # the file's cycle counter (int64)
    log_time_ns: np.ndarray  # time of samples[0] (int64)
    duration_s: np.ndarray
    pegged: np.ndarray
    samples: np.ndarray  # (n, n_samples) float32, bar, read-only

    def __len__(self) -> int:
        return int(self.cycle.size)

    @property
    def n_samples(self) -> int:
        return int(self.samples.shape[1])

    @property
    def theta_deg(self) -> np.ndarray:
        return self.start_angle_deg + self.resolution_deg * np.arange(self.n_samples)

    @property
    def speed_rpm(self) -> np.ndarray:
        """Mean speed during each block: n = 60 (n_samples * resolution / 360) / duration (the contract)."""
        return 60.0 * (self.n_samples * self.resolution_deg / 360.0) / self.duration_s

    @property
    def mid_time_ns(self) -> np.ndarray:
        """Each block's mean time: where CAN signals are sampled for it."""
        return self.log_time_ns + np.round(self.duration_s * 0.5e9).astype(np.int64)
