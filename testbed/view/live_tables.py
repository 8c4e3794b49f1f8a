"""The CAVs' own measurements while the run goes: CP latency and delivery per second, fused objects.

What a CAV received and fused is not on the bus the tap listens to (its CP arrives through its
emulated link, inside its own process); the CAV writes it to its tables, and every table is a JSON
line file while the run goes (``testbed.runs.tables``: rows reach the file at most ``flush_s``, 1 s,
after they were added, whole lines). So the view follows those files from where it last stopped:

- ``cp_tx`` (each RSU: every message it published, with the frame's ``run_t``) and ``cp_rx`` (each
  CAV: every message it received, with its latency) give, per CAV and second of the run clock,
  the messages its RSU sent, those it received, and the latency's median and maximum
  (:class:`CpSeconds`); a message counts in the second of the frame it describes.
- ``cp_fused`` (each CAV: the objects CP gave or confirmed, per control step) gives the CAV's fused
  view (:class:`FusedFrames`), in its RSU's frame.

A second is final once ``settle_s`` (3 s) of the run clock have passed after it: a CAV's rows reach
the file up to ~1 s late, and in an outage its last rows wait in its buffer until it adds more
(the KPIs it measures at the end are the run's tables, not these). These figures are the view's
reading of the same rows, for watching, not the KPI check.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from testbed.runs.schema import CP_FUSED, CP_RX, CP_TX
from testbed.runs.tables import TABLES_DIR

#: seconds of run clock after a second ends before its figures are final (rows arrive ~1 s late)
SETTLE_S = 3.0


class JsonlTail:
    """New whole lines of every node's ``RUN/tables/<table>/<node>.jsonl``, from where the last call stopped.

    A line still being written (no newline yet) waits for the next call; a line that is not JSON
    (a kill cut it) is skipped, as :func:`testbed.runs.tables.jsonl_rows` does."""

    def __init__(self, run_dir: str | Path, table: str) -> None:
        self.dir = Path(run_dir) / TABLES_DIR / table
        self._offsets: dict[Path, int] = {}

    def rows(self) -> list[tuple[str, dict]]:
        """(node, row) of every line added since the last call."""
        out: list[tuple[str, dict]] = []
        if not self.dir.is_dir():
            return out
        for path in sorted(self.dir.glob("*.jsonl")):
            start = self._offsets.get(path, 0)
            try:
                with open(path, "rb") as fh:
                    fh.seek(start)
                    data = fh.read()
            except OSError:  # the node closed its table (turned into Parquet) between glob and open
                continue
            end = data.rfind(b"\n") + 1
            self._offsets[path] = start + end
            for line in data[:end].splitlines():
                if not line.strip():
                    continue
                try:
                    out.append((path.stem, json.loads(line)))
                except ValueError:
                    continue
        return out


@dataclass(frozen=True)
class CpSecond:
    """One CAV's CP in one second of the run clock (the frames of ``[second, second + 1)``)."""

    cav: str
    rsu: str
    second: int
    sent: int
    """Messages the CAV's RSU published in that second."""
    received: int
    """Of those, the messages the CAV received (``cp_rx``)."""
    latency_p50_ms: float | None
    latency_max_ms: float | None

    @property
    def delivery(self) -> float | None:
        """received / sent (None when the RSU sent nothing). Not the KPI's PDR: that one counts only
        the messages sent while the CAV was inside the link's range."""
        return self.received / self.sent if self.sent else None


def _median(values: list[float]) -> float:
    s = sorted(values)
    mid = len(s) // 2
    return s[mid] if len(s) % 2 else 0.5 * (s[mid - 1] + s[mid])


class CpSeconds:
    """Per CAV and second: messages sent by its RSU, received by it, and their latency.

    ``cav_rsu``: each CAV's RSU (the plan's). Feed it ``cp_tx`` rows (:meth:`add_tx`, the node is
    the RSU) and ``cp_rx`` rows (:meth:`add_rx`) in any order; :meth:`final` hands each second once."""

    def __init__(self, cav_rsu: Mapping[str, str], settle_s: float = SETTLE_S) -> None:
        self.cav_rsu = dict(cav_rsu)
        self.settle_s = settle_s
        self._second_of: dict[tuple[str, int], int] = {}
        self._sent: dict[tuple[str, int], int] = defaultdict(int)
        self._latency: dict[tuple[str, int], list[float]] = defaultdict(list)
        self._waiting: list[dict] = []
        self._done: set[int] = set()
        self._last_second = -1

    def add_tx(self, rsu: str, row: Mapping) -> None:
        if not row.get("sent", True) or row.get("run_t") is None:
            return
        second = int(math.floor(float(row["run_t"])))
        self._second_of[(rsu, int(row["seq"]))] = second
        self._sent[(rsu, second)] += 1
        self._last_second = max(self._last_second, second)

    def add_rx(self, row: Mapping) -> None:
        self._waiting.append(dict(row))
        self._match()

    def _match(self) -> None:
        left = []
        for row in self._waiting:
            second = self._second_of.get((str(row["rsu"]), int(row["seq"])))
            if second is None:
                left.append(row)  # its RSU's row has not reached the file yet
            elif second not in self._done and row.get("latency_ms") is not None:
                self._latency[(str(row["cav"]), second)].append(float(row["latency_ms"]))
        self._waiting = left

    def final(self, t: float) -> list[CpSecond]:
        """The seconds that ended at least ``settle_s`` before run time ``t`` and were not handed yet,
        one :class:`CpSecond` per CAV each, in second order."""
        self._match()
        out = []
        for second in range(0, self._last_second + 1):
            if second in self._done or second + 1 + self.settle_s > t:
                continue
            self._done.add(second)
            for cav, rsu in sorted(self.cav_rsu.items()):
                lat = self._latency.pop((cav, second), [])
                out.append(CpSecond(cav, rsu, second, self._sent.get((rsu, second), 0), len(lat),
                                    _median(lat) if lat else None, max(lat) if lat else None))
        return out


@dataclass(frozen=True)
class FusedFrame:
    """The objects CP gave or confirmed in one control step of a CAV, in its RSU's frame (``cp_fused``)."""

    cav: str
    rsu: str
    k: int
    objects: tuple[tuple[str, float, float], ...]
    """(source, x, y): source ``cp`` (only CP saw it) or ``both`` (an onboard object CP confirmed)."""


class FusedFrames:
    """``cp_fused`` rows grouped by CAV and step; a step is handed once a later step of its CAV arrives
    (a step's rows may be split over two flushes of the file)."""

    def __init__(self) -> None:
        self._open: dict[str, tuple[int, str, list]] = {}

    def add(self, rows: Iterable[Mapping]) -> list[FusedFrame]:
        out = []
        for row in rows:
            cav, k = str(row["cav"]), int(row["k"])
            current = self._open.get(cav)
            if current is not None and k > current[0]:
                out.append(FusedFrame(cav, current[1], current[0], tuple(current[2])))
                current = None
            if current is None or k > current[0]:
                current = (k, str(row["rsu"]), [])
                self._open[cav] = current
            if k == current[0]:
                current[2].append((str(row["source"]), float(row["x"]), float(row["y"])))
        return out


class LiveTables:
    """Follows a run folder's ``cp_tx``, ``cp_rx`` and ``cp_fused`` files (see the module docstring)."""

    def __init__(self, run_dir: str | Path, cav_rsu: Mapping[str, str], settle_s: float = SETTLE_S) -> None:
        self._tx = JsonlTail(run_dir, CP_TX)
        self._rx = JsonlTail(run_dir, CP_RX)
        self._fused_tail = JsonlTail(run_dir, CP_FUSED)
        self.cp = CpSeconds(cav_rsu, settle_s)
        self.fused = FusedFrames()

    def poll(self, t: float) -> tuple[list[CpSecond], list[FusedFrame]]:
        """Read what the files gained; the seconds final at run time ``t`` and the completed fused steps."""
        for rsu, row in self._tx.rows():
            self.cp.add_tx(rsu, row)
        for _, row in self._rx.rows():
            self.cp.add_rx(row)
        fused = self.fused.add(row for _, row in self._fused_tail.rows())
        return self.cp.final(t), fused
