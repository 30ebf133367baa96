"""Sample recordings and the test-cell simulator.

Nothing in ``ingest``, ``stages`` or ``reports`` may import this package (an
import-linter contract in ``pyproject.toml`` checks it): the estimator never sees
the simulator's hidden constants.
"""

from pathlib import Path

SAMPLES_DIR = Path(__file__).resolve().parent / "samples"
