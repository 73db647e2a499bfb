"""The PIL session the pytest plugin's ``vimu_pil`` hands out: a :class:`~vimu.hil.pil.PilSession` that leaves the node
on the filter it found and, given a tolerance, fails the test beyond it (as ``vimu pil --tolerance`` exits 1)."""
from __future__ import annotations

from typing import Any

from vimu.firmware_sim import filters
from vimu.firmware_sim.errors import ProtocolError
from vimu.hil.pil import PilResult, PilSession


class PluginSession(PilSession):
    """``check``: whether :meth:`run` raises AssertionError (one line: :meth:`PilSession.verdict`) when the node
    deviates from the model beyond :attr:`tolerance`; set when the test gave a tolerance."""

    def __init__(self, *args: Any, check: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.check = check
        #: the result of the last run (also when it failed the tolerance)
        self.result: PilResult | None = None

    def run(self, *args: Any, **kwargs: Any) -> PilResult:
        """:meth:`PilSession.run`; a session that set another filter than the node's puts the node's back after
        it (best effort, as the return to normal mode)."""
        found = self._node_filter() if self.filter_name is not None else None
        try:
            self.result = super().run(*args, **kwargs)
        finally:
            if found is not None and found != self.filter_name:
                self._set_filter(found)
        problem = self.verdict(self.result) if self.check else None
        if problem is not None:
            raise AssertionError(f"vimu_pil: {problem}")
        return self.result

    def _node_filter(self) -> str | None:
        try:
            return filters.NAMES.get(int(self.client.get_raw("filter")))
        except ProtocolError:
            return None  # no node: run() says so

    def _set_filter(self, name: str) -> None:
        try:
            self.client.set("filter", name)
        except ProtocolError:
            pass
