"""Shared test helpers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def run_mars(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run the `mars` CLI in a child process (the same entry point as the console script)."""
    return subprocess.run(
        [sys.executable, "-m", "flightstack.cli", *args],
        capture_output=True, text=True, timeout=timeout_s, cwd=REPO,
    )


@pytest.fixture
def write_toml(tmp_path: Path):
    """Write a TOML document to a file in the test's folder and return its path."""

    def write(text: str, name: str = "cfg.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write
