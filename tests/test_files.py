"""Files a run writes (flatres.files): modes, atomicity, the run lock, stale results, a writable --out."""

import json
import os
import socket
import stat
import subprocess
import sys
import textwrap

import pytest

from flatres.errors import FlatresError, UsageError
from flatres.files import (
    LOCK_NAME,
    RunLock,
    atomic_file,
    check_writable_dir,
    current_umask,
    retire_stale,
    write_atomic,
)


@pytest.fixture
def umask():
    """Set the process umask for one test and restore it afterwards."""
    old = os.umask(0o022)
    os.umask(old)

    def set_(mask):
        os.umask(mask)

    yield set_
    os.umask(old)


def _mode(p):
    return stat.S_IMODE(p.stat().st_mode)


# --------------------------------------------------------------------------- write_atomic
def test_current_umask_reads_the_mask_without_changing_it(umask):
    umask(0o027)
    assert current_umask() == 0o027
    assert current_umask() == 0o027


def test_write_atomic_gives_the_mode_open_would_give(tmp_path, umask):
    umask(0o022)
    p = write_atomic(tmp_path / "a" / "r.json", '{"x": 1}')
    assert p.read_text() == '{"x": 1}' and _mode(p) == 0o644
    umask(0o027)
    q = write_atomic(tmp_path / "r.md", b"bytes")
    assert q.read_bytes() == b"bytes" and _mode(q) == 0o640
    # an explicit mode wins, and replacing a file takes the new mode
    write_atomic(q, "again", mode=0o600)
    assert q.read_text() == "again" and _mode(q) == 0o600
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a", "r.md"]


def test_a_failing_write_leaves_no_partial_file(tmp_path):
    p = tmp_path / "closed_loop.json"
    with pytest.raises(RuntimeError, match="disk on fire"):
        with atomic_file(p) as fh:
            fh.write(b"partial")
            raise RuntimeError("disk on fire")
    assert list(tmp_path.iterdir()) == []  # neither the file nor a temporary file
    write_atomic(p, "old")
    with pytest.raises(RuntimeError):
        with atomic_file(p) as fh:
            fh.write(b"new but incomplete")
            raise RuntimeError("interrupted")
    assert p.read_text() == "old" and [x.name for x in tmp_path.iterdir()] == ["closed_loop.json"]
    with pytest.raises(TypeError, match="bytes or str"):
        write_atomic(tmp_path / "n.json", {"not": "bytes"})
    assert not (tmp_path / "n.json").exists()


def test_write_atomic_is_reexported_by_reproduce():
    from flatres.experiments import reproduce
    from flatres.files import write_atomic as wa

    assert reproduce.write_atomic is wa


# --------------------------------------------------------------------------- check_writable_dir
def test_check_writable_dir_creates_parents(tmp_path):
    p = check_writable_dir(tmp_path / "a" / "b")
    assert p.is_dir() and list(p.iterdir()) == []  # the probe file is gone


def test_check_writable_dir_refuses_a_file(tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(UsageError, match=r"--out .*f: cannot create or write \(it exists and is not a folder\)"):
        check_writable_dir(f)
    with pytest.raises(UsageError, match="cannot create or write"):
        check_writable_dir(f / "sub")


def test_check_writable_dir_refuses_an_unwritable_folder(tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    try:
        if os.access(d, os.W_OK):
            pytest.skip("running as a user for whom chmod 0500 does not remove write access (root)")
        with pytest.raises(UsageError, match=r"--out .*ro: cannot create or write \(Permission denied\)"):
            check_writable_dir(d)
        with pytest.raises(UsageError, match=r"--out .*sub: cannot create or write \(Permission denied\)"):
            check_writable_dir(d / "sub")
    finally:
        d.chmod(0o700)


def test_check_writable_dir_reports_the_os_reason(tmp_path, monkeypatch):
    """The same refusal when the OS says no (this path runs also as root, where chmod cannot)."""
    import errno

    import flatres.files as files

    def denied(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(files.tempfile, "mkstemp", denied)
    with pytest.raises(UsageError, match=r"--out .*w: cannot create or write \(Permission denied\)"):
        check_writable_dir(tmp_path / "w")
    monkeypatch.undo()

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.Path, "mkdir", full)
    with pytest.raises(UsageError, match=r"--out .*x: cannot create or write \(No space left on device\)"):
        check_writable_dir(tmp_path / "x")


# --------------------------------------------------------------------------- RunLock
def _fake_lock(out, pid, command="flatres reproduce quad2d", host=None, started_epoch=None):
    out.mkdir(parents=True, exist_ok=True)
    info = {"pid": pid, "host": host or socket.gethostname(), "command": command, "started": "2026-01-01T00:00:00Z"}
    if started_epoch is not None:
        info["started_epoch"] = started_epoch
    (out / LOCK_NAME).write_text(json.dumps(info))
    return info


def test_lock_is_taken_recorded_and_released(tmp_path, umask):
    umask(0o022)
    out = tmp_path / "out"
    with RunLock(out, command="flatres reproduce quad2d --part all"):
        info = json.loads((out / LOCK_NAME).read_text())
        assert info["pid"] == os.getpid() and info["host"] == socket.gethostname()
        assert info["command"] == "flatres reproduce quad2d --part all" and info["started"].endswith("Z")
        assert _mode(out / LOCK_NAME) == 0o644
        with pytest.raises(FlatresError, match=f"PID {os.getpid()}"):  # a second run in this process, too
            RunLock(out).acquire()
    assert not (out / LOCK_NAME).exists()
    with pytest.raises(ValueError, match="boom"):
        with RunLock(out):
            raise ValueError("boom")
    assert not (out / LOCK_NAME).exists()  # released on an exception


def test_lock_of_a_live_process_is_refused_naming_its_pid(tmp_path):
    out = tmp_path / "out"
    ppid = os.getppid()  # alive, and started before this lock
    _fake_lock(out, ppid, command="flatres reproduce quad2d --seeds 10")
    with pytest.raises(FlatresError, match=rf"in use by another flatres run \(PID {ppid} on host .*"
                                           r"command 'flatres reproduce quad2d --seeds 10'"):
        with RunLock(out, command="second"):
            pass
    assert json.loads((out / LOCK_NAME).read_text())["pid"] == ppid  # left alone


def test_lock_held_by_another_process_is_refused(tmp_path):
    out = tmp_path / "out"
    child = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys
            from flatres.files import RunLock
            with RunLock({str(out)!r}, command="flatres train quad2d"):
                print("locked", flush=True)
                sys.stdin.readline()
        """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "locked"
        with pytest.raises(FlatresError, match=rf"PID {child.pid} .*command 'flatres train quad2d'"):
            RunLock(out).acquire()
    finally:
        child.communicate("\n", timeout=60)
    assert child.returncode == 0 and not (out / LOCK_NAME).exists()
    with RunLock(out):  # free again
        pass


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path, capsys):
    out = tmp_path / "out"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # reaped: its PID no longer exists
    _fake_lock(out, dead.pid, command="flatres reproduce unicycle")
    with RunLock(out, command="new run"):
        assert json.loads((out / LOCK_NAME).read_text())["command"] == "new run"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "taking over the stale lock" in err[0] and f"PID {dead.pid}" in err[0] and "no longer exists" in err[0]
    assert not (out / LOCK_NAME).exists() and not [p for p in out.iterdir() if p.name.startswith(LOCK_NAME)]


def test_lock_naming_this_pid_but_not_taken_here_is_stale(tmp_path, capsys):
    out = tmp_path / "out"
    _fake_lock(out, os.getpid())  # a previous process that had the same PID (containers reuse PIDs)
    with RunLock(out):
        pass
    assert "stale lock" in capsys.readouterr().err


def test_lock_of_another_host_is_refused_naming_the_host(tmp_path):
    out = tmp_path / "out"
    _fake_lock(out, 1, host="elsewhere.example")
    with pytest.raises(FlatresError, match="PID 1 on host elsewhere.example"):
        RunLock(out).acquire()


def test_unreadable_lock_is_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).write_text("{ not json")
    with pytest.raises(FlatresError, match="cannot be read; if no other flatres run uses this folder"):
        RunLock(out).acquire()


# --------------------------------------------------------------------------- retire_stale
CFG_A = {"system": "quad2d", "name": "paper", "data": {"n_trajectories": 80}}
CFG_B = {"system": "quad2d", "name": "paper", "data": {"n_trajectories": 100}}


def _family(out, name, config=None, json_text=None, exts=("json", "md", "png")):
    for ext in exts:
        if ext == "json":
            text = json_text if json_text is not None else json.dumps({"system": "quad2d", "config": config})
            (out / f"{name}.json").write_text(text)
        else:
            (out / f"{name}.{ext}").write_text(f"{name} {ext}")


def test_retire_stale_moves_only_this_runs_families_made_otherwise(tmp_path):
    out = tmp_path / "out"
    (out / "models").mkdir(parents=True)
    (out / "models" / "paper-seed0.pt").write_text("ckpt")
    (out / "notes.txt").write_text("mine")
    _family(out, "open_loop", CFG_B)                       # this run writes it, other settings: moved
    _family(out, "closed_loop", CFG_A, exts=("json", "md", "png", "seed0.png"))  # this run writes it, same: kept
    _family(out, "planning", CFG_B)                        # another part's: never moved
    _family(out, "curves", json_text="{ truncated")        # another part's, even unreadable: never moved
    _family(out, "sweep", exts=("md", "png"))              # this run writes it, no JSON at all: moved
    config_json = json.dumps(CFG_A, indent=3, sort_keys=True)  # compared parsed, not as text
    said = []
    moved = retire_stale(out, ["open_loop", "closed_loop", "sweep"], config_json, say=said.append)
    dests = {p.parent for p in moved}
    assert len(dests) == 1
    dest = dests.pop()
    assert dest.parent == out / "stale" and dest.name.endswith("Z")
    assert sorted(p.name for p in moved) == ["open_loop.json", "open_loop.md", "open_loop.png", "sweep.md",
                                             "sweep.png"]
    assert (dest / "open_loop.md").read_text() == "open_loop md"  # moved, not rewritten or deleted
    assert sorted(p.name for p in out.iterdir()) == [
        "closed_loop.json", "closed_loop.md", "closed_loop.png", "closed_loop.seed0.png", "curves.json", "curves.md",
        "curves.png", "models", "notes.txt", "planning.json", "planning.md", "planning.png", "stale"]
    assert (out / "models" / "paper-seed0.pt").read_text() == "ckpt"
    assert said == [f"moved the earlier open_loop results (open_loop.json, open_loop.md, open_loop.png) into {dest}: "
                    "made with other settings (data.n_trajectories: 100 before, 80 now)",
                    f"moved the earlier sweep results (sweep.md, sweep.png) into {dest}: there is no readable "
                    "sweep.json"]
    # nothing left to retire: no new folder
    assert retire_stale(out, [], json.dumps(CFG_A)) == []
    assert retire_stale(out, ["closed_loop"], json.dumps(CFG_A)) == []  # the same settings: rewritten in place
    assert len(list((out / "stale").iterdir())) == 1
    # an unreadable family of this run is retired
    again = retire_stale(out, ["curves"], json.dumps(CFG_A))
    assert sorted(p.name for p in again) == ["curves.json", "curves.md", "curves.png"]
    assert len(list((out / "stale").iterdir())) == 2 and again[0].parent != dest


def test_retire_stale_on_a_new_folder_and_bad_family(tmp_path):
    assert retire_stale(tmp_path / "nothing-yet", ["open_loop", "closed_loop"], "{}") == []
    assert not (tmp_path / "nothing-yet").exists()
    with pytest.raises(ValueError, match="unknown result families \\['open-loop'\\]"):
        retire_stale(tmp_path, ["open-loop"], "{}")
