"""The documentation site: ``mkdocs build --strict`` is clean, math is typeset by a KaTeX shipped with
the site (nothing is fetched from a CDN), and the API reference pages are generated.  Also: LICENSE,
CITATION.cff and CHANGELOG.md agree with pyproject.toml."""

import json
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: module -> page of the API reference (docs/api/<page>.md)
API_PAGES = {
    "flatres.api": "api",
    "flatres.system": "system",
    "flatres.residual": "residual",
    "flatres.flatmap": "flatmap",
    "flatres.regularity": "regularity",
    "flatres.reference": "reference",
    "flatres.simulate": "simulate",
    "flatres.plant": "plant",
    "flatres.train": "train",
    "flatres.checkpoints": "checkpoints",
    "flatres.plugins": "plugins",
    "flatres.config": "config",
    "flatres.errors": "errors",
    "flatres.control.flat": "control.flat",
    "flatres.control.nmpc": "control.nmpc",
    "flatres.control.linear": "control.linear",
    "flatres.experiments.open_loop": "experiments.open_loop",
    "flatres.experiments.closed_loop": "experiments.closed_loop",
}

#: the KaTeX files the site must reference from the pages (paths inside the built site)
KATEX_ASSETS = ("assets/katex/katex.min.css", "assets/katex/katex.min.js",
                "assets/katex/contrib/auto-render.min.js", "javascripts/katex-init.js")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """Build the site once for this module, strictly (any warning fails the build)."""
    pytest.importorskip("material")
    pytest.importorskip("mkdocstrings_handlers.python")
    out = tmp_path_factory.mktemp("site")
    mkdocs = Path(sys.executable).parent / "mkdocs"
    proc = subprocess.run([str(mkdocs), "build", "--strict", "--site-dir", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out


class _Refs(HTMLParser):
    """Collects the ``src`` of every script and the ``href`` of every link tag of a page, and the
    TeX of every arithmatex element (inline ``\\( … \\)``, display ``\\[ … \\]``)."""

    def __init__(self):
        super().__init__()
        self.urls: list[tuple[str, str]] = []
        self.math: list[str] = []
        self._depth = 0            # > 0 while inside an arithmatex element
        self._buf: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "script" and a.get("src"):
            self.urls.append((tag, a["src"]))
        if tag == "link" and a.get("href"):
            self.urls.append((tag, a["href"]))
        if self._depth:
            self._depth += 1
        elif tag in ("span", "div") and "arithmatex" in (a.get("class") or "").split():
            self._depth, self._buf = 1, []

    def handle_endtag(self, tag):
        if self._depth:
            self._depth -= 1
            if not self._depth:
                self.math.append("".join(self._buf))

    def handle_data(self, data):
        if self._depth:
            self._buf.append(data)


def _parse(page: Path) -> _Refs:
    p = _Refs()
    p.feed(page.read_text(encoding="utf-8"))
    return p


def test_docs_build_strict(site):
    assert (site / "index.html").is_file()
    assert not (site / ".api-src").exists() and not (site / ".hooks").exists()   # build helpers stay out


def test_math_page_has_arithmatex_and_no_pseudo_latex(site):
    html = (site / "math" / "index.html").read_text(encoding="utf-8")
    refs = _parse(site / "math" / "index.html")
    inline = [m for m in refs.math if m.startswith("\\(")]
    display = [m for m in refs.math if m.startswith("\\[")]
    assert len(inline) > 50 and len(display) > 10, (len(inline), len(display))
    assert all(m.endswith("\\)") for m in inline) and all(m.endswith("\\]") for m in display)
    assert any("\\hat\\Phi" in m for m in display)            # Theorem 3's recursion is real LaTeX
    # no combining accents (the old monospace pseudo-math, e.g. a combining circumflex after Φ) left
    # anywhere in the page sources, outside code (which quotes what the program prints)
    for md in (ROOT / "docs").glob("*.md"):
        text = re.sub(r"^```.*?^```", "", md.read_text(encoding="utf-8"), flags=re.M | re.S)  # fenced code
        prose = re.sub(r"`[^`\n]*`", "", text)
        bad = re.findall(r".[\u0300-\u036f]", prose)
        assert not bad, f"{md.name}: combining accents {sorted(set(bad))}"
    assert OUTSIDE_NOTE not in html


#: the file name of the development team's design note, which lives outside the repository (assembled here so that
#: the repository itself never names it)
OUTSIDE_NOTE = "".join(["DES", "IGN", ".md"])


def test_pages_cite_the_paper_not_a_design_note(site):
    """The hand-written pages (all but the generated API reference) never point to the design note, a file that
    is not in the repository, nor to anything outside it (a path that climbs out of the checkout)."""
    for md in (ROOT / "docs").glob("*.md"):
        text = md.read_text(encoding="utf-8")
        assert OUTSIDE_NOTE not in text and "../" + "shared" not in text, md.name
    for page in site.rglob("index.html"):
        if "api" not in page.relative_to(site).parts:
            assert OUTSIDE_NOTE not in page.read_text(encoding="utf-8"), page.relative_to(site)


def test_katex_assets_are_local_and_shipped(site):
    pages = sorted(site.rglob("*.html"))
    assert len(pages) > len(API_PAGES)
    for page in pages:
        refs = _parse(page)
        for tag, url in refs.urls:
            parts = urlsplit(url)
            assert not parts.scheme and not parts.netloc, f"{page.relative_to(site)}: <{tag}> loads {url}"
        if page.name == "404.html":   # served from any depth, so its links are absolute to the site root
            continue
        resolved = {(page.parent / u).resolve() for _, u in refs.urls}
        for asset in KATEX_ASSETS:
            target = (site / asset).resolve()
            assert target.is_file(), asset
            assert target in resolved, f"{page.relative_to(site)} does not load {asset}"
    # every font the stylesheet names is in the site, and there is no URL in it but the fonts
    css = (site / "assets/katex/katex.min.css").read_text(encoding="utf-8")
    fonts = re.findall(r"url\(([^)]+)\)", css)
    assert len(fonts) >= 10
    for font in fonts:
        assert not urlsplit(font).scheme, font
        assert (site / "assets/katex" / font).is_file(), font


def test_every_formula_is_valid_katex(site):
    """Typeset every formula of every page with KaTeX's node API, erroring on anything KaTeX cannot
    parse (the browser would show it in red).  Needs node; skipped without it."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    formulas = []
    for page in sorted(site.rglob("*.html")):
        for m in _parse(page).math:
            formulas.append({"page": str(page.relative_to(site)), "display": m.startswith("\\["),
                             "tex": m[2:-2]})
    assert formulas
    script = r"""
const katex = require(process.argv[1]);
const items = JSON.parse(require("fs").readFileSync(0, "utf8"));
const bad = [];
for (const f of items) {
  try {
    const out = katex.renderToString(f.tex, {displayMode: f.display, throwOnError: true, strict: "error"});
    if (!out.includes('class="katex"')) bad.push([f.page, f.tex, "no katex output"]);
  } catch (e) { bad.push([f.page, f.tex, String(e.message)]); }
}
process.stdout.write(JSON.stringify({n: items.length, bad: bad}));
"""
    proc = subprocess.run([node, "-e", script, str(site / "assets/katex/katex.min.js")],
                          input=json.dumps(formulas), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["n"] == len(formulas)
    assert result["bad"] == []


def test_api_reference_pages(site):
    index = (site / "api" / "index.html").read_text(encoding="utf-8")
    for module, page in API_PAGES.items():
        path = site / "api" / page / "index.html"
        assert path.is_file(), module
        html = path.read_text(encoding="utf-8")
        assert f'id="{module}"' in html, module                 # mkdocstrings rendered the module
        assert 'class="doc doc-object doc-' in html, module
        assert f'href="{page}/"' in index, module               # listed on the API index page
        assert ":meth:" not in html and ":class:" not in html   # reST roles are shown as code
        assert "=====" not in html                               # reST simple tables became tables
    flatmap = (site / "api" / "flatmap" / "index.html").read_text(encoding="utf-8")
    assert 'id="flatres.flatmap.compose"' in flatmap            # a function with its own entry
    errors = (site / "api" / "errors" / "index.html").read_text(encoding="utf-8")
    assert "<table>" in errors and "<code>AdmissionError</code></td>" in errors   # the module's exit-code table


def test_license_and_citation_match_the_package():
    """LICENSE is the MIT licence that pyproject declares; CITATION.cff cites this version of flatres
    and, as its preferred citation, the paper."""
    import tomllib

    yaml = pytest.importorskip("yaml")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]   # SPDX (setuptools >= 77)
    build = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["build-system"]["requires"]
    assert any(r.startswith("setuptools>=") and int(r.split(">=")[1].split(".")[0]) >= 77 for r in build)
    license_text = (ROOT / "LICENSE").read_text(encoding="utf-8")
    assert license_text.startswith("MIT License") and "Copyright (c) 2026 the flatres developers" in license_text
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text(encoding="utf-8"))
    assert cff["cff-version"] == "1.2.0"
    assert str(cff["version"]) == project["version"] and cff["license"] == "MIT"
    paper = cff["preferred-citation"]
    assert paper["title"] == "Learning Flatness-Preserving Residuals for Pure-Feedback Systems"
    assert [a["family-names"] for a in paper["authors"]] == ["Yang", "Welde", "Matni"]
    changelog = (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")
    assert "## Unreleased" in changelog and f"## {project['version']}" in changelog


def test_every_code_block_of_a_page_is_one_the_docs_test_sees(site):
    """The built pages have exactly the code blocks that ``tests/docs_blocks.py`` extracts from their sources, each
    with its language: an indented code block (which the docs test would not run) or a fence the extractor misses
    shows up as a block too many."""
    from .docs_blocks import blocks

    pages = sorted((ROOT / "docs").glob("*.md")) + sorted((ROOT / "docs" / "tutorials").glob("*.md"))
    assert len(pages) > 8
    for md in pages:
        rel = md.relative_to(ROOT / "docs").with_suffix("")
        html_file = site / ("index.html" if rel.name == "index" and rel.parent == Path(".") else rel / "index.html")
        html = html_file.read_text(encoding="utf-8")
        built = re.findall(r'<div class="language-([\w-]+) highlight">', html)
        assert built == [b.lang for b in blocks(md)], md.name


#: the widest code line a page may show: wider lines are cut off in the site's code blocks (about 85 columns
#: are visible at the default width) and wrap in a terminal of 88 columns
CODE_WIDTH = 88


def test_code_blocks_fit_the_page():
    """Every line of every code block of the pages, of the README and of the files they include (snippets) is at
    most ``CODE_WIDTH`` columns wide."""
    from .docs_blocks import blocks

    pages = sorted((ROOT / "docs").glob("*.md")) + sorted((ROOT / "docs" / "tutorials").glob("*.md"))
    pages.append(ROOT / "README.md")
    wide = [f"{b.where} (+{k}): {len(ln)} columns: {ln[:60]}…" for p in pages for b in blocks(p)
            for k, ln in enumerate(b.code.splitlines(), 1) if len(ln) > CODE_WIDTH]
    assert not wide, "\n".join(wide)
    assert sum(len(b.code.splitlines()) for p in pages for b in blocks(p)) > 400   # the test sees the blocks


def test_the_api_pages_read_cleanly(site):
    """The API reference renders numpy sections as parameter tables, literal blocks as code (no stray ``::``),
    docstring formulas as math, each module's introduction once, and the sidebar names "API reference" once."""
    api = (site / "api" / "api" / "index.html").read_text(encoding="utf-8")
    assert "<p>::</p>" not in api and not re.search(r"<p>[^<]*::</p>", api)
    intro = "The Python workflow of flatres, named after the paper"
    assert api.count(intro) == 1
    assert "arithmatex" in api                                     # a docstring formula, typeset
    system = (site / "api" / "system" / "index.html").read_text(encoding="utf-8")
    assert 'id="flatres.system.PureFeedbackSystem"' in system
    assert "doc-section-title" in system and "substate_names" in system and "singular_sets" in system
    for name in ("f_bar", "periodic", "plant"):                      # a row of the Parameters table per field
        assert re.search(rf"<td>\s*<code>{name}</code>\s*</td>", system), name
    page = (site / "math" / "index.html").read_text(encoding="utf-8")
    nav = page.split('<div class="md-content"', 1)[0]                             # the sidebars, not the page
    nav = re.sub(r'<label class="md-nav__title".*?</label>', "", nav, flags=re.S)   # the small-screen header
    assert len(re.findall(r">\s*API reference\s*<", nav)) == 1                     # the section, no page under it
    assert 'href="../api/api/"' in nav


def test_the_docstring_extension():
    """The griffe extension of the API reference: literal blocks fenced, formulas of code spans as TeX, code left
    as code."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("rst_docstrings", ROOT / "docs" / ".hooks" / "rst_docstrings.py")
    hook = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hook)
    text = hook._literal_blocks("Example::\n\n    import flatres\n    x = 1\n\nAfter.")
    assert text.splitlines()[:5] == ["Example:", "", "```python", "import flatres", "x = 1"] and "::" not in text
    assert hook._math("``u = Ψ̂(z, ν)``") == "$u = \\hat{\\Psi }(z, \\nu )$"
    assert hook._math("``ẋ_p = f_p(x_p, u_p)``") == "$\\dot{x}_p = f_p(x_p, u_p)$"
    assert hook._math("``y^(r) = ν``, ``F ≤ 0``") == "$y^{(r)} = \\nu$, $F \\le 0$"
    for code in ("``flat_map.state_and_input``", "``{2: (2,)}``", "``\"θ\"``", "``residual + Δ``"):
        assert hook._math(code) == code, code
