"""Non-volatile memory of the board, emulated as a file.

The file is JSON: ``{"format": 1, "crc32": ..., "config": {...}}`` where the CRC-32 covers the canonical bytes of
``config``. A save writes a temporary file in the same directory, fsyncs it, renames it over the old one and fsyncs
the directory, so a kill at any moment leaves either the old or the new image, never a mix.

At load: a missing file gives the defaults; a corrupt one (unreadable JSON, wrong format, CRC mismatch, a value out
of range) gives the defaults, a clear log line, and the corrupt file moved aside as ``<name>.corrupt-<time>``, so
the next save never silently overwrites the only copy.

One node, one EEPROM: the default file is named after the node's identity, the bus it is on (interface and channel)
and an optional node ID (``default_path``), so that nodes on different buses, or with different IDs on one bus,
never share a store. A running node holds an exclusive lock on its store (``acquire``: ``flock`` on
``<name>.lock``, which records the holder's PID): a second process on the same store is refused.
"""
from __future__ import annotations

import fcntl
import json
import logging
import os
import re
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

from firmware_sim.config import Config
from firmware_sim.errors import ConfigError, StoreError, StoreLockedError

FORMAT_VERSION = 1
log = logging.getLogger("vimu.store")


def write_atomically(path: Path, blob: bytes, mode: int | None = None) -> None:
    """Replace ``path`` with ``blob`` so that a crash at any moment leaves the old file or the new one, never a mix
    nor an empty file: a temporary file in the same directory, fsync, rename over, fsync the directory. ``mode``:
    the new file's permissions (default: the umask's, not the temporary file's 0600). Raises OSError."""
    directory = path.parent
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        if mode is None:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(blob)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    dfd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def data_dir() -> Path:
    import platformdirs

    return Path(platformdirs.user_data_dir("vimu", appauthor=False))


def _safe(part: object) -> str:
    """A file-name-safe form of an interface, channel or node ID (``239.74.163.2`` stays, ``/dev/x`` -> ``_dev_x``)."""
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", str(part)).strip("_") or "_"


def default_path(interface: str | None = None, channel: object = None, node_id: str | None = None) -> Path:
    """The node's own store in the user's data directory: ``eeprom-<interface>-<channel>[-<node id>].json``
    (``eeprom.json`` with no identity at all)."""
    if interface is None:
        return data_dir() / "eeprom.json"
    name = f"eeprom-{_safe(interface)}-{_safe(channel)}" + (f"-{_safe(node_id)}" if node_id else "")
    return data_dir() / f"{name}.json"


@dataclass
class LoadResult:
    config: Config
    status: str  # "ok", "missing" or "corrupt"
    message: str = ""
    kept_aside: Path | None = None


class NvStore:
    """The EEPROM image in a file."""

    def __init__(self, path: str | os.PathLike[str] | None = None) -> None:
        self.path = Path(path) if path is not None else default_path()
        self._lock_fd: int | None = None

    # --- one process per store -------------------------------------------------------------------------------
    @property
    def lock_path(self) -> Path:
        return self.path.with_name(self.path.name + ".lock")

    def acquire(self) -> None:
        """Take the store for this process (exclusive ``flock`` on ``<name>.lock``, released when the process ends
        or on ``release``). Raises StoreLockedError when another process holds it. Where no lock file can be
        created (a read-only directory) the node runs unlocked, with an error in the log: it cannot save there
        anyway, and its Save answers StoreFailed."""
        if self._lock_fd is not None:
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:  # a read-only place: no lock, and no Save either (it answers StoreFailed)
            log.error("cannot lock the configuration store %s (%s): running on it without the lock; a Save will "
                      "fail", self.path, exc.strerror or exc)
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = ""
            try:
                pid = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
                holder = f" (pid {pid})" if pid.isdigit() else ""
            finally:
                os.close(fd)
            raise StoreLockedError(f"the configuration store {self.path} is in use by another node{holder}; give "
                                   f"this one its own with --node-id NAME or --config-store PATH") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd = fd
        self._remove_stale_temporaries()

    def _remove_stale_temporaries(self) -> None:
        """Delete the temporary files of saves cut short (a node killed inside ``write_atomically``, before its
        rename): with the lock held no other process writes this store, and the image itself is whole either way.
        Without this, every kill -9 in the middle of a Save would leave one more file beside the store."""
        prefix, suffix = f".{self.path.name}.", ".tmp"
        try:
            names = os.listdir(self.path.parent)
        except OSError:
            return
        for name in names:
            if name.startswith(prefix) and name.endswith(suffix):
                try:
                    (self.path.parent / name).unlink()
                except OSError as exc:
                    log.warning("cannot remove the stale temporary file %s: %s", name, exc)
                else:
                    log.info("removed %s, the temporary file of a save cut short", name)

    def release(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor drops the flock
            self._lock_fd = None

    def load(self) -> LoadResult:
        try:
            blob = self.path.read_bytes()
        except FileNotFoundError:
            return LoadResult(Config(), "missing", f"no configuration store at {self.path}: defaults")
        except OSError as exc:
            return LoadResult(Config(), "corrupt", f"cannot read {self.path}: {exc}; defaults")
        try:
            cfg = self._parse(blob)
        except (ValueError, ConfigError) as exc:
            aside = self._keep_aside()
            msg = f"configuration store {self.path} is corrupt ({exc}); defaults loaded"
            if aside is not None:
                msg += f", the corrupt file kept as {aside}"
            log.error(msg)
            return LoadResult(Config(), "corrupt", msg, aside)
        return LoadResult(cfg.persisted(), "ok", f"configuration loaded from {self.path}")

    @staticmethod
    def _parse(blob: bytes) -> Config:
        try:
            doc = json.loads(blob.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"not a store image: {exc}") from exc
        if not isinstance(doc, dict) or "config" not in doc or "crc32" not in doc:
            raise ValueError("not a store image: missing fields")
        if doc.get("format") != FORMAT_VERSION:
            raise ValueError(f"unknown format version {doc.get('format')!r}")
        body = json.dumps(doc["config"], sort_keys=True, separators=(",", ":")).encode()
        if zlib.crc32(body) != doc["crc32"]:
            raise ValueError("CRC mismatch")
        return Config.from_dict(doc["config"])

    def _keep_aside(self) -> Path | None:
        stamp = time.strftime("%Y%m%dT%H%M%S")
        for n in range(1000):
            aside = self.path.with_name(f"{self.path.name}.corrupt-{stamp}" + (f"-{n}" if n else ""))
            if not aside.exists():
                try:
                    os.replace(self.path, aside)
                except OSError as exc:
                    log.error("cannot move the corrupt store aside: %s", exc)
                    return None
                return aside
        return None

    def save(self, config: Config) -> None:
        """Atomically replace the image. Raises StoreError; the old image is then still intact."""
        body = config.persisted().to_dict()
        crc = zlib.crc32(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())
        blob = json.dumps({"format": FORMAT_VERSION, "crc32": crc, "config": body}, indent=1).encode()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_atomically(self.path, blob)
        except OSError as exc:
            raise StoreError(f"cannot save the configuration to {self.path}: {exc}") from exc
