"""A lock file that keeps two tehor processes off one workspace; stale locks of dead processes are detected."""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

from stages.base import UsageError

LOCK_NAME = ".tehor.lock"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class WorkspaceLock:
    """``with WorkspaceLock(ws):`` — refuses (UsageError) when another live process holds it.

    Re-entrant within one process (nested stages in ``tehor run`` share the lock).
    ``stale_reports`` collects one line per stale lock that was taken over.
    """

    _held: dict[Path, int] = {}

    def __init__(self, ws: Path, command: str = ""):
        self.ws = Path(ws).resolve()
        self.path = self.ws / LOCK_NAME
        self.command = command or " ".join(sys.argv)
        self.stale_report: str | None = None

    def _info(self) -> dict | None:
        try:
            return json.loads(self.path.read_text())
        except (OSError, ValueError):
            return None

    def acquire(self) -> None:
        if self.ws in self._held:
            self._held[self.ws] += 1
            return
        payload = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": time.time(), "command": self.command})
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                info = self._info()
                if info is None:  # being written right now, or garbage
                    time.sleep(0.05)
                    info = self._info()
                pid = int(info.get("pid", -1)) if info else -1
                same_host = not info or info.get("host") == socket.gethostname()
                if info and same_host and pid > 0 and not _alive(pid):
                    self.stale_report = f"removed a stale lock left by dead process {pid} ({info.get('command', '?')})"
                    self.path.unlink(missing_ok=True)
                    continue
                if info is None:
                    self.stale_report = f"removed an unreadable lock file {self.path}"
                    self.path.unlink(missing_ok=True)
                    continue
                since = time.strftime("%H:%M:%S", time.localtime(float(info.get("since", 0))))
                raise UsageError(
                    f"workspace {self.ws} is in use by process {pid} on {info.get('host')} since {since} "
                    f"(`{info.get('command', '?')}`); wait for it, or delete {self.path} if that process is gone"
                )
            else:
                with os.fdopen(fd, "w") as f:
                    f.write(payload)
                self._held[self.ws] = 1
                return
        raise UsageError(f"could not take the lock {self.path}; delete it if no tehor process is running")

    def release(self) -> None:
        n = self._held.get(self.ws, 0)
        if n > 1:
            self._held[self.ws] = n - 1
            return
        self._held.pop(self.ws, None)
        info = self._info()
        if info and int(info.get("pid", -1)) == os.getpid():
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> "WorkspaceLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
