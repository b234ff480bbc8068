"""The code is formatted and linted as ``pyproject.toml`` configures (ruff format, ruff check)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PATHS = ["src", "tests", "benchmarks", "scripts"]


def _ruff(*args: str) -> subprocess.CompletedProcess:
    try:
        import ruff  # noqa: F401
    except ImportError:
        pytest.skip("ruff is not installed (pip install -e '.[dev]')")
    return subprocess.run([sys.executable, "-m", "ruff", *args, *PATHS], cwd=ROOT, capture_output=True, text=True)


def test_code_is_formatted():
    r = _ruff("format", "--check")
    assert r.returncode == 0, f"run `ruff format {' '.join(PATHS)}`:\n{r.stdout}{r.stderr}"


def test_code_passes_the_linter():
    r = _ruff("check", "--output-format", "concise")
    assert r.returncode == 0, f"run `ruff check {' '.join(PATHS)}`:\n{r.stdout}{r.stderr}"
