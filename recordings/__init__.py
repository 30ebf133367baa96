"""Sample recordings and the test-cell simulator.

Nothing in ``ingest``, ``stages`` or ``reports`` may import this package (an
import-linter contract in ``pyproject.toml`` checks it): the estimator never sees
the simulator's hidden constants.
"""

from pathlib import Path

SAMPLES_DIR = Path(__file__).resolve().parent / "samples"
# the samples' engine (cell-A) calibrated on a small EGR-closed campaign: samples.json, regenerate.py
SAMPLES_CALIBRATION = SAMPLES_DIR / "cell-A.calibration.yaml"


def bench_recording(folder: Path) -> Path:
    """The benchmarks' 5,000-cycle recording (4 cylinders, 300 s free test at 2000 rpm, seed 5) in ``folder``,
    simulated on first use: bench/ingest.py, bench/cycles.py and bench/reports.py measure the same file."""
    from .simulator.writer import SimulationOptions, simulate

    path = Path(folder) / "ingest-5000.mcap"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        print("simulating 5,000 cycles x 4 cylinders (300 s at 2000 rpm) ...", flush=True)
        simulate(SimulationOptions(test="free", out=path, duration_s=300.0, seed=5, jobs=2))
    return path
