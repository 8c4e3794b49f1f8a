"""Run folders for tests that read a run: the recorded fixture, copied, with tables written into it.

The fixture (``tests/fixtures/run-small``) was recorded before the links process wrote its
``link_timing`` table; tests of the emulator's error add the rows they need to a copy of it.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from testbed.runs import schema as S
from testbed.runs.tables import Table

FIXTURE = Path(__file__).parent / "fixtures" / "run-small"


def fixture_with_link_timing(tmp_path: Path, rows: Iterable[dict[str, Any]]) -> Path:
    """A copy of the fixture run at ``tmp_path/run`` whose links process wrote ``rows`` to ``link_timing``."""
    run = tmp_path / "run"
    shutil.copytree(FIXTURE, run)
    t = Table(run, S.LINK_TIMING, "links")
    for r in rows:
        t.add(**r)
    t.close()
    return run
