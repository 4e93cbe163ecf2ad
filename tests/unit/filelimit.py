"""A check the file-writing tests share: Python code run in a child whose files cannot grow past a
size (``RLIMIT_FSIZE``), so a real write in tmp_path fails part-way with EFBIG, as on a full disk."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent.parent

_PRELUDE = """
import resource, signal
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, not the process
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
"""


def run_with_file_limit(code: str, limit: int, *args: str) -> subprocess.CompletedProcess[str]:
    """Run ``code`` (``sys.argv[1:]`` is ``args``) in a fresh interpreter on this checkout, where no
    file it writes can grow past ``limit`` bytes."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-c", _PRELUDE.format(limit=limit) + code, *args]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120, check=False)
