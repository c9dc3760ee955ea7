"""Progress of long work: a tqdm bar on a terminal, a plain line every few seconds otherwise.

A closed loop with an NMPC over 30 seeds runs for many minutes; when stderr is a file or a pipe
(a batch job, CI) a bar would print nothing useful, so :class:`Progress` writes one line such as
``flatres: quad2d paper: closed loop: 3/30 seeds (10 %), 1m12s elapsed, about 10m48s left`` at most
every ``interval`` seconds, and one at the end.
"""

from __future__ import annotations

import os
import sys
import time


def _fmt(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    m, s = divmod(seconds, 60)
    if m < 60:
        return f"{m}m{s:02d}s"
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m"


class Progress:
    """Counts ``total`` steps of ``unit``; ``mode`` ``"bar"`` (tqdm), ``"lines"`` or ``"off"``.

    ``mode=None`` chooses: a bar when stderr is a terminal, lines otherwise; ``FLATRES_PROGRESS_INTERVAL``
    sets the seconds between lines (default 5).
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
        self.interval = float(os.environ.get("FLATRES_PROGRESS_INTERVAL", 5.0)) if interval is None else interval
        self._t0 = self._last = time.monotonic()
        self._bar = None
        if mode == "bar":
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self.total, desc=desc, unit=unit, leave=leave, mininterval=0.5)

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

    def _line(self, now: float) -> None:
        el = now - self._t0
        pct = 100.0 * self.n / self.total if self.total else 100.0
        left = f", about {_fmt(el * (self.total - self.n) / self.n)} left" if 0 < self.n < self.total else ""
        extra = f"; {self.postfix}" if self.postfix else ""
        print(f"flatres: {self.desc}: {self.n}/{self.total} {self.unit}s ({pct:.0f} %), {_fmt(el)} elapsed{left}"
              f"{extra}", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Finish the bar."""
        if self._bar is not None:
            self._bar.close()
