"""resotherm: exhaust temperature from in-cylinder pressure resonance, over test-cell MCAP recordings."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("resotherm")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+source"
