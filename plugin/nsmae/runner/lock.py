"""One run per work dir: ``<work_dir>/.lock``, held with ``flock`` for the run's lifetime.

Two ``train.py`` runs in one work dir would overwrite each other's checkpoints and ``latest.pth`` (both exit 0).
The run that uses a work dir holds an exclusive ``flock`` on ``<work_dir>/.lock`` and writes its pid, host,
start time and command into it; the kernel drops the lock when the process dies, however it dies.

- The lock is held: a second run is refused with a message naming the holder (pid, host, start, command).
- The lock is free but the file names another run: that run is gone (killed, crashed). On this host that is
  certain (a live holder would hold the flock); the lock is taken over and the stale entry reported. On another
  host (a shared file system) the flock may not cross machines, so the holder's heartbeat decides: the running
  run touches the file at every log line (:meth:`WorkDirLock.heartbeat`), and an entry from another host whose
  heartbeat is younger than ``stale_after_s`` is refused (delete the file if you know that run is dead).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

from nsmae.errors import ConfigError

LOCK_NAME = ".lock"


class WorkDirLock:
    """``acquire()`` at the start of a run, ``release()`` at its end (rank 0 only)."""

    def __init__(self, work_dir: str | os.PathLike, stale_after_s: float = 600.0):
        self.path = Path(work_dir) / LOCK_NAME
        self.stale_after_s = float(stale_after_s)
        self.fd: int | None = None

    def _read(self, fd: int) -> dict:
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            text = os.read(fd, 65536).decode("utf-8", "replace").strip()
            return json.loads(text) if text else {}
        except (OSError, ValueError):
            return {"unreadable": True}

    @staticmethod
    def _describe(info: dict) -> str:
        if not info or info.get("unreadable"):
            return "an unknown run (its lock entry is unreadable)"
        return (f"pid {info.get('pid')} on host {info.get('host')}, started {info.get('started')}, command "
                f"{info.get('command')!r}")

    def acquire(self) -> str | None:
        """Take the lock; returns a note on a stale entry that was taken over (None if there was none).

        Raises :class:`~nsmae.errors.ConfigError` when another live run holds the work dir.
        """
        for _ in range(10):  # retry when the file was replaced between open and flock (a holder released it)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                info = self._read(fd)
                os.close(fd)
                raise ConfigError(
                    f"work dir {self.path.parent} is in use by another run ({self._describe(info)}): two runs in "
                    f"one work dir overwrite each other's checkpoints. Wait for it to finish, stop it, or give "
                    f"this run another --work-dir"
                ) from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        else:
            raise ConfigError(f"work dir lock {self.path}: could not take it (the file keeps being replaced)")
        old = self._read(fd)
        host = socket.gethostname()
        note = None
        if old and old.get("pid") != os.getpid():
            age = time.time() - os.fstat(fd).st_mtime
            if old.get("host") not in (None, host) and age < self.stale_after_s:
                os.close(fd)
                raise ConfigError(
                    f"work dir {self.path.parent} is locked by a run on another host ({self._describe(old)}), "
                    f"whose last heartbeat was {age:.0f} s ago. If that run is dead, delete {self.path}; "
                    f"otherwise give this run another --work-dir"
                )
            note = (f"work dir lock {self.path}: taking over the stale entry of {self._describe(old)}, which "
                    f"no longer runs (last heartbeat {age:.0f} s ago)")
        rec = {"pid": os.getpid(), "host": host, "started": time.strftime("%Y-%m-%d %H:%M:%S"),
               "command": " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(rec) + "\n").encode())
        os.fsync(fd)
        self.fd = fd
        return note

    def heartbeat(self) -> None:
        """Touch the lock file (tells runs on other hosts sharing the file system that this one is alive)."""
        if self.fd is not None:
            try:
                os.utime(self.fd)
            except OSError:
                pass

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)  # while still holding the flock: no one can take a dying file
        finally:
            os.close(self.fd)
            self.fd = None
