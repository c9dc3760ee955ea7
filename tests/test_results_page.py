"""``docs/make_results.py`` turns result folders of ``flatres reproduce`` into the results page: the tables and
figures copied into ``docs/results/``, a summary like the README's with the published figures only beside runs
that follow the protocol, each run's command, and a page that ``mkdocs build --strict`` accepts."""

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from flatres.cli import main

from .docs_blocks import ROOT


def _make_results():
    spec = importlib.util.spec_from_file_location("make_results", ROOT / "docs" / "make_results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A real ``reproduce --part all`` at the smallest sizes (its numbers mean nothing; the files are real)."""
    out = tmp_path_factory.mktemp("runs") / "tiny"
    mp = pytest.MonkeyPatch()
    mp.setenv("FLATRES_NMPC_JIT", "0")
    try:
        assert main(["reproduce", "quad2d", "--part", "all", "--seeds", "1", "--nmpc-seeds", "1", "--n-trajectories",
                     "50", "--epochs", "1", "--duration", "0.2", "--jobs", "1", "--out", str(out)]) == 0
    finally:
        mp.undo()
    return out


def test_the_committed_page_is_the_scripts_output():
    """docs/results.md is written by the script: either its "not yet generated" page, or a page whose figures are
    all in docs/results/."""
    mr = _make_results()
    text = (ROOT / "docs" / "results.md").read_text(encoding="utf-8")
    assert mr.HEADER in text
    if "**Not yet generated.**" in text:
        assert text == mr.page([], [])
    else:
        for img in __import__("re").findall(r"\]\((results/[^)]+\.png)\)", text):
            assert (ROOT / "docs" / img).is_file(), img


def test_page_from_a_tiny_run(tiny_run, tmp_path, capsys):
    mr = _make_results()
    docs = tmp_path / "docs"
    assert mr.main([str(tiny_run), "--docs", str(docs)]) == 0
    text = (docs / "results.md").read_text(encoding="utf-8")
    ol = json.loads((tiny_run / "open_loop.json").read_text())
    cl = json.loads((tiny_run / "closed_loop.json").read_text())
    # each run's recorded command, with the repository's results/NAME for its --out, wrapped at 88 columns; its
    # tables and figures, each linked to its full size
    for cmd in (ol["command"], cl["command"]):
        assert "\n".join(mr.wrap_command(mr.portable_command(cmd, "tiny"))) in text
    assert str(tiny_run) not in text and "--out results/tiny" in text
    assert all(len(ln) <= 88 for ln in text.split("```text\n", 2)[2].split("```")[0].splitlines())
    assert "[![Closed loop of tiny](results/tiny/closed_loop.png)](results/tiny/closed_loop.png)" in text
    for name in ("open_loop.md", "open_loop.png", "closed_loop.md", "closed_loop.png"):
        assert (docs / "results" / "tiny" / name).read_bytes() == (tiny_run / name).read_bytes()
    assert "![Open loop of tiny](results/tiny/open_loop.png)" in text
    assert "| circle | nominal |" in text and "| lemniscate | nmpc |" in text
    # a run at other sizes than the protocol's gets no published figure, and says why
    assert "paper, Table 1" not in text.split("## Closed loop: summary")[0]
    assert "not comparable with the published figures" in text
    assert ol["protocol_differences"][0] in text
    # the summary's numbers are the JSON's
    row = next(r for r in ol["rows"] if (r["reference"], r["model"]) == ("circle", "true"))
    assert f"| circle | true | {mr._fmt(row['error_mean'])} |" in text
    # a second run replaces the page and the figures; a folder that is not a run is refused, naming it
    assert mr.main(["--docs", str(docs)]) == 0
    assert not (docs / "results" / "tiny").exists()
    assert "**Not yet generated.**" in (docs / "results.md").read_text(encoding="utf-8")
    assert mr.main([str(tmp_path), "--docs", str(docs)]) == 2
    assert f"{tmp_path}: neither open_loop.json nor closed_loop.json" in capsys.readouterr().err


def test_published_figures_only_beside_comparable_runs(tiny_run, tmp_path):
    """Two runs: the tiny one, and its copy marked as following the protocol; the paper's columns come from the
    second only, with the values of its configuration's paper_figures."""
    mr = _make_results()
    other = tmp_path / "protocol"
    shutil.copytree(tiny_run, other, ignore=shutil.ignore_patterns("models", ".flatres.lock"))
    for stem in ("open_loop", "closed_loop"):
        f = other / f"{stem}.json"
        res = json.loads(f.read_text())
        res["protocol_differences"] = []
        f.write_text(json.dumps(res))
    runs = mr.load_runs([tiny_run, other])
    text = "\n".join(mr.summary(runs, "open_loop", "model"))
    header = next(ln for ln in text.splitlines() if ln.startswith("| reference |"))
    assert "`tiny` (paper)" in header and "`protocol` (paper)" in header and "paper, Table 1" in header
    figs = json.loads((other / "open_loop.json").read_text())["config"]["paper_figures"]
    t1 = next(p for p in figs if p["source"] == "paper, Table 1" and (p["reference"], p["model"]) == ("circle",
                                                                                                    "learned"))
    assert f"{mr._fmt(t1['mean'])} ± {mr._fmt(t1['std'])}" in next(
        ln for ln in text.splitlines() if ln.startswith("| circle | learned |"))
    closed = "\n".join(mr.summary(runs, "closed_loop", "controller"))
    assert "paper, Table 2" in closed and "flat-learned: time per update (median)" in closed
    with pytest.raises(mr.ResultsError, match="same name"):
        mr.load_runs([tiny_run, tiny_run])


def test_generated_page_builds_strictly(tiny_run, tmp_path):
    pytest.importorskip("material")
    site_src = tmp_path / "src"
    site_src.mkdir()
    shutil.copy2(ROOT / "mkdocs.yml", site_src / "mkdocs.yml")
    shutil.copytree(ROOT / "docs", site_src / "docs", symlinks=True)
    (site_src / "framework").symlink_to(ROOT / "framework")
    mr = _make_results()
    assert mr.main([str(tiny_run), "--docs", str(site_src / "docs")]) == 0
    mkdocs = Path(sys.executable).parent / "mkdocs"
    proc = subprocess.run([str(mkdocs), "build", "--strict", "--site-dir", str(tmp_path / "site")], cwd=site_src,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    html = (tmp_path / "site" / "results" / "index.html").read_text(encoding="utf-8")
    assert 'src="../results/tiny/open_loop.png"' in html or 'src="tiny/open_loop.png"' in html, html[:2000]
    assert (tmp_path / "site" / "results" / "tiny" / "open_loop.png").is_file()
    assert not (tmp_path / "site" / "results" / "tiny" / "open_loop").exists()   # the copied tables are no pages


def test_the_tables_accents_become_math_on_the_page():
    """A run's table writes ``Ψ̂`` (a combining circumflex, which the site draws on the wrong letter); the page has
    ``$\\hat{\\Psi}$`` for KaTeX instead, and code spans keep what the program printed."""
    mr = _make_results()
    text = mr._math_accents("relative to u_ref = Ψ̂(jet_ref), `Φ̂(jet)` and x̂")
    assert text == "relative to u_ref = $\\hat{\\Psi}$(jet_ref), `Φ̂(jet)` and $\\hat{x}$"
    assert mr._math_accents("no accents here") == "no accents here"


def test_the_run_tables_print_plain_numbers(tiny_run):
    """The tables of a run print configuration values as a reader writes them: no float noise
    (``10.791000000000002``), no numpy reprs (``np.float64(1.0)``), boxes as products of intervals, no empty
    lines in the configuration."""
    import re

    for name in ("open_loop.md", "closed_loop.md"):
        text = (tiny_run / name).read_text(encoding="utf-8")
        assert "np.float" not in text and "np.int" not in text, name
        assert not re.search(r"\d\.\d{9,}", text), re.search(r"\d\.\d{9,}", text)[0]
        assert "* parameters: \n" not in text and "\n* parameters:\n" not in text
    ol = (tiny_run / "open_loop.md").read_text(encoding="utf-8")
    assert re.search(r"x0 in \[[^]]+\] × \[", ol) and re.search(r"u in \[[^]]+\] × \[", ol), ol
    assert "in m, τ = 0.01 s" in ol


def test_report_number_helpers():
    import numpy as np

    from flatres.experiments.report import _box, _plain, _sig, _unit

    assert _plain([8.829, -0.5]) == "[8.829, -0.5]" and _plain(10.791000000000002) == "10.791"
    assert _plain({"mass": np.float64(1.0), "n": np.int64(3), "on": True}) == "{mass: 1, n: 3, on: true}"
    assert _box([8.829, -0.5], [10.791000000000002, 0.5]) == "[8.829, 10.791] × [-0.5, 0.5]"
    assert [_sig(x) for x in (0.002521, 6.14e-04, 2.46e-12, 0.3127)] == ["0.00252", "0.000614", "2.46e-12", "0.313"]
    assert _unit(["m", "m"]) == " m" and _unit(["m", "rad"]) == "" and _unit(["", ""]) == ""


def test_paths_are_drawn_in_space_when_the_flat_output_starts_with_a_position():
    """A flat output whose first three components share a unit of length (a 3D quadrotor's ``(p, ψ)``) is drawn
    as a 3D path with equal scales; a planar one stays in the plane, and three angles are drawn against time."""
    from types import SimpleNamespace

    import matplotlib.pyplot as plt
    import numpy as np

    from flatres.experiments.report import _draw

    t = np.linspace(0.0, 6.8, 200)
    circle = np.stack([1.5 * np.cos(1.85 * t), 1.5 * np.sin(1.85 * t), 1.0 + 0 * t, 0.5 * np.sin(1.85 * t)], 1)
    kinds = {}
    for units, y in ((["m", "m", "m", "rad"], circle), (["m", "m"], circle[:, :2]), (["rad"] * 3, circle[:, 1:])):
        fig, axes = plt.subplots(1, 2, squeeze=False)
        res = SimpleNamespace(flat_output_units=units, flat_output=[f"y{i}" for i in range(len(units))])
        ax = _draw(axes[0][0], [("reference", y, dict(color="k")), ("run", y + 0.01, dict(color="b"))], res, 0.01)
        kinds[len(units)] = (ax.name, ax.get_xlabel(), [len(line.get_xdata()) for line in ax.get_lines()])
        if ax.name == "3d":  # equal scales: the box's aspect is the paths' extents, a flat z opened to a tenth
            box = np.asarray(ax.get_box_aspect())
            assert box[0] == pytest.approx(box[1], rel=1e-3) and box[2] == pytest.approx(0.1 * box[0], rel=1e-3)
            assert axes[0][0] not in fig.axes and ax in fig.axes  # drawn in the place of the 2D axes
        plt.close(fig)
    assert kinds[4][0] == "3d" and kinds[4][1] == "y0 (m)"
    assert kinds[2][0] == "rectilinear" and kinds[2][1] == "y0 (m)"
    assert kinds[3][0] == "rectilinear" and kinds[3][1] == "t (s)"


def test_closed_loop_rows_say_where_the_error_is(tiny_run):
    """Each closed-loop row's ``error_by_output`` (mean |y_j − y_ref,j| per flat output) bounds its error
    e = mean ‖y − y_ref‖ from both sides (max_j ≤ e ≤ Σ_j, one seed), and the Markdown tabulates it."""
    res = json.loads((tiny_run / "closed_loop.json").read_text(encoding="utf-8"))
    rows = [r for r in res["rows"] + res["true_model_rows"] if r["diverged"] == 0]
    assert rows
    for r in rows:
        parts = r["error_by_output"]
        assert len(parts) == len(res["flat_output"]) and min(parts) >= 0
        assert max(parts) <= r["error_mean"] * (1 + 1e-12) <= sum(parts) * (1 + 1e-12), r
    md = (tiny_run / "closed_loop.md").read_text(encoding="utf-8")
    assert "Where the error is" in md and f"| {rows[0]['reference']} | {rows[0]['controller']} |" in md


def test_closed_loop_rows_are_set_against_their_noise_floor(tiny_run):
    """Each LQG flatness row's error over its design's predicted noise-driven spread σ_y is printed, the ratio from
    the JSON's own numbers; a row within NOISE_FLOOR_FACTOR of σ_y is named as at the noise floor, and only such."""
    from flatres.experiments.report import NOISE_FLOOR_FACTOR

    res = json.loads((tiny_run / "closed_loop.json").read_text(encoding="utf-8"))
    rows = [r for r in res["rows"] if (r.get("build") or {}).get("predicted_output_std") and r["diverged"] == 0]
    assert rows
    md = (tiny_run / "closed_loop.md").read_text(encoding="utf-8")
    line = next(s for s in md.splitlines() if s.startswith("Noise floor"))
    for r in rows:
        ratio = r["error_mean"] / r["build"]["predicted_output_std"]
        assert f"{r['reference']}/{r['controller']} {ratio:.3g}" in line
        at_floor = [s for s in md.splitlines() if s.startswith("At the noise floor")]
        listed = [n.strip() for n in at_floor[0].rstrip(".").split(": ", 1)[1].split(", ")] if at_floor else []
        named = f"{r['reference']}/{r['controller']}" in listed
        assert named == (ratio <= NOISE_FLOOR_FACTOR), (r, line)


def test_a_flat_output_of_mixed_units_has_its_error_split_by_unit():
    """e over (p, ψ) mixes m and rad: ``error_by_unit`` gives the norm over the outputs of each unit (the position
    error in m, the heading error in rad), None when every output shares one unit; the report tabulates it and
    sets each row against flat-learned in each unit."""
    from types import SimpleNamespace

    import numpy as np

    from flatres.experiments.closed_loop import error_by_unit
    from flatres.experiments.report import _by_unit

    quad = SimpleNamespace(units={"px": "m", "py": "m", "pz": "m", "psi": "rad"},
                           substate_names=[("px", "py", "pz", "psi")])
    dev = np.array([[3e-3, 4e-3, 0.0, 1e-3], [0.0, 0.0, 1e-3, -2e-3]])
    parts = error_by_unit(quad, dev)
    assert list(parts) == ["m", "rad"]
    assert parts["m"] == pytest.approx((5e-3 + 1e-3) / 2) and parts["rad"] == pytest.approx(1.5e-3)
    assert error_by_unit(SimpleNamespace(units={"x": "m", "z": "m"}, substate_names=[("x", "z")]), dev[:, :2]) is None

    def row(name, m, rad):
        return SimpleNamespace(reference="circle", controller=name, error_by_unit={"m": m, "rad": rad})

    res = SimpleNamespace(rows=[row("flat-nominal", 6e-3, 4e-3), row("flat-learned", 2e-3, 2e-3),
                                row("se3", 0.1, 0.07)],
                          true_model_rows=[], flat_output=["px", "py", "pz", "psi"],
                          flat_output_units=["m", "m", "m", "rad"])
    text = "\n".join(_by_unit(res, set()))
    assert "| reference | controller | ‖(px, py, pz)‖ (m) | ‖(psi)‖ (rad) |" in text
    assert "circle: flat-nominal / flat-learned = 3 (m), 2 (rad)" in text
    assert "circle: se3 / flat-learned = 50 (m), 35 (rad)" in text
    assert _by_unit(SimpleNamespace(rows=[], true_model_rows=[]), set()) == []


def test_keep_updates_the_page_and_keeps_the_runs_not_given(tiny_run, tmp_path):
    """``--keep``: a run whose folder is not given keeps its section, figures and summary column; a given run of
    another name gets its section and is named under the summary it is not in; each run's JSON is copied, so
    that ``docs/results/NAME`` is itself a run folder."""
    mr = _make_results()
    docs = tmp_path / "docs"
    assert mr.main([str(tiny_run), "--docs", str(docs)]) == 0
    first = (docs / "results.md").read_text(encoding="utf-8")
    assert (docs / "results" / "tiny" / "closed_loop.json").is_file()
    other = tmp_path / "runs" / "other"
    shutil.copytree(tiny_run, other)
    assert mr.main(["--keep", str(other), "--docs", str(docs)]) == 0
    text = (docs / "results.md").read_text(encoding="utf-8")
    old = mr.parse_page(first)
    new = mr.parse_page(text)
    for _name, lines in old["sections"]:  # the kept run's sections, word for word
        assert "\n".join(lines) in text
    assert [n for n, _ in new["sections"]] == ["tiny", "tiny", "other", "other"]
    for key, lines in old["summaries"].items():  # its summaries too, with the new run named under them
        assert "\n".join(lines) in text
        assert "Not in this table: `other`" in "\n".join(new["summaries"][key])
    assert (docs / "results" / "tiny" / "open_loop.png").is_file()
    assert (docs / "results" / "other" / "open_loop.json").is_file()
    assert "--keep" in text and "kept from the previous page: `tiny`" in text
    # the kept folder is a run folder again: the page is rebuilt from docs/results/ alone
    again = tmp_path / "again"
    assert mr.main([str(docs / "results" / "tiny"), "--docs", str(again)]) == 0
    assert (again / "results.md").read_text(encoding="utf-8").count("### `tiny`") == 2
    with pytest.raises(SystemExit):
        mr.main(["--keep", "--bogus"])
    assert mr.main(["--keep", str(other), "--docs", str(tmp_path / "empty")]) == 2  # no page to update


def test_drop_takes_a_superseded_run_off_the_page(tiny_run, tmp_path, capsys):
    """``--keep --drop NAME``: the run NAME leaves the page with its files, the other kept run stays word for word,
    the summary is written again from the given run, and the command line on the page names the drop; a name that
    is not a kept run, and ``--drop`` without ``--keep``, are refused (exit 2) without touching the page."""
    mr = _make_results()
    docs = tmp_path / "docs"
    old, other, new = (tmp_path / "runs" / n for n in ("old", "other", "new"))
    for d in (old, other, new):
        shutil.copytree(tiny_run, d)
    assert mr.main([str(old), str(other), "--docs", str(docs)]) == 0
    first = mr.parse_page((docs / "results.md").read_text(encoding="utf-8"))
    assert mr.main(["--keep", "--drop", "old", str(new), "--docs", str(docs)]) == 0
    text = (docs / "results.md").read_text(encoding="utf-8")
    page = mr.parse_page(text)
    assert [n for n, _ in page["sections"]] == ["other", "other", "new", "new"]
    assert not (docs / "results" / "old").exists() and (docs / "results" / "other" / "open_loop.png").is_file()
    for name, lines in first["sections"]:
        if name == "other":
            assert "\n".join(lines) in text
    assert "--keep --drop old" in text and "`old`" not in text
    before = text
    capsys.readouterr()
    assert mr.main(["--keep", "--drop", "nosuch", str(new), "--docs", str(docs)]) == 2
    assert "--drop nosuch: not a kept run of the page; its kept runs are other" in capsys.readouterr().err
    assert mr.main(["--drop", "other", str(new), "--docs", str(docs)]) == 2
    assert "without --keep" in capsys.readouterr().err
    assert (docs / "results.md").read_text(encoding="utf-8") == before
