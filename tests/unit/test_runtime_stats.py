"""The runtime's stats file at exit (``semmap run --stats-file``): whole or not at all, never an error."""

from __future__ import annotations

from pathlib import Path

from .filelimit import run_with_file_limit

_CHILD = """
import logging, sys
from pathlib import Path
from common.runtime import _write_stats
logging.basicConfig(level=logging.ERROR)

class Ctx:  # what _write_stats reads of a Context
    service, instance = "mapper", "m1"

    def stats(self):
        return {"counters": {"big": "x" * 1_000_000}}

_write_stats(Path(sys.argv[1]), Ctx())
print("returned")
"""


def test_a_stats_file_that_cannot_be_written_is_logged_keeps_the_old_one_and_leaves_no_temporary_file(
    tmp_path: Path,
) -> None:
    """A write failing part-way (the file size limit standing in for a full disk): the service's exit
    goes on, the last stats file stays whole, and no ``.mapper.stats.json.tmp`` is left in the folder."""
    path = tmp_path / "mapper.stats.json"
    path.write_text('{"service": "mapper"}')
    run = run_with_file_limit(_CHILD, 65536, str(path))
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "returned"
    assert "mapper/m1: could not write the stats to" in run.stderr
    assert path.read_text() == '{"service": "mapper"}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mapper.stats.json"]
