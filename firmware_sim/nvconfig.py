"""The configuration the board boots with: the non-volatile store's image when it is this build's and intact, else
the build's defaults (the parameter table's, with the MCU build's own: the dsPIC builds run the thesis' 6-state
filters with the complementary filter as backup); and what the last boot found (IMU_Status.ErrStoreCorrupt)."""
from __future__ import annotations

import logging

from vimu.firmware_sim.config import Config
from vimu.firmware_sim.errors import StoreError
from vimu.firmware_sim.mcu import Mcu
from vimu.firmware_sim.store import NvStore

log = logging.getLogger("vimu.node")


class StoredConfig:
    """The store of one firmware build (``store`` None: a node without one)."""

    def __init__(self, store: NvStore | None, mcu: Mcu) -> None:
        self.store, self.mcu = store, mcu
        #: what the last boot found: ok, missing, corrupt, other-build (not loaded), none (no store); the image's build
        self.status = "none"
        self.build: str | None = None
        #: the last save failed (IMU_Status.ErrStoreWrite)
        self.write_failed = False

    def defaults(self) -> Config:
        return self.mcu.config()

    def load(self, quiet: bool) -> Config:
        """The configuration to boot with; ``quiet``: at power-on (``vimu run``'s start line says what it found)."""
        if self.store is None:
            self.status, self.build = "none", None
            return self.defaults()
        result = self.store.load(build=self.mcu.name)
        self.status, self.build = result.status, result.build
        if result.status == "corrupt":
            log.error("%s", result.message)
        elif not quiet:
            log.info("%s", result.message)
        return result.config if result.status == "ok" else self.defaults()

    def save(self, config: Config) -> None:
        """``config`` into the store; StoreError (and ``write_failed``) when it cannot be."""
        self.write_failed = True
        if self.store is None:
            raise StoreError("this node runs without a non-volatile store")
        self.store.save(config, build=self.mcu.name)
        self.write_failed = False
