"""Every ``python`` and ``bash`` block of the documentation runs, at small sizes, by the rule of
``docs/contributing.md`` (implemented in ``tests/docs_blocks.py``); every other block says what it is."""

import os
import subprocess
import sys
import textwrap
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from .docs_blocks import (
    ROOT,
    RUN,
    SHOWN,
    SMALL_CHECK,
    SMALL_LATENCY,
    SMALL_PROPERTIES,
    SMALL_REPRODUCE,
    SMALL_SWEEP,
    SMALL_TRAIN,
    blocks,
    commands,
    make_scratch,
    small_args,
    snippet,
)

DRIVER = Path(__file__).with_name("docs_blocks.py")


def doc_pages() -> list[Path]:
    """The hand-written and generated pages whose code blocks the rule covers (not the API reference)."""
    return sorted((ROOT / "docs").glob("*.md")) + sorted((ROOT / "docs" / "tutorials").glob("*.md"))


def _runnable(page: Path) -> bool:
    return any(b.lang in RUN for b in blocks(page))


RUNNABLE = [p for p in doc_pages() if _runnable(p)]

#: pages whose blocks do not follow the rule yet, with the reason; each is reported as an expected failure (not
#: run) until its blocks are fixed and it is taken off this list
NOT_YET: dict[str, str] = {}


def _param(page: Path):
    reason = NOT_YET.get(str(page.relative_to(ROOT / "docs")))
    marks = [pytest.mark.xfail(reason=reason, run=False)] if reason else []
    return pytest.param(page, marks=marks, id=str(page.relative_to(ROOT / "docs")))


def run_page(page: Path, tmp_path: Path, timeout: float = 1800, fork: bool = True) -> subprocess.CompletedProcess:
    scratch = make_scratch(tmp_path / "scratch")
    env = dict(os.environ, FLATRES_DOCS_FORK="1" if fork else "0")
    return subprocess.run([sys.executable, str(DRIVER), "run", str(page), "--scratch", str(scratch)],
                          capture_output=True, text=True, timeout=timeout, env=env)


def _tail(proc: subprocess.CompletedProcess, n: int = 60) -> str:
    return "\n".join((proc.stdout + "\n" + proc.stderr).splitlines()[-n:])


@pytest.fixture(scope="module")
def page_runs(request, tmp_path_factory):
    """The selected pages, started together and run two at a time (each in its own scratch folder); a test
    waits for its page."""
    selected = [item.callspec.params["page"] for item in request.session.items
                if item.originalname == "test_page_runs" and hasattr(item, "callspec")
                and str(item.callspec.params["page"].relative_to(ROOT / "docs")) not in NOT_YET]
    pool = ThreadPoolExecutor(max_workers=max(1, min(2, os.cpu_count() or 1)))
    futures = {page: pool.submit(run_page, page, tmp_path_factory.mktemp(page.stem)) for page in selected}
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


@pytest.mark.parametrize("page", [_param(p) for p in RUNNABLE])
def test_page_runs(page, page_runs):
    proc = page_runs[page].result()
    assert proc.returncode == 0, _tail(proc)
    n = sum(b.lang in RUN for b in blocks(page))
    assert f"{n} blocks ran" in proc.stderr


def test_the_tutorials_are_run():
    names = {p.name for p in RUNNABLE if str(p.relative_to(ROOT / "docs")) not in NOT_YET}
    for page in ("python-workflow.md", "recorded-data.md", "tuning.md", "plugins.md", "cli.md"):
        assert page in names, page


def test_every_block_says_what_it_is():
    """A block is run (``python``, ``bash``) or shown (``text``, ``toml``, …); a block without a language, or in
    another shell's (``sh``, ``console``), would be skipped silently, so it is refused."""
    bad = [f"{b.where}: {b.lang or '(no language)'}" for p in doc_pages() for b in blocks(p)
           if b.lang not in RUN + SHOWN]
    assert not bad, bad


def test_bash_blocks_are_command_lists():
    """Every bash block has commands, and none of them serves forever (the docs test would wait on it)."""
    for page in doc_pages():
        for b in blocks(page):
            if b.lang == "bash":
                assert commands(b), f"{b.where}: a bash block without a command"
                for line, cmd, _ in commands(b):
                    assert not any(s in cmd for s in ("--serve", "mkdocs serve", "http.server")), \
                        f"{b.where}: line {line} starts a server: show it in a text block"


# --------------------------------------------------------------------------- the rule itself
def test_small_size_options_follow_the_rule(tmp_path):
    assert small_args("flatres", ["reproduce", "quad2d", "--part", "all", "--seeds", "30", "--out", "d"]) == [
        "reproduce", "quad2d", "--part", "all", "--seeds", "30", "--out", "d", *SMALL_REPRODUCE]
    assert small_args("flatres", ["--debug", "train", "quad2d"]) == ["--debug", "train", "quad2d", *SMALL_TRAIN]
    assert small_args("flatres", ["train", "quad2d", "--data", "f.csv"]) == ["train", "quad2d", "--data", "f.csv"]
    assert small_args("flatres", ["check", "quad2d"]) == ["check", "quad2d", *SMALL_CHECK]
    assert small_args("flatres", ["check", "q", "--properties", "--examples", "5"])[-4:] == [
        *SMALL_CHECK, *SMALL_PROPERTIES]
    assert small_args("flatres", ["list"]) == ["list"]
    sweep = small_args("flatres", ["sweep", "quad2d", "--grid", "train.epochs=5,10", "--seeds", "5", "--part", "all"])
    assert sweep[-len(SMALL_SWEEP) - 2:] == [*SMALL_SWEEP, "--n-trajectories", "50"] and "--epochs" not in sweep
    sweep = small_args("flatres", ["sweep", "q", "--grid=data.n_trajectories=5,10", "--grid", "train.lr=1,2"])
    assert sweep[-len(SMALL_SWEEP) - 2:] == [*SMALL_SWEEP, "--epochs", "1"] and "--n-trajectories" not in sweep
    assert small_args("python", ["-m", "flatres.cli", "reproduce", "x"])[-len(SMALL_REPRODUCE):] == SMALL_REPRODUCE
    assert small_args("python", ["benchmarks/controller_latency.py", "--json", "j"])[-len(SMALL_LATENCY):] == \
        SMALL_LATENCY
    assert small_args("python", ["-m", "pytest", "-q"])[:3] == ["-m", "pytest", "-q"]
    assert "--collect-only" in small_args("python", ["-m", "pytest", "-q"])
    assert small_args("python", ["examples/make_quad2d_dataset.py"]) == ["examples/make_quad2d_dataset.py"]
    pip = small_args("pip", ["install", "-e", "docs/examples/flatres-dint"], tmp_path)
    assert pip[:2] == ["install", "docs/examples/flatres-dint"] and "-e" not in pip
    assert pip[pip.index("--target") + 1] == str(tmp_path / "site-packages") and "--no-deps" in pip
    # the argument values the rule appends are valid for the command line
    from flatres.cli import build_parser

    ns = build_parser().parse_args(["reproduce", "quad2d", "--part", "all", "--out", "d", *SMALL_REPRODUCE])
    assert (ns.seeds, ns.nmpc_seeds, ns.n_trajectories, ns.epochs, ns.jobs) == (1, 1, 50, 1, 1)


def test_blocks_and_snippets(tmp_path):
    (tmp_path / "inc.py").write_text("a = 1\n# --8<-- [start:two]\nb = 2\n# --8<-- [end:two]\n")
    page = tmp_path / "p.md"
    page.write_text(textwrap.dedent('''\
        Text.

        ```python
        --8<-- "inc.py"
        ```

        * item

            ```bash
            flatres list
            flatres check quad2d --box F=-2:15 \\
                --points 10   # singular (exit code 3)
            ```

        ```text
        output
        ```
        ~~~python
        --8<-- "inc.py:two"
        ~~~
        '''))
    bs = blocks(page, base=tmp_path)
    assert [(b.line, b.lang) for b in bs] == [(3, "python"), (9, "bash"), (15, "text"), (18, "python")]
    assert bs[0].code == "a = 1\nb = 2\n" and bs[3].code == "b = 2\n"
    assert commands(bs[1]) == [(10, "flatres list", 0),
                               (11, "flatres check quad2d --box F=-2:15  --points 10   # singular (exit code 3)", 3)]
    assert snippet("inc.py:two", tmp_path) == "b = 2"


def _fake_page(tmp_path, text: str) -> Path:
    page = tmp_path / "page.md"
    page.write_text(textwrap.dedent(text))
    return page


@pytest.mark.parametrize("body, message", [
    ("```python\nx = 1\nassert x == 2\n```\n", "page.md:1: the python block failed"),
    ("```bash\ntrue\nfalse\n```\n", "page.md:3: exit code 1, expected 0"),
    ("```bash\nbash -c 'exit 3'   # (exit code 3)\n```\n```bash\nbash -c 'exit 2'   # (exit code 3)\n```\n",
     "page.md:5: exit code 2, expected 3"),
    ("```bash\nfalse | cat\n```\n", "page.md:2: exit code 1, expected 0"),
])
def test_a_broken_page_fails_naming_its_line(tmp_path, body, message):
    proc = run_page(_fake_page(tmp_path, body), tmp_path, timeout=120, fork=False)
    assert proc.returncode == 1, _tail(proc)
    assert message in proc.stderr, _tail(proc)


@pytest.mark.parametrize("fork", [True, False], ids=["warm-server", "fresh-process"])
def test_flatres_commands_keep_their_exit_codes_streams_and_folder(tmp_path, fork):
    """A flatres command of a page (in a fork of the warm server, or in a fresh process) gets its stdin, stdout,
    folder and environment, and its exit code decides."""
    page = _fake_page(tmp_path, """\
        ```bash
        flatres config show quad2d --set train.epochs=3 > results/q.toml
        flatres config show quad2d | flatres config show quad2d --config-file /dev/stdin --set train.lr=2e-3 \\
            > results/r.toml
        flatres check nosuch   # unknown system (exit code 2)
        ```
        ```python
        import tomllib
        assert tomllib.loads(open("results/q.toml").read())["train"]["epochs"] == 3
        assert tomllib.loads(open("results/r.toml").read())["train"]["lr"] == 0.002
        ```
        ```bash
        flatres list --no-such-option
        ```
        """)
    proc = run_page(page, tmp_path, timeout=300, fork=fork)
    assert proc.returncode == 1, _tail(proc)
    assert "page.md:13: exit code 2, expected 0: flatres list --no-such-option" in proc.stderr, _tail(proc)
    assert "unknown system" in proc.stderr or "known systems" in proc.stderr, _tail(proc)


def test_a_page_shares_names_and_sees_the_shims(tmp_path):
    page = _fake_page(tmp_path, """\
        ```python
        import pathlib
        answer = 42
        ```
        ```bash
        pip --version
        echo "$PYTHONPATH" > results/pythonpath.txt
        ```
        ```python
        assert answer == 42
        assert pathlib.Path("results/pythonpath.txt").read_text().strip().split(":")[0].endswith("site-packages")
        assert pathlib.Path("docs/index.md").is_file() and pathlib.Path(".venv/bin/flatres").is_file()
        ```
        """)
    proc = run_page(page, tmp_path, timeout=120)
    assert proc.returncode == 0, _tail(proc)
    assert "3 blocks ran" in proc.stderr
