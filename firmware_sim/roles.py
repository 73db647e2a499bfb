"""The node's roles as compositions: where the readings come from, which frames it sends, whether the filter runs
and whether it serves 0x0E5. The thesis' single board; the two-board setup of its section 3.6: the IMU board
(``sensor``) sending its readings, and the STM32G4 (``estimator``) running the filter on them."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Role:
    """One role: ``remote`` readings (the sensor board's frames) or the board's own; the filter runs; the frames
    sent (the readings and the magnetometer's, the angles); 0x0E5 served (the estimator, another product, does
    not: ``--set``/``--config`` configure it)."""

    name: str
    remote: bool
    filters: bool
    sends_readings: bool
    sends_angles: bool
    serves_config: bool


ROLES = {r.name: r for r in (
    Role("board", remote=False, filters=True, sends_readings=True, sends_angles=True, serves_config=True),
    Role("sensor", remote=False, filters=False, sends_readings=True, sends_angles=False, serves_config=True),
    Role("estimator", remote=True, filters=True, sends_readings=False, sends_angles=True, serves_config=False))}


def role(name: str) -> Role:
    """The role of that name; a ValueError names the known ones."""
    if name not in ROLES:
        raise ValueError(f"role {name!r}; known: {', '.join(ROLES)}")
    return ROLES[name]
