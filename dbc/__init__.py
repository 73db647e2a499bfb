"""The vimu CAN database: ``vimu.dbc`` is the one definition of every frame.

The node, the tools and the tests all load it through :func:`load`, from a checkout or an installed wheel. The
parse (strict) is kept in the user's cache directory (``vimu/dbc``), pickled under a name made of the DBC file's
hash and the cantools and Python versions, so that the next process reads it in a fraction of the parse time (a
command line starts faster); a changed DBC has another hash and is parsed afresh. A cache that cannot be read or
written is parsed around, never an error. Each entry starts with the SHA-256 of its pickle, checked before
unpickling: a cut-short pickle can crash the interpreter outright (a segmentation fault in bitstruct.c's objects,
not an exception), so a damaged entry is never unpickled.
"""
from __future__ import annotations

import hashlib
import os
import sys
import tempfile
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cantools.database.can import Database

PATH: Path = Path(__file__).with_name("vimu.dbc")
#: a cache entry's first bytes: the SHA-256 of the pickle after them (``.checked.pickle``: older vimus' entries,
#: a bare pickle, keep their own names)
_DIGEST = 32


@cache
def load() -> Database:
    """The parsed database (strict: overlapping or out-of-frame signals are an error), loaded once per process;
    cantools is imported on the first call, so that importing this package (and vimu.firmware_sim.frames) costs
    nothing until a frame is needed."""
    return load_file(PATH, cache_dir())


def cache_dir() -> Path:
    """Where the parses are kept: the user's cache directory, vimu/dbc."""
    import platformdirs

    return Path(platformdirs.user_cache_dir("vimu")) / "dbc"  # beside the kernels' (vimu.firmware_sim.kernels)


def load_file(path: Path, cache: Path | None = None) -> Database:
    """The DBC at ``path`` parsed strictly, through the pickled parse in ``cache`` when there is one for this
    very file content (and cantools and Python versions); else parsed and kept there. ``cache=None``: parsed."""
    import pickle

    import cantools
    import cantools.database
    from cantools.database.can import Database

    data = path.read_bytes()
    entry = None
    if cache is not None:
        version = f"cantools{cantools.__version__}-py{sys.version_info[0]}.{sys.version_info[1]}"
        entry = cache / f"{path.stem}-{hashlib.sha256(data).hexdigest()[:24]}-{version}.checked.pickle"
        try:
            blob = entry.read_bytes()
            digest, blob = blob[:_DIGEST], blob[_DIGEST:]
            db = pickle.loads(blob) if hashlib.sha256(blob).digest() == digest else None
            if isinstance(db, Database):
                return db
        # none yet or unreadable (OSError); whole but of another make: what pickle documents (UnpicklingError,
        # EOFError, ImportError and AttributeError for a class that moved, IndexError, ValueError: a protocol)
        except (OSError, pickle.UnpicklingError, EOFError, ImportError, AttributeError, IndexError, ValueError):
            pass
    db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    assert isinstance(db, Database)
    if entry is not None:
        blob = pickle.dumps(db, protocol=pickle.HIGHEST_PROTOCOL)
        _write(entry, hashlib.sha256(blob).digest() + blob)
    return db


def _write(entry: Path, blob: bytes) -> None:
    """``blob`` to ``entry`` atomically (a temporary file beside it, renamed over it: a reader sees all or
    nothing); a cache directory that cannot be written is left alone."""
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=entry.parent, prefix=entry.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(blob)
            os.replace(tmp, entry)
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError:
        pass
