"""Progress lines (``flatres.progress``) when stderr is not a terminal: one prefix, and a line at least every
``interval`` seconds while work is under way, naming it; none once it is over or abandoned."""

import re
import time

import pytest

from flatres import progress as pg


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln]


def test_a_count_that_does_not_move_still_prints_lines(capsys):
    with pg.Progress(3, "quad2d paper: closed loop", "seed", mode="lines", interval=0.2) as bar:
        time.sleep(1.1)                     # one seed that takes long: no update
        with pg.activity("building the NMPC nmpc-paper"):
            time.sleep(0.7)
        bar.update(3)
    time.sleep(0.5)                         # after the end: silent
    lines = _lines(capsys.readouterr().err)
    assert all(ln.startswith("flatres: ") for ln in lines), lines
    idle = [ln for ln in lines if "0/3 seeds" in ln]
    assert len(idle) >= 4, lines
    assert any(re.search(r"0/3 seeds .* \| building the NMPC nmpc-paper \(\d+s\)$", ln) for ln in idle), lines
    assert lines[-1].startswith("flatres: quad2d paper: closed loop: 3/3 seeds (100 %)"), lines


def test_an_abandoned_count_falls_silent(capsys):
    def fails():
        pg.Progress(2, "abandoned", "seed", mode="lines", interval=0.2)
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        fails()
    time.sleep(0.8)
    assert "abandoned" not in capsys.readouterr().err


def test_a_command_alone_says_how_long_it_has_run(capsys, monkeypatch):
    monkeypatch.setenv("FLATRES_PROGRESS_INTERVAL", "0.2")
    with pg.command("reproduce quad2d"):
        time.sleep(0.9)
    with pg.command("reproduce quad2d", quiet=True):
        time.sleep(0.5)
    lines = _lines(capsys.readouterr().err)
    assert 2 <= len(lines) <= 6 and all(re.fullmatch(r"flatres: reproduce quad2d: \ds elapsed", ln) for ln in lines)


def test_the_interval_is_checked_and_capped(monkeypatch):
    monkeypatch.setenv("FLATRES_PROGRESS_INTERVAL", "60")
    assert pg.default_interval() == pg.MAX_INTERVAL == 10.0
    monkeypatch.setenv("FLATRES_PROGRESS_INTERVAL", "soon")
    with pytest.raises(ValueError, match="FLATRES_PROGRESS_INTERVAL='soon'"):
        pg.default_interval()
