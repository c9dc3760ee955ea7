"""Progress of long work: a tqdm bar on a terminal, a plain line every few seconds otherwise.

A closed loop with an NMPC over 30 seeds runs for many minutes; when stderr is a file or a pipe
(a batch job, CI) a bar would print nothing useful, so :class:`Progress` writes lines such as
``flatres: quad2d paper: closed loop: 3/30 seeds (10 %), 1m12s elapsed, about 10m48s left``.

Every line starts with ``flatres: ``.  A line is printed when the count moves (at most every
``interval`` seconds) and, while nothing moves, by a heartbeat at least every ``interval`` seconds
(default 5, ``FLATRES_PROGRESS_INTERVAL``; never more than 10): a seed that trains for a minute or an
NMPC that compiles for half a minute is not silent.  The heartbeat line names every piece of work of
this process that is under way, outermost first, joined by `` | ``: the open :class:`Progress` counts
and the :func:`activity` phases, e.g. ``flatres: quad2d paper: closed loop: 0/2 seeds (0 %), 20s
elapsed | building the NMPC nmpc-paper (12s)``.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time

#: the longest time, in seconds, between two progress lines while work is under way
MAX_INTERVAL = 10.0

_lock = threading.RLock()
_active: list = []            # the open Progress objects and activity phases of this process, outermost first
_heart: dict = {}             # the heartbeat thread and its wake-up event, while there is work under way


def _fmt(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    m, s = divmod(seconds, 60)
    if m < 60:
        return f"{m}m{s:02d}s"
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m"


def default_interval() -> float:
    """The seconds between progress lines: ``FLATRES_PROGRESS_INTERVAL`` (default 5), at most
    :data:`MAX_INTERVAL`; a value that is not a positive number is refused naming the variable."""
    raw = os.environ.get("FLATRES_PROGRESS_INTERVAL", "5")
    try:
        v = float(raw)
    except ValueError:
        v = float("nan")
    if not v > 0:
        raise ValueError(f"FLATRES_PROGRESS_INTERVAL={raw!r}: expected a positive number of seconds")
    return min(v, MAX_INTERVAL)


def _emit(text: str) -> None:
    with _lock:
        _heart["last"] = time.monotonic()
    print(f"flatres: {text}", file=sys.stderr, flush=True)


class _Phase:
    """A piece of work without a count: an :func:`activity`, or with ``lines`` a whole :func:`command`."""

    def __init__(self, text: str, lines: bool = False):
        self.text, self.lines, self._t0 = text, lines, time.monotonic()
        self.interval = default_interval()

    def status(self, now: float) -> str:
        if self.lines:
            return f"{self.text}: {_fmt(now - self._t0)} elapsed"
        return f"{self.text} ({_fmt(now - self._t0)})"


def _lines(w) -> bool:
    return w.lines if isinstance(w, _Phase) else w.mode == "lines"


def _beat(stop: threading.Event, interval: float) -> None:
    """The heartbeat: every ``interval`` seconds without a line, one line of the work under way."""
    while not stop.wait(interval / 4):
        now = time.monotonic()
        with _lock:
            for w in [w for w in _active if isinstance(w, Progress) and not w._running()]:
                _active.remove(w)          # abandoned: its function has returned or raised without close()
            shown = [w for w in _active if _lines(w) or not isinstance(w, Progress)]
            if any(isinstance(w, Progress) for w in shown):
                shown = [w for w in shown if not (isinstance(w, _Phase) and w.lines)]   # the command: only alone
            if not any(_lines(w) for w in shown) or now - _heart.get("last", now) < interval:
                continue
            text = " | ".join(w.status(now) for w in shown)
        _emit(text)


def _push(work) -> None:
    with _lock:
        _active.append(work)
        if "thread" not in _heart:
            interval = min((w.interval for w in _active if _lines(w)), default=default_interval())
            stop = threading.Event()
            t = threading.Thread(target=_beat, args=(stop, interval), name="flatres-progress", daemon=True)
            _heart.update(thread=t, stop=stop, last=time.monotonic())
            t.start()


def _pop(work) -> None:
    with _lock:
        if work in _active:
            _active.remove(work)
        if not any(_lines(w) for w in _active) and "thread" in _heart:
            _heart.pop("stop").set()
            _heart.pop("thread")


def _lines_wanted() -> bool:
    """Whether this process shows progress lines: an open :class:`Progress` in ``lines`` mode."""
    with _lock:
        return any(_lines(w) for w in _active)


@contextlib.contextmanager
def activity(text: str):
    """A phase of work without a count (``with activity("building the NMPC nmpc-paper"): …``), named by the
    heartbeat lines while it lasts.  Outside an open :class:`Progress` that prints lines (a worker process, a
    terminal with a bar, ``--quiet``) it shows nothing."""
    if not _lines_wanted():
        yield
        return
    phase = _Phase(text)
    with _lock:
        _active.append(phase)
    try:
        yield
    finally:
        with _lock:
            if phase in _active:
                _active.remove(phase)


@contextlib.contextmanager
def command(text: str, quiet: bool = False):
    """A whole command (``with command("reproduce quad2d"): …``): while it runs with stderr not a terminal, the
    heartbeat prints ``flatres: TEXT: T elapsed`` whenever nothing else has printed a line for ``interval``
    seconds (the lines of an open :class:`Progress` take its place while there is one).  ``quiet``, or a
    terminal (whose bars would be broken by extra lines), shows nothing."""
    if quiet or sys.stderr.isatty():
        yield
        return
    phase = _Phase(text, lines=True)
    _push(phase)
    try:
        yield
    finally:
        _pop(phase)


def say(text: str) -> None:
    """One progress line, ``flatres: TEXT``, on stderr now (a message of the work under way, such as the NMPC's
    build from the cache); it counts as a line for the heartbeat."""
    _emit(text)


class Progress:
    """Counts ``total`` steps of ``unit``; ``mode`` ``"bar"`` (tqdm), ``"lines"`` or ``"off"``.

    ``mode=None`` chooses: a bar when stderr is a terminal, lines otherwise; ``FLATRES_PROGRESS_INTERVAL``
    sets the seconds between lines (default 5, at most 10).  In ``lines`` mode a line is printed when the
    count moves and at least every ``interval`` seconds while it does not (module docstring); :meth:`close`
    (or leaving the ``with`` block) ends it.
    """

    def __init__(self, total: int, desc: str, unit: str = "step", mode: str | None = None,
                 interval: float | None = None, leave: bool = True):
        if mode is None:
            mode = "bar" if sys.stderr.isatty() else "lines"
        if mode not in ("bar", "lines", "off"):
            raise ValueError(f"progress mode must be 'bar', 'lines' or 'off', got {mode!r}")
        self.total, self.desc, self.unit, self.mode = int(total), desc, unit, mode
        self.n = 0
        self.postfix = ""
        self.interval = default_interval() if interval is None else min(float(interval), MAX_INTERVAL)
        self._t0 = self._last = time.monotonic()
        self._bar = None
        self._closed = False
        caller = sys._getframe(1)
        self._owner = (threading.get_ident(), id(caller), caller.f_code)   # no reference to the frame itself
        if mode == "bar":
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self.total, desc=desc, unit=unit, leave=leave, mininterval=0.5)
        if mode == "lines":
            _push(self)

    @staticmethod
    def mode_of(progress: bool | str | None) -> str:
        """Map the ``progress`` argument of the experiment functions to a mode: ``None`` auto, ``False`` off,
        ``True`` a bar, or a mode name."""
        if progress is None:
            return "bar" if sys.stderr.isatty() else "lines"
        if progress is True:
            return "bar"
        if progress is False:
            return "off"
        return str(progress)

    def update(self, n: int = 1) -> None:
        """``n`` more steps done."""
        self.n += n
        if self._bar is not None:
            self._bar.update(n)
        elif self.mode == "lines":
            now = time.monotonic()
            if now - self._last >= self.interval or self.n >= self.total:
                self._last = now
                self._line(now)

    def set_postfix(self, **values) -> None:
        """Values shown after the count (the bar's postfix, or the end of the line)."""
        self.postfix = ", ".join(f"{k} {v}" for k, v in values.items())
        if self._bar is not None:
            self._bar.set_postfix(**values)

    def status(self, now: float) -> str:
        """The count as the lines show it: ``DESC: N/TOTAL UNITs (P %), T elapsed, about L left; POSTFIX``."""
        el = now - self._t0
        pct = 100.0 * self.n / self.total if self.total else 100.0
        left = f", about {_fmt(el * (self.total - self.n) / self.n)} left" if 0 < self.n < self.total else ""
        extra = f"; {self.postfix}" if self.postfix else ""
        return f"{self.desc}: {self.n}/{self.total} {self.unit}s ({pct:.0f} %), {_fmt(el)} elapsed{left}{extra}"

    def _running(self) -> bool:
        """Whether the function that made this count is still running (its frame is on its thread's stack)."""
        tid, fid, code = self._owner
        f = sys._current_frames().get(tid)
        while f is not None:
            if id(f) == fid and f.f_code is code:
                return True
            f = f.f_back
        return False

    def _line(self, now: float) -> None:
        _emit(self.status(now))

    def close(self) -> None:
        """Finish the bar, or stop this count's heartbeat lines."""
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()
        if self.mode == "lines":
            _pop(self)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
