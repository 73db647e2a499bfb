"""The vimu CAN database: ``vimu.dbc`` is the one definition of every frame.

The node, the tools and the tests all load it through :func:`load`, from a checkout or an installed wheel.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cantools.database
from cantools.database.can import Database

PATH: Path = Path(__file__).with_name("vimu.dbc")


@lru_cache(maxsize=None)
def load() -> Database:
    """The parsed database (strict: overlapping or out-of-frame signals are an error), loaded once."""
    db = cantools.database.load_file(str(PATH), database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db
