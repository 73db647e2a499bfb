"""Non-volatile memory of the board, emulated as a file.

The file is JSON: ``{"format": 2, "build": "dspic33ep", "crc32": ..., "config": {...}}`` where the CRC-32 covers
the canonical bytes of ``build`` and ``config`` (format 1, before the build was recorded, has no ``build``: the host
build's, and its CRC covers ``config`` alone). A save writes a temporary file in the same directory, fsyncs it,
renames it over the old one and fsyncs the directory, so a kill at any moment leaves either the old or the new
image, never a mix.

At load: a missing file gives the defaults; a corrupt one (unreadable JSON, wrong format, CRC mismatch, a value out
of range) gives the defaults, a clear log line, and the corrupt file moved aside as ``<name>.corrupt-<time>``, so
the next save never silently overwrites the only copy.

One node, one EEPROM: the default file is named after the node's identity, the bus it is on (interface and channel)
and an optional node ID (``default_path``), so that nodes on different buses, or with different IDs on one bus,
never share a store; an MCU build's file also carries the build (``...@dspic33ep.json``), so that a host
configuration and a dsPIC configuration of one bus never meet. The image records the build that wrote it: a node of
another build (a store given with ``--config-store``) boots on its own build's defaults, as a board reflashed with
another firmware checks its EEPROM's signature, and its Save keeps the other build's image aside first
(``<name>.<build>-<time>``).
A running node holds an exclusive lock on its store (``acquire``: ``flock`` on ``<name>.lock``, which records the
holder's PID): a second process on the same store is refused.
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
from typing import Any

from vimu.firmware_sim.config import Config
from vimu.firmware_sim.errors import ConfigError, StoreError, StoreLockedError

FORMAT_VERSION = 2
#: the format before the image recorded its build (read as the host build's)
FORMAT_V1 = 1
#: the build of a store image that does not say
HOST_BUILD = "host"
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


def default_path(interface: str | None = None, channel: object = None, node_id: str | None = None,
                 build: str = HOST_BUILD) -> Path:
    """The node's own store in the user's data directory: ``eeprom-<interface>-<channel>[-<node id>][@<build>].json``
    (``eeprom.json`` with no identity at all). The host build's name has no ``@<build>`` (the name of the stores
    written before builds had stores of their own); ``@`` appears in no other part, so no node ID looks like a
    build."""
    tag = "" if build == HOST_BUILD else f"@{_safe(build)}"
    if interface is None:
        return data_dir() / f"eeprom{tag}.json"
    name = f"eeprom-{_safe(interface)}-{_safe(channel)}" + (f"-{_safe(node_id)}" if node_id else "")
    return data_dir() / f"{name}{tag}.json"


@dataclass
class LoadResult:
    """The outcome of reading the store at boot: the configuration to run, and why it is the default when the
    image was missing, corrupt or another build's (a corrupt one is kept aside)."""

    config: Config
    status: str  # "ok", "missing", "corrupt" or "other-build" (an image of another firmware build: not loaded)
    message: str = ""
    kept_aside: Path | None = None
    #: the build that wrote the image (None: no readable image)
    build: str | None = None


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

    def load(self, build: str | None = None) -> LoadResult:
        """The image; ``build``: the firmware build reading it, which loads no other build's image (status
        ``other-build``: defaults, the file left as it is). None: any build's (a tool reading the file)."""
        try:
            blob = self.path.read_bytes()
        except FileNotFoundError:
            return LoadResult(Config(), "missing", f"no configuration store at {self.path}: defaults")
        except OSError as exc:
            return LoadResult(Config(), "corrupt", f"cannot read {self.path}: {exc}; defaults")
        try:
            written_by, cfg = self._parse(blob)
        except (ValueError, ConfigError) as exc:
            aside = self._keep_aside("corrupt")
            msg = f"configuration store {self.path} is corrupt ({exc}); defaults loaded"
            if aside is not None:
                msg += f", the corrupt file kept as {aside}"
            log.error(msg)
            return LoadResult(Config(), "corrupt", msg, aside)
        if build is not None and written_by != build:
            return LoadResult(Config(), "other-build", f"configuration store {self.path} holds the {written_by} "
                              f"build's configuration, not the {build} build's: its defaults (the file is kept; a "
                              f"Save keeps it aside)", build=written_by)
        return LoadResult(cfg.persisted(), "ok", f"configuration loaded from {self.path}", build=written_by)

    @classmethod
    def _parse(cls, blob: bytes) -> tuple[str, Config]:
        """The image's build and configuration; raises ValueError or ConfigError."""
        build, doc = cls._checked(blob)
        return build, Config.from_dict(doc["config"])

    @staticmethod
    def _checked(blob: bytes) -> tuple[str, dict[str, Any]]:
        """The image's build and document, its format and CRC checked (not its values); raises ValueError."""
        try:
            doc = json.loads(blob.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"not a store image: {exc}") from exc
        if not isinstance(doc, dict) or "config" not in doc or "crc32" not in doc:
            raise ValueError("not a store image: missing fields")
        if doc.get("format") == FORMAT_V1:
            build, covered = HOST_BUILD, doc["config"]
        elif doc.get("format") == FORMAT_VERSION:
            named = doc.get("build")
            if not isinstance(named, str) or not named:
                raise ValueError("not a store image: no build")
            build = named
            covered = {"build": build, "config": doc["config"]}
        else:
            raise ValueError(f"unknown format version {doc.get('format')!r}")
        if zlib.crc32(_canonical(covered)) != doc["crc32"]:
            raise ValueError("CRC mismatch")
        return build, doc

    def _copy_other_build_aside(self, build: str) -> None:
        """Before ``build`` saves over an image of another build: a copy of that image beside the store (the store
        itself stays until the new image replaces it). Raises OSError."""
        try:
            old = self.path.read_bytes()
            other = self._checked(old)[0]
        except (OSError, ValueError):
            return  # no file, or no readable image (a corrupt one was moved aside at load)
        if other == build:
            return
        aside = self._aside_name(other)
        if aside is None:
            raise OSError(f"no free name to keep the {other} build's image aside")
        write_atomically(aside, old)
        log.info("the %s build's configuration kept as %s (this store now holds the %s build's)", other, aside,
                 build)

    def _aside_name(self, why: str) -> Path | None:
        """A free name ``<name>.<why>-<time>[-n]`` beside the store (None: a thousand taken)."""
        stamp = time.strftime("%Y%m%dT%H%M%S")
        for n in range(1000):
            aside = self.path.with_name(f"{self.path.name}.{_safe(why)}-{stamp}" + (f"-{n}" if n else ""))
            if not aside.exists():
                return aside
        return None

    def _keep_aside(self, why: str) -> Path | None:
        """Move the (corrupt) file aside; the path of its new name, or None when it could not be moved."""
        aside = self._aside_name(why)
        if aside is None:
            return None
        try:
            os.replace(self.path, aside)
        except OSError as exc:
            log.error("cannot move the %s store aside: %s", why, exc)
            return None
        return aside

    def save(self, config: Config, build: str = HOST_BUILD) -> None:
        """Atomically replace the image with ``config`` of the firmware ``build``; an image of another build is kept
        aside first (``<name>.<its build>-<time>``), never overwritten. Raises StoreError; the old image is then
        still intact."""
        body = config.persisted().to_dict()
        crc = zlib.crc32(_canonical({"build": build, "config": body}))
        blob = json.dumps({"format": FORMAT_VERSION, "build": build, "crc32": crc, "config": body},
                          indent=1).encode()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._copy_other_build_aside(build)
            write_atomically(self.path, blob)
        except OSError as exc:
            raise StoreError(f"cannot save the configuration to {self.path}: {exc}") from exc


def _canonical(value: object) -> bytes:
    """The bytes a CRC covers: JSON, sorted keys, no spaces."""
    return json.dumps(value, sort_keys=True, separators=(",", ":")).encode()
