"""Where a PIL test's assert helpers put what they write and measure (``vimu.hil.pilresult``): the pytest plugin gives
each test its own :class:`Artifacts` (files in its ``tmp_path``, figures as its JUnit properties) through
:data:`CURRENT`; outside the plugin a failure writes to a new temporary directory. Standard library only: the
plugin imports this for every test of any project."""
from __future__ import annotations

import contextvars
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable


def _temporary() -> Path:
    return Path(tempfile.mkdtemp(prefix="vimu-pil-"))


@dataclass
class Artifacts:
    """``directory()`` gives the directory (asked once, on the first file: a passing test makes none), ``files`` the
    files written, ``properties`` the figures as (name, value) pairs (the plugin passes the test's
    ``user_properties``: JUnit XML writes them)."""

    directory: Callable[[], Path] = _temporary
    files: list[Path] = field(default_factory=list)
    properties: list[tuple[str, object]] = field(default_factory=list)
    _folder: Path | None = None

    def base(self, stem: str) -> Path:
        """A new base path in the directory, ``stem`` (then ``stem-2``, ...) with no file of that name yet: the
        caller adds the suffixes (``.csv``, ``.png``)."""
        if self._folder is None:
            self._folder = Path(self.directory())
            self._folder.mkdir(parents=True, exist_ok=True)
        name, k = stem, 1
        while any(self._folder.glob(f"{name}.*")):
            k += 1
            name = f"{stem}-{k}"
        return self._folder / name


#: the artifacts of the test running now (None: outside the plugin, each failure gets a temporary directory)
CURRENT: contextvars.ContextVar[Artifacts | None] = contextvars.ContextVar("vimu_artifacts", default=None)


def current() -> Artifacts:
    """The running test's artifacts, or a fresh set that writes to a new temporary directory."""
    return CURRENT.get() or Artifacts()
