"""Motion sources: ``Scenario.sample(t) -> Truth`` feeds the sensor models."""
from __future__ import annotations

from firmware_sim.scenarios.base import Scenario, Truth

__all__ = ["Scenario", "Truth", "NAMES", "make"]

NAMES = ("static", "sine")


def make(name: str, seed: int = 0) -> Scenario:
    """The scenario called ``name`` (see NAMES), seeded."""
    if name == "static":
        from firmware_sim.scenarios.static import Static

        return Static(seed=seed)
    if name == "sine":
        from firmware_sim.scenarios.sine import Sine

        return Sine(seed=seed)
    raise ValueError(f"unknown scenario {name!r}; known: {', '.join(NAMES)}")
