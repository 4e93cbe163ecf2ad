"""A new user's bad input to a `semmap` command: a clear error naming the flag (or field, or file)
and the value, exit status 2, before any long work starts and with nothing written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from services.cli import main


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return code, err


@pytest.mark.parametrize("command", ["process", "demo"])
@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--analyzers", "0"], r"analyzers \(--analyzers\) must be a whole number >= 1, got 0"),
        (["--analyzers", "-3"], r"analyzers \(--analyzers\) must be a whole number >= 1, got -3"),
        (["--clock-offset", "nan"], r"clock_offset_s \(--clock-offset\) must be a finite number of seconds, got nan"),
        (["--clock-offset", "inf"], r"clock_offset_s \(--clock-offset\) must be a finite number of seconds, got inf"),
    ],
)
def test_process_refuses_bad_options_before_any_service_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, flags: list[str], says: str
) -> None:
    """`--analyzers 0` started every service but an analyzer and left the replay waiting for one
    (a hang); `--clock-offset nan` started them all, the analyzer refused it, and the run ended in
    asyncio's "Task exception was never retrieved" traceback."""
    out = tmp_path / "out"
    bundle = [str(tmp_path / "bundle")] if command == "process" else []  # refused before it is read
    code, err = _run([command, *bundle, "--out", str(out), *flags], capsys)
    assert code == 2
    assert err.startswith(f"semmap {command}: error: "), err
    assert re.search(says, err), err
    assert not out.exists()
