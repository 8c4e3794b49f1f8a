"""The CAVs' tables followed while the run writes them: per-second CP figures, fused steps."""

from __future__ import annotations

import json
import math

import pytest

from testbed.view.live_tables import CpSeconds, FusedFrames, JsonlTail


def _tx(seq: int, run_t: float, sent: bool = True) -> dict:
    return {"seq": seq, "run_t": run_t, "sent": sent}


def _rx(cav: str, seq: int, latency_ms: float, rsu: str = "rsu-1") -> dict:
    return {"cav": cav, "rsu": rsu, "seq": seq, "latency_ms": latency_ms}


def test_a_second_counts_sent_and_received_per_cav_once_settled() -> None:
    cp = CpSeconds({"a": "rsu-1", "b": "rsu-1"}, settle_s=3.0)
    cp.add_rx(_rx("a", 1, 4.0))  # before its RSU's row: waits for it
    for seq in range(20):
        cp.add_tx("rsu-1", _tx(seq, seq * 0.1, sent=seq != 5))  # seq 5 was not sent: not counted
    cp.add_rx(_rx("a", 0, 2.0))
    cp.add_rx(_rx("a", 2, 3.0))
    cp.add_rx(_rx("a", 15, 9.0))
    assert cp.final(3.99) == []  # second 0 ends at 1 s: final at 4 s
    first = cp.final(4.0)
    assert [(s.cav, s.second, s.sent, s.received) for s in first] == [("a", 0, 9, 3), ("b", 0, 9, 0)]
    assert first[0].latency_p50_ms == 3.0 and first[0].latency_max_ms == 4.0
    assert first[0].delivery == pytest.approx(3 / 9)
    assert first[1].delivery == 0.0 and first[1].latency_p50_ms is None  # an outage: nothing received
    cp.add_rx(_rx("b", 3, 1.0))  # late for a second already handed: not counted twice
    second = cp.final(math.inf)
    assert [(s.cav, s.second, s.received) for s in second] == [("a", 1, 1), ("b", 1, 0)]
    assert cp.final(math.inf) == []


def test_the_tail_reads_whole_lines_once(tmp_path) -> None:
    folder = tmp_path / "tables" / "cp_rx"
    folder.mkdir(parents=True)
    path = folder / "cavs.jsonl"
    tail = JsonlTail(tmp_path, "cp_rx")
    path.write_text(json.dumps({"seq": 1}) + "\n" + "{not json}\n" + '{"seq": 2', encoding="utf-8")
    assert tail.rows() == [("cavs", {"seq": 1})]  # a cut line skipped, a line being written waits
    with open(path, "a", encoding="utf-8") as fh:
        fh.write("}\n")
    assert tail.rows() == [("cavs", {"seq": 2})]
    assert tail.rows() == []
    assert JsonlTail(tmp_path, "cp_fused").rows() == []  # no table yet


def test_a_fused_step_is_handed_when_the_next_one_arrives() -> None:
    fused = FusedFrames()
    row = {"cav": "a", "rsu": "r", "source": "cp", "x": 1.0, "y": 2.0}
    assert fused.add([row | {"k": 3}]) == []
    assert fused.add([row | {"k": 3, "x": 5.0, "source": "both"}]) == []  # the same step over two flushes
    (frame,) = fused.add([row | {"k": 4}])
    assert (frame.cav, frame.rsu, frame.k, frame.objects) == ("a", "r", 3, (("cp", 1.0, 2.0), ("both", 5.0, 2.0)))
