"""``vimu run``: the virtual IMU node on a bus (same as ``python -m vimu.firmware_sim``)."""
from __future__ import annotations

import argparse

from vimu.firmware_sim import app


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the virtual IMU node", description=__doc__)
    app.add_arguments(p)
    p.set_defaults(func=app.run)
