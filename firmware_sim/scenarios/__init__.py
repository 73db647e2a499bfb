"""Motion sources: ``Scenario.sample(t) -> Truth`` feeds the sensor models.

``make(name, seed, **options)`` builds one by name (NAMES); the recorded replay is
``vimu.firmware_sim.scenarios.telemetry.Telemetry(path)``.
"""
from __future__ import annotations

import importlib

from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios.base import Scenario

__all__ = ["Scenario", "Truth", "NAMES", "make"]

#: name -> (module, class), imported on first use
_CLASSES = {
    "static": ("static", "Static"),
    "sine": ("sine", "Sine"),
    "ride": ("ride", "Ride"),
    "stepper": ("stepper", "Stepper"),
    "thermal": ("thermal", "Thermal"),
    "magcal": ("magcal", "Magcal"),
}
NAMES = tuple(_CLASSES)


def make(name: str, seed: int = 0, **options: object) -> Scenario:
    """The scenario called ``name`` (see NAMES), seeded; ``options`` go to its constructor."""
    try:
        module, cls = _CLASSES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(NAMES)}") from None
    scenario: Scenario = getattr(importlib.import_module(f"vimu.firmware_sim.scenarios.{module}"), cls)(seed=seed, **options)
    return scenario
