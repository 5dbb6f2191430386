"""One writer per store: a lock file beside the store, naming the process that holds it.

Every command that writes a store (``run``, ``measure``, ``fit`` when it saves)
holds the lock ``.<name>.lock`` in the store's folder (:func:`lock_path`) from
before it creates anything until after its last write (for ``run --overwrite``:
after the new store is swapped in).  The lock is taken atomically: its
content (host, pid, start time, command) is written to a private file first,
which is then hard-linked to the lock's name -- the link fails if the name
exists, so exactly one of several processes gets it, and a reader never sees
a half-written lock.  (Where the file system has no hard links, an
``O_CREAT | O_EXCL`` open takes its place.)  A second writer fails at once with
:class:`StoreLocked`: ``STORE is locked by another shera-dask process (host H,
pid P, since T)``.  A lock whose process is gone (same host, no such pid, or
a pid now used by a process that started later) is stale: it is taken over
with a note.  A lock of another host is never judged stale; delete the file
by hand once you are sure that process has ended.  Readers (``fit --no-save``,
``plot``, ``check``, ``xarray.open_zarr``) never look at the lock.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import uuid
import warnings
from datetime import datetime
from pathlib import Path

from .errors import SheraError


class StoreLocked(SheraError):
    """Another shera-dask process holds the store's lock."""

    def __init__(self, message: str, holder: dict | None = None):
        super().__init__(message)
        self.holder = holder or {}


class StoreNotWritable(SheraError, OSError):
    """The store's folder cannot be written (read-only file system, permissions): no lock, no writes."""


def lock_path(store: str | Path) -> Path:
    """The lock file of ``store``: ``.<name>.lock`` beside it."""
    store = Path(store)
    return store.with_name(f".{store.name}.lock")


def _start_ticks(pid: int) -> int | None:
    """Start time of process ``pid`` in clock ticks since boot (Linux ``/proc``), None where unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return int(stat[stat.rindex(")") + 2:].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _alive(holder: dict) -> bool:
    """Whether the holder of a lock may still run (True for another host: it cannot be checked)."""
    if holder.get("host") != socket.gethostname():
        return True
    try:
        pid = int(holder["pid"])
    except (KeyError, TypeError, ValueError):
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        pass
    recorded, now = holder.get("start_ticks"), _start_ticks(pid)
    return recorded is None or now is None or int(recorded) == now


def _read(path: Path) -> dict | None:
    """The content of a lock file; None if there is none; ``{}`` if it cannot be parsed."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    except OSError:
        return {}
    try:
        value = json.loads(text)
    except ValueError:
        return {}
    return value if isinstance(value, dict) else {}


def describe_holder(holder: dict) -> str:
    """``host H, pid P, since T`` of a lock's content."""
    return (f"host {holder.get('host', '?')}, pid {holder.get('pid', '?')}, "
            f"since {holder.get('since', '?')}")


class StoreLock:
    """The write lock of one store; a context manager (:func:`store_lock`).

    Parameters
    ----------
    store : str or Path
        The store (need not exist yet).
    command : str
        What is writing (``run``, ``measure``, ``fit``), recorded in the lock.
    shown : str, optional
        The store's path as the user wrote it, for messages (default ``store``).
    """

    def __init__(self, store: str | Path, command: str, *, shown: str | None = None):
        self.store = Path(store)
        self.path = lock_path(self.store)
        self.shown = str(shown if shown is not None else store)
        self.command = command
        self.token = uuid.uuid4().hex
        self.held = False
        self._made: list[Path] = []

    def _content(self) -> str:
        pid = os.getpid()
        return json.dumps({"host": socket.gethostname(), "pid": pid, "command": self.command,
                           "since": datetime.now().astimezone().isoformat(timespec="seconds"),
                           "start_ticks": _start_ticks(pid), "token": self.token}, sort_keys=True)

    def _make_parents(self) -> None:
        missing = []
        parent = self.path.parent
        while not parent.exists():
            missing.append(parent)
            parent = parent.parent
        for folder in reversed(missing):
            folder.mkdir()
            self._made.append(folder)

    def _not_writable(self, exc: OSError) -> StoreNotWritable:
        return StoreNotWritable(f"cannot write {self.shown}: {exc.strerror or exc} "
                                f"(its folder {str(self.path.parent)!r} takes the lock file {self.path.name})")

    def _create(self, content: str) -> bool:
        """Create the lock file atomically with ``content``; False if it exists."""
        private = self.path.with_name(f"{self.path.name}.{self.token}")
        try:
            private.write_text(content)
        except OSError as exc:
            raise self._not_writable(exc) from None
        try:
            os.link(private, self.path)
            return True
        except FileExistsError:
            return False
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK):
                raise self._not_writable(exc) from None
        finally:
            private.unlink(missing_ok=True)
        try:  # no hard links here: an exclusive create (a reader may see it empty for an instant)
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        except OSError as exc:
            raise self._not_writable(exc) from None
        with os.fdopen(fd, "w") as f:
            f.write(content)
        return True

    def _locked(self, holder: dict) -> StoreLocked:
        return StoreLocked(f"{self.shown} is locked by another shera-dask process ({describe_holder(holder)})",
                           holder)

    def _take_over(self, holder: dict) -> bool:
        """Remove a stale lock whose content is ``holder``; False if the lock changed meanwhile."""
        moved = self.path.with_name(f"{self.path.name}.stale.{self.token}")
        try:
            os.rename(self.path, moved)
        except FileNotFoundError:
            return True  # gone already: try again
        if _read(moved) != holder:  # another process took it over first: give it back
            try:
                os.link(moved, self.path)
            except OSError:
                pass
            moved.unlink(missing_ok=True)
            return False
        moved.unlink(missing_ok=True)
        warnings.warn(f"{self.shown}: took over the lock of shera-dask process {holder.get('pid', '?')} "
                      f"(host {holder.get('host', '?')}, since {holder.get('since', '?')}), which is no longer "
                      "running", UserWarning, stacklevel=4)
        return True

    def acquire(self) -> "StoreLock":
        """Take the lock.

        Raises
        ------
        StoreLocked
            Another live process holds it.
        StoreNotWritable
            The lock file cannot be created (read-only folder or file system).
        """
        try:
            self._make_parents()
        except OSError as exc:
            raise self._not_writable(exc) from None
        content = self._content()
        for _ in range(20):
            if self._create(content):
                self.held = True
                return self
            holder = _read(self.path)
            if holder is None:
                continue  # released meanwhile
            if not holder:
                # unreadable: an exclusive create being written, or a foreign file: never taken over
                raise self._locked(holder)
            if _alive(holder):
                raise self._locked(holder)
            if not self._take_over(holder):
                raise self._locked(_read(self.path) or holder)
        raise self._locked(_read(self.path) or {})

    def release(self) -> None:
        """Remove the lock if this object holds it (and the folders :meth:`acquire` created, if empty)."""
        if self.held:
            current = _read(self.path)
            if current is not None and current.get("token") == self.token:
                self.path.unlink(missing_ok=True)
            self.held = False
        for folder in reversed(self._made):
            try:
                folder.rmdir()
            except OSError:
                break
        self._made = []

    def __enter__(self) -> "StoreLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def store_lock(store: str | Path, command: str, *, shown: str | None = None) -> StoreLock:
    """The write lock of ``store`` as a context manager: ``with store_lock(path, "run"): ...``."""
    return StoreLock(store, command, shown=shown)
