"""Files a run writes: atomic writes with ordinary permissions, the run lock, stale results, a writable ``--out``.

These guard the results of the paper's experiments (Section 6: Table 1, the closed-loop tracking
figures) against being left half-written, written with surprising permissions, written over a device
or a FIFO, overwritten by a second run on the same folder, or left beside new results as if they were
current:

* :func:`write_atomic` / :func:`atomic_file`: a temporary file in the destination folder, flushed
  and ``fsync``-ed, then renamed over the destination; the final file gets ``0o666 & ~umask``
  (0644 under the usual umask), as ``open()`` would give it.  The destination must be new or a
  regular file (:func:`check_output_file`); a full disk is reported naming the path
  (:func:`write_error`).  :func:`all_or_none` holds the renames of one result family (``NAME.json``,
  ``NAME.md``, ``NAME.png``) back until all of its files are written.
* :class:`RunLock`: ``OUT/.flatres.lock`` (JSON: pid, host, command, started), created with
  ``O_CREAT | O_EXCL`` and held with a shared ``flock`` by the run and its workers
  (:func:`join_run_lock`); a second run on the folder is refused, a lock of a dead run none of
  whose processes lives is taken over.
* :func:`retire_stale`: moves the earlier results of the families a run writes into
  ``OUT/stale/<UTC timestamp>/`` when they were made with other settings; other families stay.
* :func:`check_writable_dir`: creates ``--out`` and proves that a file can be created in it,
  before any work starts.
"""

from __future__ import annotations

import contextlib
import contextvars
import datetime as _dt
import errno
import json
import os
import socket
import stat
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
RESULT_FAMILIES = ("open_loop", "closed_loop", "planning", "curves", "sweep", "baselines", "controller_gap",
                   "adaptation")

LOCK_NAME = ".flatres.lock"
STALE_DIR = "stale"
#: the environment variable through which a run's worker processes find its lock file (:func:`join_run_lock`)
RUN_LOCK_ENV = "FLATRES_RUN_LOCK"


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


#: temporary files of unfinished atomic writes in this process (removed by :func:`remove_pending_temps`)
_PENDING: set[str] = set()

#: errors that mean the file system is full
_FULL = (errno.ENOSPC, errno.EDQUOT)


def remove_pending_temps() -> None:
    """Remove the temporary files of this process's unfinished atomic writes (a worker ended by SIGTERM calls it,
    so that it leaves nothing half-written behind)."""
    for tmp in list(_PENDING):
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        _PENDING.discard(tmp)


def _kind(mode: int) -> str | None:
    """What a file of ``mode`` is, when it is not a regular file (``None`` when it is)."""
    if stat.S_ISREG(mode):
        return None
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def not_a_regular_file(path: str | Path) -> str | None:
    """What ``path`` is when it exists and is not a regular file (``"a FIFO (named pipe)"``, ``"a character
    device"``, …, following symbolic links), else ``None`` (a regular file, or nothing there yet)."""
    try:
        st = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError:
        return None  # the write itself reports what is wrong
    return _kind(st.st_mode)


def check_output_file(path: str | Path, what: str = "--out") -> Path:
    """Refuse (:class:`~flatres.errors.UsageError`) an output file ``path`` that exists and is not a regular file:
    a device, a FIFO, a socket or a folder would be replaced by a regular file (as root, ``--out /dev/null``
    would replace ``/dev/null``).  A new path or a regular file passes; returns ``path``."""
    kind = not_a_regular_file(path)
    if kind is not None:
        raise UsageError(f"{what} {path}: it is {kind}, not a regular file; give a new path or a regular file "
                         "(flatres replaces the file it writes)")
    return Path(path)


def write_error(path: str | Path, e: OSError) -> FlatresError:
    """The one-line error of a write to ``path`` that failed with ``e``: ``cannot write PATH: no space left on
    device …`` when the file system is full (``ENOSPC``, ``EDQUOT``), else the OS's reason."""
    if e.errno in _FULL:
        why = "disk quota exceeded" if e.errno == errno.EDQUOT else "ENOSPC"
        return FlatresError(f"cannot write {path}: no space left on device ({why}); nothing of it was written: "
                            "free some space or write elsewhere")
    return FlatresError(f"cannot write {path}: {e.strerror or e}")


class _Group:
    """The writes of one result family that :func:`all_or_none` holds back until all of them are complete."""

    def __init__(self, folder: Path, families: tuple[str, ...]):
        self.folder = Path(os.path.abspath(folder))
        self.families = families
        self.pending: dict[Path, str] = {}  # destination -> its complete temporary file

    def claims(self, path: Path) -> bool:
        if Path(os.path.abspath(path.parent)) != self.folder:
            return False
        name = path.name
        return any(name.partition(".")[0] == f or name.startswith(f + "_") for f in self.families)

    def add(self, path: Path, tmp: str) -> None:
        old = self.pending.pop(path, None)
        if old is not None:
            with contextlib.suppress(OSError):
                os.unlink(old)
            _PENDING.discard(old)
        self.pending[path] = tmp

    def abort(self) -> None:
        for tmp in self.pending.values():
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            _PENDING.discard(tmp)
        self.pending.clear()

    def commit(self) -> None:
        items = list(self.pending.items())
        try:
            for path, tmp in items:
                os.replace(tmp, path)
                _PENDING.discard(tmp)
                del self.pending[path]
        except OSError as e:
            self.abort()
            raise write_error(path, e) from None
        _fsync_dir(self.folder)


_GROUPS: contextvars.ContextVar[tuple[_Group, ...]] = contextvars.ContextVar("flatres_file_groups", default=())


@contextlib.contextmanager
def all_or_none(folder: str | Path, families: list[str] | tuple[str, ...]) -> Iterator[None]:
    """Write the files of result ``families`` in ``folder`` all or none: inside the block, every
    :func:`atomic_file` / :func:`write_atomic` of ``folder/FAMILY.*`` or ``folder/FAMILY_*`` (``open_loop.json``,
    ``open_loop.md``, ``open_loop.png``; ``sweep_KEY.png``) writes its temporary file completely and ``fsync``-s it
    but is renamed into place only when the block ends without an error; if it raises (a full disk, an interrupt),
    every temporary file is removed and the earlier files are left as they were.  Other files (checkpoints,
    ``timing.json``) are written at once."""
    group = _Group(Path(folder), tuple(families))
    token = _GROUPS.set(_GROUPS.get() + (group,))
    try:
        yield
    except BaseException:
        _GROUPS.reset(token)
        group.abort()
        raise
    _GROUPS.reset(token)
    group.commit()


def _claiming_group(path: Path) -> _Group | None:
    for g in reversed(_GROUPS.get()):
        if g.claims(path):
            return g
    return None


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: int | None = None) -> Iterator[BinaryIO]:
    """Open a binary temporary file beside ``path``; on a clean exit it replaces ``path`` atomically.

    The data is flushed and ``fsync``-ed before the rename, the file gets ``mode`` (default
    :func:`default_file_mode`), and the folder is ``fsync``-ed after it.  If the body raises, the
    temporary file is removed and ``path`` is left as it was (absent, or its previous content).
    Use it for writers that need a file object, e.g. ``torch.save(obj, fh)`` or ``np.savez(fh, …)``.

    ``path`` must be new or a regular file: a device, FIFO, socket or folder there is refused
    (:class:`~flatres.errors.UsageError`) before anything is written.  A full file system (``ENOSPC``),
    or any other failure of the OS while writing, raises :class:`~flatres.errors.FlatresError` naming
    ``path`` (:func:`write_error`).  Inside :func:`all_or_none` the rename of a file it claims waits
    for the end of that block.
    """
    path = Path(path)
    kind = not_a_regular_file(path)
    if kind is not None:
        raise UsageError(f"{path}: it is {kind}, not a regular file; flatres will not replace it with its output")
    final_mode = default_file_mode() if mode is None else mode
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise write_error(path, e) from None
    _PENDING.add(tmp)
    group = _claiming_group(path)
    deferred = False
    try:
        try:
            with os.fdopen(fd, "wb") as fh:
                try:
                    yield fh
                except OSError as e:
                    if e.errno in _FULL:
                        raise write_error(path, e) from None
                    raise
                fh.flush()
                os.fchmod(fh.fileno(), final_mode)
                os.fsync(fh.fileno())
            if group is not None:
                group.add(path, tmp)
                deferred = True
            else:
                os.replace(tmp, path)
        except OSError as e:
            raise write_error(path, e) from None
    finally:
        if not deferred:
            with contextlib.suppress(OSError):
                if os.path.lexists(tmp):
                    os.unlink(tmp)
            _PENDING.discard(tmp)
    if not deferred:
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


def _flock_holders(path: Path) -> list[int] | None:
    """The PIDs that hold an ``flock`` on ``path`` (a run and its workers), ``[]`` when none does, ``None`` when it
    cannot be told (no ``fcntl``, or the file cannot be opened).  PIDs come from ``/proc/locks`` (Linux; empty
    elsewhere, though held)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return None
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pass
        except OSError:
            return None
        else:
            fcntl.flock(fd, fcntl.LOCK_UN)
            return []
        ino = os.fstat(fd).st_ino
        pids = []
        with contextlib.suppress(OSError, ValueError), open("/proc/locks", encoding="ascii") as fh:
            for line in fh:
                f = line.split()
                if len(f) >= 6 and f[1] == "FLOCK" and f[5].rsplit(":", 1)[-1] == str(ino):
                    pids.append(int(f[4]))
        return sorted(set(pids)) or [0]
    finally:
        os.close(fd)


#: the file descriptor by which this worker process holds its run's lock (:func:`join_run_lock`)
_JOINED: list[int] = []


def join_run_lock() -> None:
    """In a worker process of a run: hold a shared ``flock`` on the run's lock file (named by the environment
    variable :data:`RUN_LOCK_ENV`, which :class:`RunLock` sets) for as long as this process lives, so that the
    lock is not taken over while the worker may still write into the folder, even when the run's own process is
    gone.  Does nothing outside a run, or when the file cannot be opened."""
    path = os.environ.get(RUN_LOCK_ENV)
    if not path or _JOINED:
        return
    try:
        import fcntl

        fd = os.open(path, os.O_RDONLY)
    except (ImportError, OSError):
        return
    for _ in range(50):  # a run checking whether the lock is stale holds it exclusively for an instant
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            _JOINED.append(fd)
            return
        except BlockingIOError:
            time.sleep(0.01)
        except OSError:
            break
    os.close(fd)


class RunLock:
    """A lock on an output folder: ``OUT/.flatres.lock`` holds the running command's pid, host, command, start.

    Use as a context manager around everything a run writes into ``OUT``.  A second run on the same
    folder raises :class:`~flatres.errors.FlatresError` naming the first run's PID and command.  The run
    and its worker processes (:func:`join_run_lock`, through the environment variable :data:`RUN_LOCK_ENV`)
    each hold a shared ``flock`` on the lock file.  A lock is stale when its process no longer exists on
    this host (or its PID now belongs to a process started after the lock) *and* no process holds that
    ``flock`` any more: then it is taken over, with one line on stderr.  While a worker of a dead run still
    holds it, the folder is refused, naming the workers' PIDs.  The lock file is created with
    ``O_CREAT | O_EXCL``, so two runs cannot both take it, and it is removed on exit, also on an exception.
    """

    def __init__(self, out_dir: str | Path, command: str = ""):
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / LOCK_NAME
        self.command = command
        self.info: dict | None = None
        self._fd: int | None = None
        self._env: str | None = None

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

    def _workers_alive(self, info: dict) -> list[int] | None:
        """The PIDs of the processes (workers) of the run ``info`` that still hold its lock file, or ``None``."""
        holders = _flock_holders(self.path)
        if not holders:
            return None
        if _read_lock(self.path) != info:  # replaced meanwhile: the caller looks again
            return None
        return holders

    def _create(self) -> bool:
        """Try to create the lock file exclusively with our JSON; ``False`` if it exists."""
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, default_file_mode())
        except FileExistsError:
            return False
        try:
            os.write(fd, (json.dumps(self.info, indent=1) + "\n").encode("utf-8"))
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(self.path)
            raise
        try:
            import fcntl

            fcntl.flock(fd, fcntl.LOCK_SH)
        except (ImportError, OSError):
            pass
        self._fd = fd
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
                self._env = os.environ.get(RUN_LOCK_ENV)
                os.environ[RUN_LOCK_ENV] = str(self.path.absolute())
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
            workers = self._workers_alive(other) if reason is not None else None
            if workers is not None:
                self.info = None
                pids = " ".join(str(p) for p in workers if p)
                raise FlatresError(
                    f"--out {self.out_dir} is in use: the flatres run that locked it ({_describe(other)}) is gone, "
                    f"but its worker processes{' (PIDs ' + pids + ')' if pids else ''} still hold {self.path} and "
                    f"may be writing; wait for them to end{' or end them (kill ' + pids + ')' if pids else ''}")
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
            if self._fd is not None:
                with contextlib.suppress(OSError):
                    os.close(self._fd)
                self._fd = None
            if self._env is None:
                os.environ.pop(RUN_LOCK_ENV, None)
            else:
                os.environ[RUN_LOCK_ENV] = self._env
            self._env = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


# --------------------------------------------------------------------------- stale results
#: the configuration sections that the results of each family depend on (the others are another part's, or text);
#: a family not listed depends on every section but the description
FAMILY_SETTINGS = {
    "open_loop": ("system", "name", "params", "residual", "data", "train", "references", "open_loop",
                  "paper_figures"),
    "closed_loop": ("system", "name", "params", "residual", "data", "train", "references", "closed_loop",
                    "paper_figures"),
    "controller_gap": ("system", "name", "params", "residual", "data", "train", "references", "closed_loop"),
}
#: sections that a family not in :data:`FAMILY_SETTINGS` does not depend on
FAMILY_IGNORES = {"planning": ("description", "curves"), "baselines": ("description", "curves"),
                  "curves": ("description", "closed_loop", "planning"), "sweep": ("description", "curves", "planning")}


def family_files(out_dir: str | Path, family: str) -> list[Path]:
    """The files of result family ``family`` in ``out_dir``: ``family.json``, ``family.md``, … (``family.*``), and
    its figures ``family_*`` (a sweep's ``sweep_KEY.png``, the curves' ``curves_data.png``)."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return []
    return sorted(p for p in out_dir.iterdir()
                  if (p.name.partition(".")[0] == family or p.name.startswith(f"{family}_")) and not p.is_dir())


def _family_record(out_dir: Path, family: str) -> dict:
    """``family.json`` of ``out_dir`` as a dict with a ``config`` object; ``ValueError`` when it cannot be read."""
    path = out_dir / f"{family}.json"
    if not_a_regular_file(path) is not None or not path.is_file():
        raise ValueError(f"there is no readable {family}.json")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        raise ValueError(f"its {family}.json cannot be read") from None
    if not isinstance(data, dict) or not isinstance(data.get("config"), dict):
        raise ValueError(f"its {family}.json records no configuration")
    return data


def _short(v) -> str:
    text = json.dumps(v, sort_keys=True)
    return text if len(text) <= 60 else text[:57] + "..."


def _settings_difference(before, now, where: str = "") -> str | None:
    """The first setting (a dotted key) in which ``before`` (a stored configuration) differs from ``now``.  A setting
    that ``now`` leaves unset (``null``) while ``before`` holds a value counts as equal: an experiment records the
    settings it derives (``closed_loop.nmpc_strong``) in the configuration it stores."""
    if now is None:
        return None
    if isinstance(before, dict) and isinstance(now, dict):
        for k in sorted(set(before) | set(now), key=str):
            sub = f"{where}.{k}" if where else str(k)
            if k not in now:
                continue
            if k not in before:
                if now[k] is None:
                    continue
                return f"{sub}: unset before, {_short(now[k])} now"
            d = _settings_difference(before[k], now[k], sub)
            if d is not None:
                return d
        return None
    if isinstance(before, list) and isinstance(now, list) and len(before) == len(now):
        for i, (a, b) in enumerate(zip(before, now)):
            d = _settings_difference(a, b, f"{where}.{i}" if where else str(i))
            if d is not None:
                return d
        return None
    if before != now:
        return f"{where or 'value'}: {_short(before)} before, {_short(now)} now"
    return None


def family_difference(family: str, record: dict, config: dict, run: dict | None = None) -> str | None:
    """Why the results ``record`` (the parsed ``family.json``) of an earlier run are not what this run would write
    for ``family``: the first difference in the configuration sections the family depends on
    (:data:`FAMILY_SETTINGS`, :data:`FAMILY_IGNORES`) or in ``run`` (entries of the results that are not
    configuration, e.g. ``seeds``); ``None`` when they agree."""
    stored = record.get("config") or {}
    keys = FAMILY_SETTINGS.get(family)
    if keys is None:
        ignored = FAMILY_IGNORES.get(family, ("description",))
        keys = tuple(k for k in sorted(set(stored) | set(config)) if k not in ignored)
    for k in keys:
        if k not in config:
            continue
        d = _settings_difference(stored.get(k), config[k], k)
        if d is not None:
            return d
    for k, v in (run or {}).items():
        if k in record and json.loads(json.dumps(record[k])) != json.loads(json.dumps(v)):
            return f"{k}: {_short(record[k])} before, {_short(v)} now"
    return None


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


def retire_stale(out_dir: str | Path, will_write: list[str], config_json: str, run: dict | None = None,
                 say=None) -> list[Path]:
    """Move the earlier results of the families this run writes into ``OUT/stale/<UTC timestamp>/`` when they are
    not what this run would write, so that they are kept and never look like this run's results.

    Called at the start of a run, before anything is written.  Only the families in ``will_write``
    (``open_loop``, ``closed_loop``, ``planning``, ``curves``, ``baselines``, ``sweep``: the files ``NAME.*``
    and ``NAME_*``) are looked at; another part's files are never moved.  A family is moved when its
    ``NAME.json`` cannot be read or records no configuration, or when it differs from this run in a setting
    its results depend on (:func:`family_difference`: the configuration ``config_json``, compared as parsed
    JSON, and the entries of ``run``, e.g. ``{"seeds": [0, 1]}``).  A family made with the same settings stays
    where it is: this run writes the same results over it (all at once, with :func:`all_or_none`).  Nothing is
    deleted.  ``say`` (a callable taking one line) is told what was moved and why.  Returns the new paths of
    the moved files (all in one fresh folder), empty when nothing was moved.
    """
    out_dir = Path(out_dir)
    unknown = [f for f in will_write if f not in RESULT_FAMILIES]
    if unknown:
        raise ValueError(f"unknown result families {unknown}; expected some of {list(RESULT_FAMILIES)}")
    want = json.loads(config_json)
    to_move: list[tuple[str, list[Path], str]] = []
    for fam in will_write:
        files = family_files(out_dir, fam)
        if not files:
            continue
        try:
            why = family_difference(fam, _family_record(out_dir, fam), want, run)
        except ValueError as e:
            why = str(e)
        else:
            if why is None:
                continue
            why = f"made with other settings ({why})"
        to_move.append((fam, files, why))
    if not to_move:
        return []
    dest = _stale_folder(out_dir)
    moved = []
    for fam, files, why in to_move:
        for p in files:
            target = dest / p.name
            os.rename(p, target)
            moved.append(target)
        if say is not None:
            say(f"moved the earlier {fam} results ({', '.join(p.name for p in files)}) into {dest}: {why}")
    _fsync_dir(out_dir)
    return moved
