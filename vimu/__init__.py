"""vimu: the virtual IMU node of the 2021 lean-angle thesis, on CAN.

One name in site-packages; the rooms are its subpackages, each a folder at the top of the checkout:

* :mod:`vimu.firmware_sim`: the board (its loop, sensors, filters, configuration on 0x0E5, store);
* :mod:`vimu.dbc`: the one definition of every frame (``dbc/vimu.dbc``, through cantools);
* :mod:`vimu.analysis`: host-side analysis (calibration fits, observability, simulation, telemetry import, reports);
* :mod:`vimu.hil`: model/software/processor/hardware in the loop over CAN and the pytest plugin;
* :mod:`vimu.tools`: the ``vimu`` command line (``python -m vimu``).

An installed wheel holds them as real subfolders (``pyproject.toml`` maps each folder to its name). In a checkout the
folders sit beside this one, so this package also looks there: the tree runs as it is, from its root, without an
install (the VM's SocketCAN suite does), and a second checkout runs its own code, not the installed one's.
"""
from __future__ import annotations

from pathlib import Path

_CHECKOUT = Path(__file__).resolve().parent.parent
if (_CHECKOUT / "pyproject.toml").is_file() and (_CHECKOUT / "firmware_sim" / "__init__.py").is_file():
    __path__.append(str(_CHECKOUT))  # noqa: F821 (a package's module search path)

from vimu.firmware_sim import __version__  # noqa: E402 (found through the path above in a checkout)

__all__ = ["__version__"]
