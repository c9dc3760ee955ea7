"""Files a run writes: atomic writes with ordinary permissions, the run lock, stale results, a writable ``--out``.

These guard the results of the paper's experiments (Section 6: Table 1, the closed-loop tracking
figures) against being left half-written, written with surprising permissions, overwritten by a
second run on the same folder, or left beside new results as if they were current:

* :func:`write_atomic` / :func:`atomic_file`: a temporary file in the destination folder, flushed
  and ``fsync``-ed, then renamed over the destination; the final file gets ``0o666 & ~umask``
  (0644 under the usual umask), as ``open()`` would give it.
* :class:`RunLock`: ``OUT/.flatres.lock`` (JSON: pid, host, command, started), created with
  ``O_CREAT | O_EXCL``; a second run on the folder is refused, a lock of a dead process is taken over.
* :func:`retire_stale`: moves result families (``open_loop``, ``closed_loop``, …) that a run will
  rewrite, or that belong to another configuration, into ``OUT/stale/<UTC timestamp>/``.
* :func:`check_writable_dir`: creates ``--out`` and proves that a file can be created in it,
  before any work starts.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import socket
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from .errors import FlatresError, UsageError

#: the result families a run writes into ``--out``: each is ``NAME.json``, ``NAME.md``, ``NAME.png`` and
#: possibly more files named ``NAME.*``; ``NAME.json`` records the configuration under the key ``config``.
RESULT_FAMILIES = ("open_loop", "closed_loop", "planning", "curves", "sweep", "baselines")

LOCK_NAME = ".flatres.lock"
STALE_DIR = "stale"


# --------------------------------------------------------------------------- atomic writes
def current_umask() -> int:
    """The process's file-mode creation mask, read without changing it (``/proc/self/status`` on Linux).

    Elsewhere it falls back to setting and restoring the mask, which is briefly visible to other threads.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def default_file_mode() -> int:
    """The mode ``open(path, "w")`` would give a new file: ``0o666 & ~umask`` (0644 under umask 022)."""
    return 0o666 & ~current_umask()


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort: not every file system opens folders)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: int | None = None) -> Iterator[BinaryIO]:
    """Open a binary temporary file beside ``path``; on a clean exit it replaces ``path`` atomically.

    The data is flushed and ``fsync``-ed before the rename, the file gets ``mode`` (default
    :func:`default_file_mode`), and the folder is ``fsync``-ed after it.  If the body raises, the
    temporary file is removed and ``path`` is left as it was (absent, or its previous content).
    Use it for writers that need a file object, e.g. ``torch.save(obj, fh)`` or ``np.savez(fh, …)``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    final_mode = default_file_mode() if mode is None else mode
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fchmod(fh.fileno(), final_mode)
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    _fsync_dir(path.parent)


def write_atomic(path: str | Path, data: bytes | str, mode: int | None = None) -> Path:
    """Write ``data`` (``str`` is UTF-8 encoded) to ``path`` through a temporary file, ``fsync`` and a rename.

    Nothing half-written is ever visible under ``path``.  The final file has ``mode``, by default
    ``0o666 & ~umask`` (0644 under the usual umask), not the 0600 of :func:`tempfile.mkstemp`.
    Returns ``path``.
    """
    if not isinstance(data, (bytes, bytearray, memoryview, str)):
        raise TypeError(f"write_atomic({str(path)!r}): data must be bytes or str, got {type(data).__name__}")
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    with atomic_file(path, mode) as fh:
        fh.write(payload)
    return Path(path)


# --------------------------------------------------------------------------- --out
def check_writable_dir(path: str | Path) -> Path:
    """Create the output folder ``path`` (with its parents) and prove that a file can be created in it.

    Raises :class:`~flatres.errors.UsageError` ``--out PATH: cannot create or write (reason)`` otherwise,
    so that a bad ``--out`` is found before any training starts.  Returns ``path`` as a :class:`Path`.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {path}: cannot create or write (it exists and is not a folder)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out {path}: cannot create or write ({e.strerror or e})") from None
    try:
        fd, probe = tempfile.mkstemp(dir=path, prefix=".flatres-write-test.", suffix=".tmp")
    except OSError as e:
        raise UsageError(f"--out {path}: cannot create or write ({e.strerror or e})") from None
    try:
        os.write(fd, b"flatres")
    except OSError as e:
        raise UsageError(f"--out {path}: cannot create or write ({e.strerror or e})") from None
    finally:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(probe)
    return path


# --------------------------------------------------------------------------- run lock
def _pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists on this host (a process of another user counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return True
    return True


def _process_start_epoch(pid: int) -> float | None:
    """Start time of ``pid`` in seconds since the epoch (Linux ``/proc``), or ``None`` where unknown."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as fh:
            stat = fh.read()
        ticks = int(stat.rsplit(")", 1)[1].split()[19])  # field 22, counted after "pid (comm)"
        with open("/proc/stat", encoding="ascii") as fh:
            btime = next(int(line.split()[1]) for line in fh if line.startswith("btime "))
        return btime + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return None


def _read_lock(path: Path) -> dict | None:
    """The lock's JSON (pid, host, command, started, token), or ``None`` if it cannot be read or parsed."""
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(info, dict) or not isinstance(info.get("pid"), int) or info["pid"] <= 0:
        return None
    return info


def _describe(info: dict) -> str:
    cmd = info.get("command") or "(command not recorded)"
    return (f"PID {info['pid']} on host {info.get('host', '?')}, command {cmd!r}, "
            f"started {info.get('started', '?')}")


#: tokens of the locks this process holds (a lock naming our own PID but not listed here is stale)
_HELD: set[str] = set()


class RunLock:
    """A lock on an output folder: ``OUT/.flatres.lock`` holds the running command's pid, host, command, start.

    Use as a context manager around everything a run writes into ``OUT``.  A second run on the same
    folder raises :class:`~flatres.errors.FlatresError` naming the first run's PID and command.  A lock
    left by a process that no longer exists on this host (or whose PID now belongs to a process started
    after the lock) is stale: it is taken over, with one line on stderr.  The lock file is created with
    ``O_CREAT | O_EXCL``, so two runs cannot both take it, and it is removed on exit, also on an exception.
    """

    def __init__(self, out_dir: str | Path, command: str = ""):
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / LOCK_NAME
        self.command = command
        self.info: dict | None = None

    # -- helpers
    def _stale_reason(self, info: dict) -> str | None:
        """Why the lock ``info`` is stale, or ``None`` while its run may still be going."""
        if info.get("host") != socket.gethostname():
            return None  # another machine's process cannot be checked from here
        pid = info["pid"]
        if pid == os.getpid():
            if info.get("token") in _HELD:
                return None
            return f"PID {pid} is this process, which did not take it"
        if not _pid_alive(pid):
            return f"process {pid} no longer exists"
        start, started = _process_start_epoch(pid), info.get("started_epoch")
        if start is not None and isinstance(started, (int, float)) and start > started + 2.0:
            return f"PID {pid} now belongs to a process started after the lock was taken"
        return None

    def _create(self) -> bool:
        """Try to create the lock file exclusively with our JSON; ``False`` if it exists."""
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, default_file_mode())
        except FileExistsError:
            return False
        try:
            os.write(fd, (json.dumps(self.info, indent=1) + "\n").encode("utf-8"))
            os.fsync(fd)
        finally:
            os.close(fd)
        return True

    def _take_over(self, stale: dict) -> None:
        """Remove the stale lock ``stale``, unless another run replaced it in the meantime."""
        aside = self.path.with_name(f"{LOCK_NAME}.takeover.{os.getpid()}.{uuid.uuid4().hex[:8]}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return  # someone else removed it first
        moved = _read_lock(aside)
        if moved is not None and moved != stale:
            # a new, live lock was created between our read and the rename: put it back
            try:
                os.link(aside, self.path)
            except FileExistsError:
                pass
            except OSError:
                with contextlib.suppress(OSError):
                    os.rename(aside, self.path)
                return
        with contextlib.suppress(OSError):
            os.unlink(aside)

    # -- protocol
    def acquire(self) -> "RunLock":
        """Take the lock (see the class docstring); raises :class:`FlatresError` if another run holds it."""
        if self.info is not None:
            raise FlatresError(f"{self.path}: this lock is already held by this RunLock")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        now = time.time()
        token = uuid.uuid4().hex
        self.info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": self.command,
            "started": _dt.datetime.fromtimestamp(now, _dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "started_epoch": now,
            "token": token,
        }
        unreadable_tries = 0
        for _attempt in range(50):
            if self._create():
                _HELD.add(token)
                return self
            other = _read_lock(self.path)
            if other is None:
                if not self.path.exists():
                    continue
                unreadable_tries += 1
                if unreadable_tries < 10:  # perhaps being written right now
                    time.sleep(0.05)
                    continue
                self.info = None
                raise FlatresError(
                    f"--out {self.out_dir} is locked by {self.path}, which cannot be read; if no other flatres "
                    "run uses this folder, delete that file")
            reason = self._stale_reason(other)
            if reason is None:
                self.info = None
                raise FlatresError(
                    f"--out {self.out_dir} is in use by another flatres run ({_describe(other)}); wait for it to "
                    f"finish or choose another --out (if that run is gone, delete {self.path})")
            print(f"flatres: taking over the stale lock {self.path} of {_describe(other)}: {reason}",
                  file=sys.stderr)
            self._take_over(other)
        self.info = None
        raise FlatresError(f"--out {self.out_dir}: could not take the lock {self.path} (it keeps changing)")

    def release(self) -> None:
        """Remove the lock file if it is still ours (it is left alone if another run took it over)."""
        if self.info is None:
            return
        token = self.info["token"]
        try:
            current = _read_lock(self.path)
            if current is not None and current.get("token") == token:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)
        finally:
            _HELD.discard(token)
            self.info = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


# --------------------------------------------------------------------------- stale results
def family_files(out_dir: str | Path, family: str) -> list[Path]:
    """The files of result family ``family`` in ``out_dir``: ``family.json``, ``family.md``, … (``family.*``)."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return []
    return sorted(p for p in out_dir.iterdir()
                  if p.name.partition(".")[0] == family and not p.is_dir())


def _family_config(out_dir: Path, family: str):
    """The ``config`` recorded in ``family.json``; raises ``ValueError`` when it cannot be read."""
    data = json.loads((out_dir / f"{family}.json").read_text(encoding="utf-8"))
    if not isinstance(data, dict) or "config" not in data:
        raise ValueError("no 'config' key")
    return data["config"]


def _stale_folder(out_dir: Path) -> Path:
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    base = out_dir / STALE_DIR
    for k in range(1000):
        cand = base / (stamp if k == 0 else f"{stamp}-{k}")
        try:
            cand.mkdir(parents=True)
            return cand
        except FileExistsError:
            continue
    raise FlatresError(f"{base}: cannot create a fresh folder for stale results")


def retire_stale(out_dir: str | Path, will_write: list[str], config_json: str) -> list[Path]:
    """Move result families that would look current but are not into ``OUT/stale/<UTC timestamp>/``.

    Called at the start of a run, before anything is written.  A family (``open_loop``, ``closed_loop``,
    ``planning``, ``curves``, ``sweep``: the files ``NAME.*``) is moved when this run will write it
    (``will_write``), so an interrupted run never leaves old files looking current, and also when its
    ``NAME.json`` records a ``config`` that differs from ``config_json`` (compared as parsed JSON) or
    cannot be read.  Nothing is deleted and nothing is printed; returns the new paths of the moved files
    (all in one fresh folder), empty when nothing was moved.
    """
    out_dir = Path(out_dir)
    unknown = [f for f in will_write if f not in RESULT_FAMILIES]
    if unknown:
        raise ValueError(f"unknown result families {unknown}; expected some of {list(RESULT_FAMILIES)}")
    want = json.loads(config_json)
    to_move: list[Path] = []
    for fam in RESULT_FAMILIES:
        files = family_files(out_dir, fam)
        if not files:
            continue
        if fam not in will_write:
            try:
                if _family_config(out_dir, fam) == want:
                    continue
            except (OSError, ValueError):
                pass  # unreadable or missing NAME.json: retire it
        to_move += files
    if not to_move:
        return []
    dest = _stale_folder(out_dir)
    moved = []
    for p in to_move:
        target = dest / p.name
        os.rename(p, target)
        moved.append(target)
    _fsync_dir(out_dir)
    return moved
