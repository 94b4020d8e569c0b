"""Run the Python snippets of the user pages and write what they print into the pages.

From the repository root::

    python docs/execute.py            # rewrite the output blocks of every page in PAGES
    python docs/execute.py --check    # change nothing; exit 1 and show the difference if a page is not current

A page's ```` ```python ```` blocks run top to bottom in one fresh interpreter (a subprocess, in a
temporary working directory, the repository root on ``sys.path``): each block sees the names the
blocks above it defined, as in a session that types them in order. A ```` ```text ```` block that
follows a Python block (blank lines between them at most) is that block's output and is replaced
by what it printed; a block that prints without such a block, or a text block whose Python block
prints nothing, is an error. Nothing is cached between runs. The test
``tests/integration/test_docs_pages.py`` runs the same check.
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: The pages whose code is run, relative to the repository root.
PAGES = ("README.md", "docs/your-own-system.md")

#: The command that regenerates the pages (named by the check when a page is not current).
COMMAND = "python docs/execute.py"

_FENCE = re.compile(r"^```(\w*)\s*$")

_DRIVER = r'''
import contextlib, io, json, sys, traceback
blocks = json.load(open(sys.argv[1]))
ns = {"__name__": "__main__"}
out = []
for i, (name, code) in enumerate(blocks):
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            exec(compile(code, name, "exec"), ns)
    except BaseException:
        sys.stdout.write(buf.getvalue())
        traceback.print_exc()
        sys.exit(3)
    out.append(buf.getvalue())
    try:
        import matplotlib.pyplot as plt
        plt.close("all")
    except ImportError:
        pass
json.dump(out, open(sys.argv[2], "w"))
'''


@dataclass
class Block:
    """A fenced block of a page: its info string, first and last line (the fences), and its text."""

    info: str
    start: int
    end: int
    text: str


class PageError(RuntimeError):
    """A page whose code fails, or whose output blocks do not match its code blocks."""


def blocks_of(lines: list[str]) -> list[Block]:
    """The fenced blocks of a markdown page, in order."""
    out: list[Block] = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if m is None:
            i += 1
            continue
        j = i + 1
        while j < len(lines) and lines[j].rstrip() != "```":
            j += 1
        if j == len(lines):
            raise PageError(f"line {i + 1}: a fenced block that is never closed")
        out.append(Block(m.group(1), i, j, "\n".join(lines[i + 1:j])))
        i = j + 1
    return out


def _pairs(lines: list[str], blocks: list[Block]) -> list[tuple[Block, Block | None]]:
    """Each Python block with the text block that shows its output (or None)."""
    pairs: list[tuple[Block, Block | None]] = []
    for k, b in enumerate(blocks):
        if b.info != "python":
            continue
        nxt = blocks[k + 1] if k + 1 < len(blocks) else None
        between = lines[b.end + 1:nxt.start] if nxt is not None else []
        shown = nxt if (nxt is not None and nxt.info == "text" and all(not s.strip() for s in between)) else None
        pairs.append((b, shown))
    return pairs


def run_page(page: str, *, timeout: float = 900.0, written: dict[str, int] | None = None) -> str:
    """Run the page's Python blocks in a fresh interpreter; return the page with its output blocks rewritten.

    ``written``, if given, receives the files the blocks wrote in their working directory (name -> bytes).
    """
    path = ROOT / page
    text = path.read_text()
    lines = text.split("\n")
    blocks = blocks_of(lines)
    pairs = _pairs(lines, blocks)
    if not pairs:
        return text
    with tempfile.TemporaryDirectory(prefix="rti_tube_docs_") as tmp:
        src = Path(tmp) / "blocks.json"
        res = Path(tmp) / "outputs.json"
        src.write_text(json.dumps([[f"{page}, line {b.start + 2}", b.text] for b, _ in pairs]))
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        env.setdefault("MPLBACKEND", "Agg")
        p = subprocess.run([sys.executable, "-c", _DRIVER, str(src), str(res)], cwd=tmp, env=env,
                           capture_output=True, text=True, timeout=timeout)
        if p.returncode != 0:
            raise PageError(f"{page}: a code block failed (exit code {p.returncode}):\n{p.stdout}\n{p.stderr}")
        outputs: list[str] = json.loads(res.read_text())
        if written is not None:
            written.update({f.name: f.stat().st_size for f in Path(tmp).iterdir()
                            if f.is_file() and f not in (src, res)})
    new = list(lines)
    # replace from the bottom up, so that earlier line numbers stay valid
    for (b, shown), printed in reversed(list(zip(pairs, outputs))):
        body = printed.rstrip("\n")
        where = f"{page}, the Python block at line {b.start + 1}"
        if shown is None:
            if body:
                raise PageError(f"{where} prints, but no ```text block follows it to show what it prints.")
            continue
        if not body:
            raise PageError(f"{where} prints nothing, but a ```text block follows it.")
        new[shown.start + 1:shown.end] = body.split("\n")
    return "\n".join(new)


def check(page: str, *, written: dict[str, int] | None = None) -> str | None:
    """``None`` if the page is what its code prints, else a unified diff (page -> regenerated).

    ``written`` as for :func:`run_page`.
    """
    old = (ROOT / page).read_text()
    new = run_page(page, written=written)
    if new == old:
        return None
    return "".join(difflib.unified_diff(old.splitlines(keepends=True), new.splitlines(keepends=True),
                                        fromfile=f"{page} (committed)", tofile=f"{page} (printed by its code)"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if a page is not current")
    ap.add_argument("pages", nargs="*", default=list(PAGES), help=f"pages to run (default: {' '.join(PAGES)})")
    a = ap.parse_args(argv)
    status = 0
    for page in a.pages:
        try:
            if a.check:
                diff = check(page)
                if diff:
                    print(diff)
                    print(f"{page} is not current: regenerate it with `{COMMAND}`.")
                    status = 1
                else:
                    print(f"{page}: current")
            else:
                new = run_page(page)
                changed = new != (ROOT / page).read_text()
                (ROOT / page).write_text(new)
                print(f"{page}: {'rewritten' if changed else 'unchanged'}")
        except PageError as exc:
            print(exc, file=sys.stderr)
            status = 2
    return status


if __name__ == "__main__":
    sys.exit(main())
