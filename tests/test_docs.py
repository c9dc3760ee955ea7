"""The documentation site builds without warnings (``mkdocs build --strict``)."""

import subprocess
import sys
from pathlib import Path

import pytest


def test_docs_build_strict(tmp_path):
    pytest.importorskip("material")
    root = Path(__file__).resolve().parents[1]
    mkdocs = Path(sys.executable).parent / "mkdocs"
    proc = subprocess.run([str(mkdocs), "build", "--strict", "--site-dir", str(tmp_path)], cwd=root,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "index.html").is_file()
