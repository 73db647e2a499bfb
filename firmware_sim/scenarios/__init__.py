"""Motion sources: ``Scenario.sample(t) -> Truth`` feeds the sensor models.

``make(name, seed, **options)`` builds one by name (NAMES); the recorded replay is
``vimu.firmware_sim.scenarios.telemetry.Telemetry(path)``. The scenarios are one registry
(:mod:`vimu.firmware_sim.registry`, ``SCENARIOS``: name and ``"module:Class"``, imported on first use): adding a
scenario is one module (a :class:`Scenario` taking ``seed=`` and its options) plus one line in ``SCENARIOS``.
"""
from __future__ import annotations

from vimu.firmware_sim.registry import Entry, Registry
from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios.base import Scenario

__all__ = ["Scenario", "Truth", "NAMES", "SCENARIOS", "make"]

SCENARIOS = Registry("scenario", __name__, (
    Entry("static", "static:Static"),
    Entry("sine", "sine:Sine"),
    Entry("ride", "ride:Ride"),
    Entry("stepper", "stepper:Stepper"),
    Entry("thermal", "thermal:Thermal"),
    Entry("magcal", "magcal:Magcal"),
))
NAMES = SCENARIOS.names


def make(name: str, seed: int = 0, **options: object) -> Scenario:
    """The scenario called ``name`` (see NAMES), seeded; ``options`` go to its constructor. ValueError for an
    unknown name."""
    if not isinstance(name, str):
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(NAMES)}")
    scenario: Scenario = SCENARIOS.load(name)(seed=seed, **options)
    return scenario
