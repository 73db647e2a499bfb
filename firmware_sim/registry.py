"""One registry pattern for what the board builds by name (filters, scenarios): a name, the DBC code where there is
one, and a ``"module:attribute"`` target imported on first use, so that importing a package that holds a registry
stays cheap (``tests/test_cli_lazy.py`` checks what a command imports).

Adding an entry is one line in the package's table, e.g. ``Entry("ride", "ride:Ride")``; the module path is
relative to the registry's package.
"""
from __future__ import annotations

import importlib
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

__all__ = ["Entry", "Registry"]


@dataclass(frozen=True, slots=True)
class Entry:
    """One thing a registry builds: its name, its DBC value (``None`` when the DBC has none) and where it lives."""

    name: str
    #: ``"module:attribute"``, the module relative to the registry's package
    target: str
    code: int | None = None


class Registry:
    """Entries of one kind (``"filter"``, ``"scenario"``) under one package, loaded on first use."""

    def __init__(self, kind: str, package: str, entries: Iterable[Entry]) -> None:
        self.kind = kind
        self.package = package
        given = tuple(entries)
        self._entries = {e.name: e for e in given}
        self._codes = {e.code: e for e in given if e.code is not None}
        if len(self._entries) != len(given) or len(self._codes) != sum(e.code is not None for e in given):
            raise ValueError(f"{kind} registry: a name or a code given twice")

    @property
    def names(self) -> tuple[str, ...]:
        """The names, in the table's order."""
        return tuple(self._entries)

    @property
    def codes(self) -> dict[str, int]:
        """Name -> DBC code, for the entries that have one."""
        return {name: e.code for name, e in self._entries.items() if e.code is not None}

    def entry(self, key: str | int) -> Entry:
        """The entry called ``key`` (a name) or with DBC code ``key`` (an int); ValueError names what is known."""
        table: dict[Any, Entry] = self._codes if isinstance(key, int) and not isinstance(key, bool) else self._entries
        try:
            return table[key]
        except (KeyError, TypeError):
            what = f"{self.kind} code {key}" if table is self._codes else f"{self.kind} {key!r}"
            known = ", ".join(f"{e.code}={e.name}" for e in self._codes.values()) if table is self._codes \
                else ", ".join(self.names)
            raise ValueError(f"unknown {what}; known: {known}") from None

    def load(self, key: str | int) -> Any:
        """The target of :meth:`entry` ``(key)``, importing its module on first use."""
        module, _, attribute = self.entry(key).target.partition(":")
        return getattr(importlib.import_module(f"{self.package}.{module}"), attribute)
