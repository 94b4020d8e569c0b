"""The API reference (docs/api, Sphinx autodoc + napoleon) builds with warnings as errors and lists every public name.

The build imports the package and reads its docstrings; nothing is fetched (no intersphinx, the
bundled theme). A docstring that docutils cannot parse, or a name described twice, is a warning,
and ``-W`` makes it fail here.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import rti_tube as rt
import rti_tube.studies as studies

ROOT = Path(__file__).resolve().parents[2]

pytest.importorskip("sphinx")


def _build(src: Path, out: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", str(src), str(out)],
                          capture_output=True, text=True, env=env, timeout=900)


def _documented(out: Path) -> set[str]:
    from sphinx.util.inventory import InventoryFile

    with open(out / "objects.inv", "rb") as f:
        inv = InventoryFile.load(f, "", lambda base, uri: uri)
    return {name for entries in inv.values() for name in entries}


def test_api_reference_builds_and_lists_every_public_name(tmp_path: Path) -> None:
    p = _build(ROOT / "docs" / "api", tmp_path / "html")
    assert p.returncode == 0, f"the API reference does not build without warnings:\n{p.stdout}\n{p.stderr}"
    names = _documented(tmp_path / "html")
    missing = [n for n in rt.__all__ if f"rti_tube.{n}" not in names]
    assert missing == [], f"public names of rti_tube missing from the reference: {missing}"
    for n in studies.__all__:
        if f"rti_tube.studies.{n}" in names:
            continue
        # a re-export of rti_tube's front names: the same object, documented once under rti_tube
        assert n in rt.__all__ and getattr(studies, n) is getattr(rt, n) and f"rti_tube.{n}" in names, \
            f"rti_tube.studies.{n} is missing from the reference"
    assert "rti_tube.studies.plot_loop" in names and "rti_tube.Supervisor.prepare_next" in names


def test_a_broken_docstring_fails_the_build(tmp_path: Path) -> None:
    """The check can fail: a docstring with an undefined substitution is an error under -W."""
    mod = tmp_path / "broken_mod.py"
    mod.write_text('def f():\n    """Returns |x - y|, which docutils reads as a substitution."""\n')
    src = tmp_path / "src"
    src.mkdir()
    (src / "conf.py").write_text(f"import sys\nsys.path.insert(0, {str(tmp_path)!r})\n"
                                 "extensions = ['sphinx.ext.autodoc', 'sphinx.ext.napoleon']\n")
    (src / "index.rst").write_text("T\n=\n\n.. automodule:: broken_mod\n   :members:\n")
    p = _build(src, tmp_path / "html")
    assert p.returncode != 0 and "substitution" in (p.stdout + p.stderr)
