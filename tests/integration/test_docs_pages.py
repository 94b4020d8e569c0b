"""The executable pages are current: every output block is what the code block above it prints at HEAD.

``docs/execute.py`` runs each page's Python blocks top to bottom in a fresh interpreter (a
subprocess in a temporary directory; nothing is cached between runs) and rebuilds the page from
what they print; the page must equal the committed one. When the library's numbers move (a new
default controller, a retuned solver) this fails and names the command that regenerates the pages.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("docs_execute", ROOT / "docs" / "execute.py")
assert _spec is not None and _spec.loader is not None
execute = importlib.util.module_from_spec(_spec)
sys.modules["docs_execute"] = execute      # dataclasses look their module up there
_spec.loader.exec_module(execute)


#: the figures each page's code writes (checked written and non-empty)
FIGURES = {"README.md": ("my_loop.png",)}


@pytest.mark.parametrize("page", execute.PAGES)
def test_page_is_what_its_code_prints(page: str) -> None:
    written: dict[str, int] = {}
    diff = execute.check(page, written=written)
    for fig in FIGURES.get(page, ()):
        assert written.get(fig, 0) > 0, (page, fig, written)
    assert diff is None, (f"{page} differs from what its code prints at HEAD. Regenerate it with "
                          f"`{execute.COMMAND}` (from the repository root) and commit the page.\n{diff}")


def test_every_python_block_of_the_walkthrough_has_its_output_shown() -> None:
    """Each block of the walkthrough that prints is followed by the block that shows it (and only such)."""
    lines = (ROOT / "docs" / "your-own-system.md").read_text().split("\n")
    blocks = execute.blocks_of(lines)
    pairs = execute._pairs(lines, blocks)
    assert len(pairs) >= 5
    shown = [t for _, t in pairs if t is not None]
    assert len(shown) == len(pairs), "a Python block of the walkthrough without its output block"
    texts = [b for b in blocks if b.info == "text"]
    assert {id(b) for b in texts} == {id(b) for b in shown}, "a text block that no Python block prints"


def test_a_stale_page_is_reported_with_the_command(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The check can fail: a page whose output block was edited by hand is reported, with the command."""
    page = tmp_path / "page.md"
    page.write_text("# t\n\n```python\nprint(6 * 7)\n```\n\n```text\n41\n```\n")
    monkeypatch.setattr(execute, "ROOT", tmp_path)
    diff = execute.check("page.md")
    assert diff is not None and "-41" in diff and "+42" in diff
    assert execute.main(["--check", "page.md"]) == 1
    assert execute.main(["page.md"]) == 0 and execute.check("page.md") is None
