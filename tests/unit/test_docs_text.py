"""The user-facing text: no absolute machine path and no first person in README.md and docs/.

Code (fenced blocks and inline ``code`` spans) is left out of the first-person check: ``I`` is an
identity matrix there and ``me`` a variable. A path of this or any machine (``/home/...``,
``/work/...``, ``C:\\...``) is refused everywhere, code included: a reader's checkout is elsewhere.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])

_ABS = re.compile(r"(?<![\w.~-])/(?:work|home|tmp|root|usr|opt|mnt|Users|var|srv|private)/|\b[A-Z]:\\\\")
_FIRST = re.compile(r"\b(?:I|I'm|I've|I'd|me|my|mine|myself|we|We|we've|We've|our|Our|ours|us|ourselves)\b")
_FENCED = re.compile(r"^```.*?^```", re.S | re.M)
_INLINE = re.compile(r"`[^`\n]*`")


def _prose(text: str) -> str:
    text = _FENCED.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    return _INLINE.sub("", text).replace("I&I", "")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_absolute_machine_path(page: Path) -> None:
    bad = [f"{page.name}:{i}: {line.strip()}" for i, line in enumerate(page.read_text().split("\n"), 1)
           if _ABS.search(line)]
    assert bad == [], "absolute machine paths (use a path relative to the repository root):\n" + "\n".join(bad)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_first_person(page: Path) -> None:
    bad = [f"{page.name}:{i}: {line.strip()}" for i, line in enumerate(_prose(page.read_text()).split("\n"), 1)
           if _FIRST.search(line)]
    assert bad == [], "first person in a user-facing page (say what the library does):\n" + "\n".join(bad)


def test_the_checks_can_fail() -> None:
    assert _ABS.search("run it from /home/someone/rti_tube") and _ABS.search("cd /work/main")
    assert not _ABS.search("see docs/campaign/a6f35ac/ and src/rti_tube/")
    assert _FIRST.search(_prose("I measured this before the fix.")) and _FIRST.search(_prose("We solve P1"))
    assert not _FIRST.search(_prose("the I&I observer, `Gamma = 3.5 I`, and\n```python\nme = 1\n```\n"))
