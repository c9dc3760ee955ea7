"""Run the code blocks of the documentation pages, by the rule of ``docs/contributing.md``.

This file is three things, and imports only the standard library so that each is quick:

* a library for the tests: :func:`blocks` (the fenced code blocks of a page, snippets expanded),
  :func:`small_args` (the small-size options the rule appends), :func:`make_scratch` (the folder a
  page runs in);
* the runner, ``python tests/docs_blocks.py run PAGE.md --scratch DIR``: every ``python`` and ``bash``
  block of the page in order, in ``DIR``; exit code 1 naming ``PAGE:LINE`` at the first failure;
* the shims, ``python tests/docs_blocks.py shim TOOL ARGS…``: the ``flatres``, ``python``, ``pip`` and
  ``mkdocs`` commands of the scratch folder's ``.venv/bin``, which apply the rule and then run the real
  program (``os.execv``);
* the warm server of a page, ``python tests/docs_blocks.py serve SOCKET``: it imports flatres once and runs
  each ``flatres`` command of the page in a fork of itself, with the command's stdin, stdout, stderr, folder
  and environment, which saves the seconds of importing torch per command (``FLATRES_DOCS_FORK=0``: every
  command in a fresh process).

The rule in short (the page says it in full): ``python`` blocks run in order in one interpreter,
sharing their names; ``bash`` blocks are lists of commands, one a line (``\\`` continues a line),
each of which must exit with 0 or with the code its comment names (``# … (exit code 3)``);
``flatres reproduce`` gets ``--seeds 1 --nmpc-seeds 1 --n-trajectories 50 --epochs 1 --duration 0.2
--jobs 1``, ``flatres sweep`` the same (without the sizes its grid sweeps), ``flatres train`` without
``--data`` gets ``--n-trajectories 50 --epochs 1``,
``flatres check`` gets ``--points 200`` (and with ``--properties`` also ``--examples 2``; ``python`` blocks run
under the hypothesis profile ``docs`` of 2 examples, which scales the property suite's default counts by 2/100),
``benchmarks/controller_latency.py`` gets ``--steps 20 --set
data.n_trajectories=50 --set train.epochs=1``; ``pip install`` installs into the scratch folder
(``--no-deps --no-build-isolation --upgrade --target DIR/site-packages``, on ``PYTHONPATH``);
``./run test`` only collects the suite; ``FLATRES_NMPC_JIT=0``.
"""

from __future__ import annotations

import hashlib
import os
import re
import shlex
import shutil
import subprocess
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: languages whose blocks are run
RUN = ("python", "bash")
#: languages of blocks that are shown, not run: program output, file contents, C
SHOWN = ("text", "toml", "json", "csv", "c")

#: appended to every ``flatres reproduce`` (``./run demo`` included)
SMALL_REPRODUCE = ["--seeds", "1", "--nmpc-seeds", "1", "--n-trajectories", "50", "--epochs", "1",
                   "--duration", "0.2", "--jobs", "1"]
#: appended to every ``flatres sweep``; and --n-trajectories 50 / --epochs 1 unless a --grid sweeps that key
SMALL_SWEEP = ["--seeds", "1", "--nmpc-seeds", "1", "--duration", "0.2", "--jobs", "1"]
#: appended to ``flatres train`` without ``--data`` (with it the command runs as written)
SMALL_TRAIN = ["--n-trajectories", "50", "--epochs", "1"]
#: appended to ``flatres check``
SMALL_CHECK = ["--points", "200"]
#: appended as well to ``flatres check --properties``: a few examples of each property
SMALL_PROPERTIES = ["--examples", "2"]
#: the hypothesis profile that ``python`` blocks (and the warm server) run under: the property suite's default
#: counts scaled by ``max_examples`` / 100 (at least one example each; ``flatres.testing.default_examples``)
DOCS_PROFILE, DOCS_MAX_EXAMPLES = "docs", 2
#: appended to ``benchmarks/controller_latency.py``
SMALL_LATENCY = ["--steps", "20", "--set", "data.n_trajectories=50", "--set", "train.epochs=1"]
#: appended to ``python -m pytest`` (what ``./run test`` runs): the suite is collected, not run
COLLECT_ONLY = ["--collect-only", "-q", "-p", "no:cacheprovider"]

#: the top-level entries of the repository a page sees: linked (read only by the pages) or copied
LINKED = ("framework", "plugins", "tests", "pyproject.toml", "run", "README.md", "LICENSE", "CHANGELOG.md",
          "CITATION.cff")
COPIED = ("docs", "examples", "benchmarks", "mkdocs.yml")
TOOLS = ("flatres", "python", "python3", "pip", "pip3", "mkdocs")


# --------------------------------------------------------------------------- reading the pages
@dataclass(frozen=True)
class Block:
    """One fenced code block: the page, the line of its opening fence (from 1), its language and its text
    (snippets expanded)."""

    page: Path
    line: int
    lang: str
    code: str

    @property
    def where(self) -> str:
        try:
            name = self.page.resolve().relative_to(ROOT)
        except ValueError:
            name = self.page
        return f"{name}:{self.line}"


_OPEN = re.compile(r"^(?P<indent>[ ]*)(?P<fence>`{3,}|~{3,})[ ]*(?P<info>[^`]*?)\s*$")
_SNIPPET = re.compile(r'^\s*-+8<-+\s+"(?P<spec>[^"]+)"\s*$')
_SECTION = re.compile(r"-+8<-+\s*\[(?P<kind>start|end):(?P<name>[\w-]+)\]")


def _language(info: str) -> str:
    word = info.split()[0] if info.split() else ""
    return word.strip("{}").lstrip(".")


def snippet(spec: str, base: Path = ROOT) -> str:
    """The text that ``pymdownx.snippets`` puts for ``--8<-- "spec"``: a whole file, or with ``file:name`` the
    lines between its ``--8<-- [start:name]`` and ``--8<-- [end:name]`` markers, dedented (``dedent_subsections``
    in mkdocs.yml: a method of a class is shown, and runs, as a function); marker lines are left out."""
    path, _, section = spec.partition(":")
    lines = (base / path).read_text(encoding="utf-8").splitlines()
    if section:
        inside, picked = False, []
        for ln in lines:
            m = _SECTION.search(ln)
            if m and m["name"] == section:
                inside = m["kind"] == "start"
                continue
            if inside:
                picked.append(ln)
        import textwrap

        lines = textwrap.dedent("\n".join(picked)).splitlines()
    return "\n".join(ln for ln in lines if not _SECTION.search(ln))


def blocks(page: Path, base: Path = ROOT) -> list[Block]:
    """The fenced code blocks of a Markdown page, in order, with snippet lines expanded (paths from ``base``)."""
    lines = page.read_text(encoding="utf-8").splitlines()
    out, i = [], 0
    while i < len(lines):
        m = _OPEN.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence = len(m["indent"]), m["fence"]
        close = re.compile(rf"^[ ]*{re.escape(fence[0])}{{{len(fence)},}}\s*$")
        body, j = [], i + 1
        while j < len(lines) and not close.match(lines[j]):
            ln = lines[j]
            body.append(ln[indent:] if not ln[:indent].strip() else ln.lstrip())
            j += 1
        if j == len(lines):
            raise ValueError(f"{page}:{i + 1}: a code block that is never closed")
        text = []
        for ln in body:
            s = _SNIPPET.match(ln)
            text.append(snippet(s["spec"], base) if s else ln)
        out.append(Block(page, i + 1, _language(m["info"]), "\n".join(text) + "\n"))
        i = j + 1
    return out


# --------------------------------------------------------------------------- the small-size rule
def small_args(tool: str, args: list[str], scratch: Path | None = None) -> list[str]:
    """The arguments a shim runs ``tool`` with: ``args`` plus the options of the rule (module docstring)."""
    args = list(args)
    if tool in ("python", "python3") and args[:2] == ["-m", "flatres.cli"]:
        return ["-m", "flatres.cli", *small_args("flatres", args[2:], scratch)]
    if tool == "flatres":
        cmd = next((a for a in args if not a.startswith("-")), None)
        if cmd == "reproduce":
            return args + SMALL_REPRODUCE
        if cmd == "sweep":
            grids = [args[i + 1].split("=", 1)[0] for i, a in enumerate(args[:-1]) if a == "--grid"]
            grids += [a.split("=", 1)[1].split("=", 1)[0] for a in args if a.startswith("--grid=")]
            extra = [] if "data.n_trajectories" in grids else ["--n-trajectories", "50"]
            extra += [] if "train.epochs" in grids else ["--epochs", "1"]
            return args + SMALL_SWEEP + extra
        if cmd == "train":
            return args if "--data" in args else args + SMALL_TRAIN
        if cmd == "check":
            return args + SMALL_CHECK + (SMALL_PROPERTIES if "--properties" in args else [])
        return args
    if tool in ("python", "python3"):
        if args and Path(args[0]).name == "controller_latency.py":
            return args + SMALL_LATENCY
        if args[:2] == ["-m", "pytest"]:
            return args + COLLECT_ONLY
        return args
    if tool in ("pip", "pip3"):
        if "install" in args:
            if scratch is None:
                raise ValueError("pip install needs the scratch folder")
            kept = [a for a in args if a not in ("-e", "--editable")]
            return kept + ["--no-deps", "--no-build-isolation", "--upgrade", "--target", str(scratch / "site-packages")]
        return args
    return args


def _shim(tool: str, args: list[str]) -> None:
    real = os.environ["FLATRES_DOCS_PYTHON"]
    scratch = Path(os.environ["FLATRES_DOCS_SCRATCH"])
    new = small_args(tool, args, scratch)
    if tool in ("python", "python3") and new[:2] == ["-m", "flatres.cli"]:
        tool, new = "flatres", new[2:]
    if tool == "flatres" and os.environ.get("FLATRES_DOCS_SERVER"):
        if new != args:
            print(f"docs: running {shlex.join(['flatres', *new])}", file=sys.stderr, flush=True)
        sys.exit(_through_server(os.environ["FLATRES_DOCS_SERVER"], new))
    if tool == "flatres":
        argv = [real, "-m", "flatres.cli", *new]
    elif tool in ("pip", "pip3"):
        argv = [real, "-m", "pip", *new]
    elif tool == "mkdocs":
        argv = [real, "-m", "mkdocs", *new]
    else:
        argv = [real, *new]
    if new != args:
        print(f"docs: running {shlex.join([tool, *new])}", file=sys.stderr, flush=True)
    os.execv(real, argv)


# --------------------------------------------------------------------------- the warm flatres process
#: imported once by the server, so that a forked command starts with them loaded (what a command would import)
WARM = ("flatres.cli", "flatres.api", "flatres.plugins", "flatres.train", "flatres.data", "flatres.admission",
        "flatres.experiments.reproduce", "flatres.experiments.closed_loop", "flatres.experiments.report",
        "flatres.control.flat", "flatres.control.nmpc", "matplotlib.pyplot")


def _through_server(sock_path: str, argv: list[str]) -> int:
    """Run ``flatres ARGV`` in a fork of the warm server: this process's stdin, stdout and stderr, working folder
    and environment are handed over; returns the command's exit code."""
    import json
    import socket
    import struct

    payload = json.dumps({"argv": argv, "cwd": os.getcwd(), "env": dict(os.environ)}).encode()
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.connect(sock_path)
        socket.send_fds(sock, [struct.pack("!I", len(payload))], [0, 1, 2])
        sock.sendall(payload)
        reply = b""
        while len(reply) < 4:
            chunk = sock.recv(4 - len(reply))
            if not chunk:
                print("docs: the flatres server closed the connection without an exit code", file=sys.stderr)
                return 1
            reply += chunk
    return struct.unpack("!i", reply)[0]


def _serve_one(conn) -> int:
    import json
    import socket
    import struct

    head, fds, _, _ = socket.recv_fds(conn, 4, 3)
    n = struct.unpack("!I", head)[0]
    data = b""
    while len(data) < n:
        data += conn.recv(n - len(data))
    msg = json.loads(data)
    for i, fd in enumerate(fds):
        os.dup2(fd, i)
        os.close(fd)
    os.chdir(msg["cwd"])
    os.environ.clear()
    os.environ.update(msg["env"])
    for entry in reversed([e for e in msg["env"].get("PYTHONPATH", "").split(os.pathsep) if e]):
        if entry not in sys.path:
            sys.path.insert(0, entry)
    sys.argv = ["flatres", *msg["argv"]]
    from flatres.cli import main

    try:
        code = main(msg["argv"])
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
    return int(code or 0)


def docs_profile() -> None:
    """Load the hypothesis profile :data:`DOCS_PROFILE` (a few examples per property), when hypothesis is installed."""
    try:
        from hypothesis import settings
    except ImportError:
        return
    settings.register_profile(DOCS_PROFILE, max_examples=DOCS_MAX_EXAMPLES, deadline=None)
    settings.load_profile(DOCS_PROFILE)


def serve(sock_path: str) -> None:
    """The warm server of a page: import flatres once, then run every ``flatres`` command of the page in a fork
    (``fork`` before any torch or CasADi work has started threads); one line ``ready`` on stdout when listening."""
    import importlib
    import signal
    import socket
    import struct

    for mod in WARM:
        importlib.import_module(mod)
    docs_profile()
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(sock_path)
    srv.listen(16)
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)            # the children reap themselves
    print("ready", flush=True)
    while True:
        conn, _ = srv.accept()
        if os.fork() == 0:
            srv.close()
            code = 1
            try:
                signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                code = _serve_one(conn)
            except BaseException:  # noqa: BLE001 - whatever happens, the client gets an exit code
                traceback.print_exc()
            finally:
                try:
                    conn.sendall(struct.pack("!i", code))
                finally:
                    os._exit(code)
        conn.close()


def start_server(scratch: Path, env: dict[str, str]) -> subprocess.Popen | None:
    """Start the warm server of a page (``FLATRES_DOCS_FORK=0``: none, every command is a fresh process)."""
    if env.get("FLATRES_DOCS_FORK", "1") == "0" or not hasattr(os, "fork"):
        return None
    sock = scratch / ".flatres-docs.sock"
    proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "serve", str(sock)], cwd=scratch, env=env,
                            stdout=subprocess.PIPE, text=True)
    if proc.stdout.readline().strip() != "ready":
        proc.kill()
        proc.wait()
        print("docs: the warm flatres server did not start; every command runs in a fresh process", file=sys.stderr)
        return None
    env["FLATRES_DOCS_SERVER"] = str(sock)
    return proc


# --------------------------------------------------------------------------- the scratch folder
def stamp(root: Path = ROOT) -> str:
    """What ``./run`` writes into ``.venv/.flatres-stamp``: the SHA-256 of ``pyproject.toml`` and ``run``."""
    return hashlib.sha256((root / "pyproject.toml").read_bytes() + (root / "run").read_bytes()).hexdigest()


def make_scratch(dest: Path, python: str = sys.executable) -> Path:
    """A folder that looks like the repository to a page: the sources linked, ``docs/``, ``examples/`` and
    ``benchmarks/`` copied (a page may write there), an empty ``results/``, and a ``.venv`` whose ``bin`` holds
    the shims (and whose stamp tells ``./run`` that it is current)."""
    dest.mkdir(parents=True, exist_ok=True)
    for name in LINKED:
        if (ROOT / name).exists():
            (dest / name).symlink_to(ROOT / name)
    for name in COPIED:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, symlinks=True,
                            ignore=shutil.ignore_patterns("__pycache__", "build", "*.egg-info"))
        elif src.exists():
            shutil.copy2(src, dest / name)
    (dest / "results").mkdir()
    (dest / "site-packages").mkdir()
    bindir = dest / ".venv" / "bin"
    bindir.mkdir(parents=True)
    env = f"FLATRES_DOCS_PYTHON={shlex.quote(python)} FLATRES_DOCS_SCRATCH={shlex.quote(str(dest))}"
    for tool in TOOLS:
        f = bindir / tool
        f.write_text(f"#!/bin/sh\n{env} exec {shlex.quote(python)} {shlex.quote(str(Path(__file__).resolve()))} "
                     f"shim {tool} \"$@\"\n")
        f.chmod(0o755)
    (bindir / "activate").write_text(f"export PATH={shlex.quote(str(bindir))}:\"$PATH\"\n")
    (dest / ".venv" / ".flatres-stamp").write_text(stamp() + "\n")
    return dest


def page_env(scratch: Path) -> dict[str, str]:
    """The environment of a page's commands: the shims first on ``PATH`` (as after ``. .venv/bin/activate``),
    the scratch ``site-packages`` on ``PYTHONPATH``, the NMPC's stage Function interpreted."""
    env = dict(os.environ)
    env["PATH"] = str(scratch / ".venv" / "bin") + os.pathsep + env.get("PATH", "")
    env["PYTHONPATH"] = os.pathsep.join([str(scratch / "site-packages")]
                                        + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env["FLATRES_NMPC_JIT"] = "0"
    env["MPLBACKEND"] = "Agg"
    env.pop("FLATRES_DOCS_SCRATCH", None)
    return env


# --------------------------------------------------------------------------- running a page
_EXIT = re.compile(r"#.*\(exit code (?P<code>\d+)\)\s*$")
_FORBIDDEN = re.compile(r"<<|^\s*(for|while|if|case|function)\b|\(\)\s*\{")


def commands(block: Block) -> list[tuple[int, str, int]]:
    """The commands of a ``bash`` block: (line in the page, command, expected exit code)."""
    out, lines = [], block.code.splitlines()
    i = 0
    while i < len(lines):
        start, cmd = i, lines[i]
        while cmd.endswith("\\") and i + 1 < len(lines):
            i += 1
            cmd = cmd[:-1] + " " + lines[i].strip()
        i += 1
        if not cmd.strip() or cmd.lstrip().startswith("#"):
            continue
        line = block.line + 1 + start
        if _FORBIDDEN.search(cmd):
            raise ValueError(f"{block.where}: line {line}: a bash block is a list of commands, one a line "
                             f"(no here-documents, loops, conditionals or functions): {cmd!r}")
        m = _EXIT.search(cmd)
        out.append((line, cmd, int(m["code"]) if m else 0))
    return out


def _bash_script(block: Block) -> str:
    page = block.where.rsplit(":", 1)[0]
    parts = ["set -o pipefail", "TIMEFORMAT='docs: %R s'"]
    for line, cmd, code in commands(block):
        parts.append(f"echo {shlex.quote(f'$ {cmd}')} >&2")
        parts.append(f"time {cmd}")
        msg = f"docs: {page}:{line}: exit code $rc, expected {code}: {cmd}"
        parts.append(f'rc=$?; if [ "$rc" -ne {code} ]; then echo "{_dq(msg)}" >&2; exit 1; fi')
    return "\n".join(parts) + "\n"


def _dq(text: str) -> str:
    """Escape for a double-quoted bash string, keeping ``$rc``."""
    return text.replace("\\", "\\\\").replace('"', '\\"').replace("`", "\\`").replace("$", "\\$").replace(
        "\\$rc", "$rc")


def run_page(page: Path, scratch: Path, base: Path = ROOT) -> int:
    """Run every ``python`` and ``bash`` block of ``page`` in order inside ``scratch`` (made by
    :func:`make_scratch`); 0 when all pass, 1 at the first failure (named ``PAGE:LINE``)."""
    env = page_env(scratch)
    todo = [b for b in blocks(page, base) if b.lang in RUN]
    server = start_server(scratch, env) if any(b.lang == "bash" for b in todo) else None
    try:
        return _run_blocks(page, scratch, env, todo)
    finally:
        if server is not None:
            server.terminate()
            server.wait()


def _run_blocks(page: Path, scratch: Path, env: dict[str, str], todo: list[Block]) -> int:
    os.environ.clear()
    os.environ.update(env)
    os.chdir(scratch)
    sys.path[:0] = [str(scratch / "site-packages")]
    if any(b.lang == "python" for b in todo):
        docs_profile()
    namespace: dict = {"__name__": "__main__"}
    for b in todo:
        print(f"docs: {b.where}: {b.lang} block", file=sys.stderr, flush=True)
        if b.lang == "python":
            try:
                code = compile("\n" * b.line + b.code, str(b.page), "exec")
                exec(code, namespace)  # noqa: S102 - running the page's example is the point
            except BaseException:  # noqa: BLE001 - report any failure of the example with its line
                traceback.print_exc()
                print(f"docs: {b.where}: the python block failed", file=sys.stderr)
                return 1
            sys.stdout.flush()
        else:
            proc = subprocess.run(["bash", "-c", _bash_script(b)], cwd=scratch, env=env)
            if proc.returncode != 0:
                print(f"docs: {b.where}: the bash block failed", file=sys.stderr)
                return 1
    print(f"docs: {page.name}: {len(todo)} blocks ran", file=sys.stderr)
    return 0


def main(argv: list[str]) -> int:
    if argv[:1] == ["shim"]:
        _shim(argv[1], argv[2:])
        return 0  # not reached: execv
    if argv[:1] == ["serve"] and len(argv) == 2:
        serve(argv[1])
        return 0
    if argv[:1] == ["run"] and len(argv) == 4 and argv[2] == "--scratch":
        return run_page(Path(argv[1]).resolve(), Path(argv[3]).resolve())
    print("usage: docs_blocks.py run PAGE.md --scratch DIR | shim TOOL ARGS...", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
