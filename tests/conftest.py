"""The suite's process-wide setup."""
from __future__ import annotations

import signal

import pytest


def pytest_configure(config: pytest.Config) -> None:
    """A suite started in the background (``make test &``, a CI runner's job) inherits SIGINT ignored, and so would
    every program it starts: the tests that press Ctrl-C on a node, a monitor or a PIL session need it delivered.
    A handler of this process's own is reset to the default in each program it executes."""
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
