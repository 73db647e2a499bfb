"""vimu's emulated firmware: the BMI160 + dsPIC33 IMU board, cycle by cycle.

Layers, bottom to top: ``errors``, ``units``, ``frames`` and ``params`` (the DBC and the parameter table);
``sensors``, ``filters``, ``scenarios``, ``config``/``store`` and ``protocol``; ``clock`` and ``scheduler``;
``node`` (the board); ``bus`` and ``app`` (how it is started).
"""
__version__ = "0.1.0"
FIRMWARE_VERSION = (0, 1, 0)
HARDWARE_REVISION = 1
PROTOCOL_VERSION = 1
