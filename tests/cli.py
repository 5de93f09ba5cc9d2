"""Running the real `mvcap` console script from tests, as a user would."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

MVCAP = Path(sys.executable).with_name("mvcap")


def run_mvcap(*args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    """`mvcap ARGS...` in a subprocess; output captured as text, the exit code left to the caller."""
    return subprocess.run([str(MVCAP), *args], capture_output=True, text=True, timeout=timeout_s, check=False)
