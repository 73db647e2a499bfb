"""vimu's emulated firmware: the BMI160 + dsPIC33 IMU board, cycle by cycle.

Layers, bottom to top: ``errors``, ``units``, ``samples``, ``frames`` and ``params`` (the DBC and the parameter
table); ``sensors``, ``filters`` (their compiled steps in ``kernels``), ``scenarios``, ``faults``,
``config``/``configfile``/``store`` and ``protocol`` (0x0E5); ``clock``, ``mcu`` and ``scheduler``; ``node`` (the
board); its CAN port: ``bus`` (which bus), ``link`` (reopened when it goes), ``presence`` (another node on its
IDs?); and ``assembly``: the board put together from plain options. No command line here: ``vimu run``
(:mod:`vimu.tools.run`) parses the options and starts it.
"""
__version__ = "0.1.0"
FIRMWARE_VERSION = (0, 1, 0)
HARDWARE_REVISION = 1
PROTOCOL_VERSION = 1
