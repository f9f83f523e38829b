"""Who may change an index, and who reads it: the writer lock, and the servers' leases on versions.

The writer lock
---------------
Every command that changes a versioned index (build into it, add, remove, calibrate, rollback, prune,
ingest) holds ``<root>/writer.lock`` from before it reads the current version until after it has switched
CURRENT, so two writers can never interleave: the second is refused at once with what holds the lock, or
waits for it (``wait_s``).

The lock is a file created by ``link(2)`` from a fully written temporary file: atomic on a local disk and
on shared file systems that several machines mount (NFSv3/v4, CephFS, EFS, Azure Files NFS), where an
``O_EXCL`` create or ``flock`` is not reliable everywhere. It names its holder (operation, host, pid and
the process's start time, since when, a random token) and is a lease: the holder touches it every
``lease_s / 4`` seconds from a background thread. A lock is taken over only when its holder is gone:

- on the same host: its pid is not running, or runs another process (a different start time);
- on any host: it has not been touched for ``lease_s`` seconds (the holder crashed or its machine did).

Across machines the lease relies on clocks within a small part of ``lease_s`` of each other (NTP), and on
the file system returning fresh attributes when a file is opened (NFS's close-to-open consistency: the
lock is always opened before its age is read). Breaking a stale lock is itself serialised by a second
lock file (``writer.lock.break``), and the holder's token is checked again before anything is removed.
A writer checks that it still holds the lock (its token) before every publication: one whose lease
expired while it was paused finds its lock gone and stops before switching CURRENT.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import secrets
import socket
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.errors import EXIT_BUSY
from app.store.format import SERVING, StoreError, write_json_atomic

LOCK_FILE = "writer.lock"
#: Seconds a writer's lock stays valid untouched (it is touched every quarter of this):
#: SIMPLACE_INDEX_LOCK_LEASE_S. Long enough for a paused NFS client, short enough that a crashed machine's
#: lock is taken over within a minute.
DEFAULT_LEASE_S = 60.0
LEASE_ENV = "SIMPLACE_INDEX_LOCK_LEASE_S"
#: How often a waiting writer looks at the lock again, and how often it says what it waits for.
POLL_S = 0.25
WAIT_REPORT_S = 30.0


class WriterBusy(StoreError):
    """Another writer holds the index's lock (exit status 75, EX_TEMPFAIL: try again later)."""

    code = "index_busy"
    exit_status = EXIT_BUSY

    def __init__(self, message: str, holder: dict[str, Any]) -> None:
        super().__init__(message)
        self.holder = holder


class LockLost(StoreError):
    """This writer's lock was taken over (its lease expired): it must not publish."""

    code = "index_lock_lost"


def lease_setting(given: float | None = None) -> float:
    if given is not None:
        return float(given)
    raw = os.environ.get(LEASE_ENV, "").strip()
    try:
        value = float(raw) if raw else DEFAULT_LEASE_S
    except ValueError:
        raise StoreError(f"{LEASE_ENV} must be a number of seconds, got {raw!r}") from None
    if value <= 0:
        raise StoreError(f"{LEASE_ENV} must be positive, got {raw!r}")
    return value


def _process_start(pid: int) -> int | None:
    """The kernel's start time of ``pid`` (clock ticks since boot), telling a reused pid from its first holder;
    None where /proc does not say."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    try:
        return int(stat.rpartition(")")[2].split()[19])  # field 22: after the name in parentheses
    except (IndexError, ValueError):
        return None


def holder_alive(holder: dict[str, Any]) -> bool:
    """Whether the process a lock or lease names still runs. Only this host can tell; another host's holder is
    taken as alive (its lease's age decides for it)."""
    if holder.get("host") != socket.gethostname():
        return True
    try:
        pid = int(holder.get("pid", -1))
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError, OverflowError):
        return True
    started = holder.get("pid_start")
    return started is None or _process_start(pid) in (None, started)


def _read(path: Path) -> tuple[dict[str, Any], float] | None:
    """(holder, seconds since it was last touched) of a lock file; None where there is none."""
    try:
        with path.open() as f:  # opened first: on NFS the open revalidates the attributes read next
            age = time.time() - os.fstat(f.fileno()).st_mtime
            text = f.read()
    except FileNotFoundError:
        return None
    try:
        holder = json.loads(text)
    except json.JSONDecodeError:
        holder = {}
    return (holder if isinstance(holder, dict) else {}), age


def _create(path: Path, info: dict[str, Any]) -> bool:
    """Create ``path`` holding ``info`` in one step (a hard link from a written temporary file); False where it
    exists already."""
    tmp = path.with_name(f".{path.name}.{info['token']}.tmp")
    with tmp.open("w") as f:
        json.dump(info, f)
        f.flush()
        os.fsync(f.fileno())
    try:
        os.link(tmp, path)
        return True
    except FileExistsError:
        return False
    except OSError:
        # NFS may report an error for a link its server made (a retransmitted request): the link count says
        return os.stat(tmp).st_nlink == 2
    finally:
        tmp.unlink(missing_ok=True)


def describe(holder: dict[str, Any]) -> str:
    return (
        f"{holder.get('operation', 'a writer')} (pid {holder.get('pid', '?')} on {holder.get('host', '?')}, "
        f"since {holder.get('since', '?')})"
    )


@dataclass
class WriterLock:
    """This process's hold on one index's writer lock (``writer_lock`` takes and releases it)."""

    root: Path
    info: dict[str, Any]
    lease_s: float
    depth: int = 1
    owner: int = field(default_factory=threading.get_ident)
    _stop: threading.Event = field(default_factory=threading.Event)
    _lost: str | None = None

    @property
    def path(self) -> Path:
        return self.root / LOCK_FILE

    def start_renewing(self) -> None:
        threading.Thread(target=self._renew, name="simplace-index-lock", daemon=True).start()

    def _renew(self) -> None:
        while not self._stop.wait(self.lease_s / 4):
            try:
                self.check()
                os.utime(self.path)
            except (StoreError, OSError) as e:
                self._lost = str(e)
                return

    def check(self) -> None:
        """Raise ``LockLost`` unless the lock file still names this holder."""
        if self._lost:
            raise LockLost(f"the writer lock on {self.root} was lost: {self._lost}")
        got = _read(self.path)
        if got is None or got[0].get("token") != self.info["token"]:
            now = "nobody" if got is None else describe(got[0])
            raise LockLost(
                f"the writer lock on {self.root} is no longer this process's (now held by {now}): its lease of "
                f"{self.lease_s:g} s ran out; nothing was published"
            )

    def release(self) -> None:
        self._stop.set()
        got = _read(self.path)
        if got is not None and got[0].get("token") == self.info["token"]:
            self.path.unlink(missing_ok=True)


#: The locks this process holds, by index root (a command's inner steps take the lock it already holds).
_HELD: dict[str, WriterLock] = {}
_HELD_GUARD = threading.Lock()


def _key(root: Path) -> str:
    return os.path.realpath(root)


def held(root: Path | str) -> WriterLock | None:
    """The lock this thread holds on ``root``, if any."""
    lock = _HELD.get(_key(Path(root)))
    return lock if lock is not None and lock.owner == threading.get_ident() else None


def _break_if_stale(path: Path, lease_s: float) -> bool:
    """Remove the lock at ``path`` if its holder is gone; True where it was removed (or was already gone)."""
    got = _read(path)
    if got is None:
        return True
    holder, age = got
    if holder_alive(holder) and age <= lease_s:
        return False
    brk = path.with_name(path.name + ".break")
    mine = {"token": secrets.token_hex(8), "host": socket.gethostname(), "pid": os.getpid()}
    if not _create(brk, mine):
        other = _read(brk)
        if other is not None and other[1] > max(lease_s, 10.0):  # a breaker that died while breaking
            brk.unlink(missing_ok=True)
        return False
    try:
        again = _read(path)  # judged again under the break lock: the same holder, still gone
        if again is None:
            return True
        if again[0].get("token") == holder.get("token") and (not holder_alive(again[0]) or again[1] > lease_s):
            path.unlink(missing_ok=True)
            why = "its process is gone" if not holder_alive(again[0]) else f"untouched for {again[1]:.0f} s"
            print(f"took over the writer lock of {describe(again[0])}: {why}", file=sys.stderr)
            return True
        return False
    finally:
        brk.unlink(missing_ok=True)


def acquire(root: Path | str, operation: str, wait_s: float = 0.0, lease_s: float | None = None) -> WriterLock:
    """Take ``root``'s writer lock for ``operation`` (reentrant within a thread); ``WriterBusy`` if another
    writer holds it after ``wait_s`` seconds."""
    root = Path(root)
    lease = lease_setting(lease_s)
    with _HELD_GUARD:
        mine = held(root)
        if mine is not None:
            mine.depth += 1
            return mine
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK_FILE
    info = {
        "operation": operation,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "pid_start": _process_start(os.getpid()),
        "since": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "lease_s": lease,
        "token": secrets.token_hex(16),
    }
    deadline = time.monotonic() + max(0.0, wait_s)
    said = -WAIT_REPORT_S
    while True:
        if _create(path, info):
            lock = WriterLock(root, info, lease)
            with _HELD_GUARD:
                _HELD[_key(root)] = lock
            lock.start_renewing()
            return lock
        if _break_if_stale(path, lease):
            continue
        got = _read(path)
        holder = got[0] if got is not None else {}
        left = deadline - time.monotonic()
        if left <= 0:
            waited = f" after waiting {wait_s:g} s" if wait_s > 0 else ""
            raise WriterBusy(
                f"{root} is being changed by {describe(holder)}{waited}; run this again when it ends, or give "
                "--wait SECONDS to wait for it",
                holder,
            )
        if time.monotonic() - said >= WAIT_REPORT_S:
            print(f"waiting up to {left:.0f} s for {describe(holder)} to finish with {root}", file=sys.stderr)
            said = time.monotonic()
        time.sleep(min(POLL_S, max(left, 0.01)))


def release(lock: WriterLock) -> None:
    with _HELD_GUARD:
        lock.depth -= 1
        if lock.depth > 0:
            return
        _HELD.pop(_key(lock.root), None)
    lock.release()


@contextlib.contextmanager
def writer_lock(
    root: Path | str, operation: str, wait_s: float = 0.0, lease_s: float | None = None
) -> Iterator[WriterLock]:
    """Hold ``root``'s writer lock for the block (see the module's docstring)."""
    lock = acquire(root, operation, wait_s, lease_s)
    try:
        yield lock
    finally:
        release(lock)


def lock_holder(root: Path | str) -> dict[str, Any] | None:
    """Who holds ``root``'s writer lock now (with ``age_s``, seconds since it was touched), or None."""
    got = _read(Path(root) / LOCK_FILE)
    return None if got is None else {**got[0], "age_s": round(got[1], 1)}


# ----------------------------------------------------------------------------- servers' leases


def served_versions(root: Path | str) -> dict[int, int]:
    """Version -> how many live servers hold a lease on it."""
    folder = Path(root) / SERVING
    counts: dict[int, int] = {}
    if not folder.is_dir():
        return counts
    for f in folder.glob("*.json"):
        try:
            lease = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if holder_alive(lease):
            counts[int(lease["version"])] = counts.get(int(lease["version"]), 0) + 1
    return counts


def write_lease(root: Path | str, number: int) -> Path:
    """Record that this process serves version ``number`` of ``root`` (replaced on every swap)."""
    folder = Path(root) / SERVING
    folder.mkdir(exist_ok=True)
    path = folder / f"{socket.gethostname()}-{os.getpid()}.json"
    write_json_atomic(path, {"version": number, "host": socket.gethostname(), "pid": os.getpid(),
                             "pid_start": _process_start(os.getpid()),
                             "since": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")})  # fmt: skip
    return path
