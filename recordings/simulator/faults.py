"""Faults the simulator can inject (``--fault NAME[=VALUE]``, combinable)."""

from __future__ import annotations

from dataclasses import dataclass

FAULTS = {
    # name: (meaning of VALUE, default)
    "truncate": ("where to cut, as a fraction of the file", 0.8),
    "clock-step": ("size of the logger's clock step, s", -2.5),
    "can-gap": ("number of gaps", 3.0),
    "unknown-can-id": ("frames per second of foreign ids", 20.0),
    "spikes": ("spikes per cycle (Poisson mean)", 0.05),
    "misfire": ("share of misfiring cycles (1 = motored throughout)", 0.02),
    "thermocouple-drift": ("drift of the turbine-inlet thermocouple, K/s", 0.05),
    "lambda-fault": ("duration of the lambda sensor fault, fraction of the recording", 0.2),
}
BASELINE_SPIKE_RATE = 0.002  # spikes per cycle in a healthy recording


@dataclass(frozen=True)
class FaultSet:
    values: dict[str, float]

    def __contains__(self, name: str) -> bool:
        return name in self.values

    def value(self, name: str) -> float:
        return self.values[name]

    @property
    def names(self) -> list[str]:
        return sorted(self.values)


def parse_faults(specs: list[str] | tuple[str, ...] | None) -> FaultSet:
    """Parse ``NAME`` or ``NAME=VALUE`` specs; unknown names raise ``ValueError``."""
    values: dict[str, float] = {}
    for spec in specs or ():
        name, _, raw = spec.partition("=")
        name = name.strip()
        if name not in FAULTS:
            raise ValueError(f"unknown fault {name!r}; known: {', '.join(sorted(FAULTS))}")
        try:
            values[name] = float(raw) if raw else FAULTS[name][1]
        except ValueError:
            raise ValueError(f"fault {name}: value {raw!r} is not a number ({FAULTS[name][0]})") from None
    if "misfire" in values and not 0.0 <= values["misfire"] <= 1.0:
        raise ValueError("fault misfire: the share must lie in [0, 1]")
    if "truncate" in values and not 0.05 <= values["truncate"] <= 0.99:
        raise ValueError("fault truncate: the fraction must lie in [0.05, 0.99]")
    return FaultSet(values)
