"""What drives the node from outside, only through its frames (so each piece works against a real board too): the
host side of 0x0E5 (``client``), processor in the loop (``pil``, its result ``pilresult``, and ``plugin_session``: the
session the pytest plugin hands out), the HIL rigs (``rigs``: the stepper, the GPS node), the bus ``recorder``, the
0x0E5 ``flood`` and a test's ``artifacts``. The frontends that use them are :mod:`vimu.tools` (the ``vimu`` command
line and the pytest plugin, :mod:`vimu.tools.pytest_plugin`)."""
