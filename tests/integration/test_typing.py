"""The type checker passes on src/ (mypy, configured in pyproject.toml; it is in the ``test`` extra)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_mypy_passes_on_src() -> None:
    p = subprocess.run([sys.executable, "-m", "mypy", "src/rti_tube"], cwd=ROOT, capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0, p.stdout[-6000:] + p.stderr[-2000:]
    assert "Success" in p.stdout
