"""timing_rows: the emulator's error and faults per direction and transport, from a packet log.

Built on logs written with PacketLog and read back with read_packet_log, so the
frames are what the links process really hands over.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from testbed.net.packet_log import COLUMNS as LOG_COLUMNS
from testbed.net.packet_log import PacketLog, read_packet_log
from testbed.net.timing import COLUMNS, LATE_AFTER_NS, timing_rows
from testbed.runs.schema import LINK_TIMING, TABLES

T0 = 1_700_000_000_000_000_000
UDP = "udp 127.0.0.1:40000>127.0.0.1:7447"
TCP = "tcp 127.0.0.1:40001>127.0.0.1:7448"
DOWN, UP = 0, 1
DELIVERED, LOST, QUEUE_DROP, OUTAGE, MTU_DROP, ERROR = range(6)


def write_log(path: Path, rows: list[tuple]) -> None:
    """rows: (ingress, egress, scheduled, direction, fate, flow, copy)."""
    with PacketLog(path) as log:
        for ing, egr, sch, d, fate, flow, copy in rows:
            log.record(ing, egr, 100, d, fate, log.flow_id(flow), copy, False, sch)


def by_key(rows: list[dict]) -> dict[tuple[str, str], dict]:
    return {(r["direction"], r["transport"]): r for r in rows}


def test_rows_are_the_declared_table() -> None:
    assert COLUMNS == TABLES[LINK_TIMING].names


def test_errors_late_and_fates_per_direction_and_transport(tmp_path: Path) -> None:
    ms = 1_000_000
    errors_ns = [0, 10_000, 20_000, 400_000, 300_000]  # 400 us is late at 0.3 ms, 300 us exactly is not
    rows = [(T0 + i, T0 + i + 5 * ms + e, T0 + i + 5 * ms, UP, DELIVERED, UDP, 0) for i, e in enumerate(errors_ns)]
    rows += [
        (T0 + 10, T0 + 10 + 5 * ms, T0 + 10 + 5 * ms, UP, DELIVERED, UDP, 1),  # a duplicate the link made
        (T0 + 11, -1, -1, UP, LOST, UDP, 0),
        (T0 + 12, -1, -1, UP, QUEUE_DROP, UDP, 0),
        (T0 + 13, -1, -1, UP, OUTAGE, UDP, 0),
        (T0 + 14, -1, -1, UP, MTU_DROP, UDP, 0),
        (T0 + 15, -1, -1, UP, ERROR, UDP, 0),
        # TCP down: two segments, one of them lost once on the way (a retransmission, not a packet more)
        (T0 + 20, T0 + 20 + 2 * ms - 50_000, T0 + 20 + 2 * ms, DOWN, DELIVERED, TCP, 0),  # written early: coalesced
        (T0 + 20, T0 + 20 + 3 * ms + 1_000, T0 + 20 + 3 * ms, DOWN, DELIVERED, TCP, 0),
        (T0 + 20, -1, -1, DOWN, LOST, TCP, 0),
    ]
    write_log(tmp_path / "l.parquet", rows)
    out = timing_rows(read_packet_log(tmp_path / "l.parquet"), {"down": 0, "up": 7}, link="cav-1.wifi")
    assert [(r["direction"], r["transport"]) for r in out] == [("down", "tcp"), ("up", "udp")]
    assert all(tuple(r) == COLUMNS and r["link"] == "cav-1.wifi" for r in out)
    up, down = by_key(out)[("up", "udp")], by_key(out)[("down", "tcp")]

    delivered_err = np.array(errors_ns + [0])
    assert up == {
        "link": "cav-1.wifi", "direction": "up", "transport": "udp", "release": None,
        "packets": 10, "delivered": 6, "emulated_drops": 4, "kernel_drops": 7, "send_errors": 1, "late": 1,
        "late_after_ms": LATE_AFTER_NS / 1e6,
        "err_p50_ms": float(np.percentile(delivered_err, 50)) / 1e6,
        "err_p99_ms": float(np.percentile(delivered_err, 99)) / 1e6,
        "err_max_ms": 0.4,
    }
    assert down["packets"] == 2 and down["delivered"] == 2 and down["emulated_drops"] == 1
    assert down["kernel_drops"] == 0 and down["late"] == 0
    assert down["err_max_ms"] == pytest.approx(0.001) and down["err_p50_ms"] == pytest.approx(-0.0245)

    # each row names the path that read and sent its transport; an unknown path or transport is refused
    paths = by_key(timing_rows(read_packet_log(tmp_path / "l.parquet"), [0, 7],
                               release_paths={"udp": "compiled", "tcp": "compiled-reader"}))
    assert (paths[("up", "udp")]["release"], paths[("down", "tcp")]["release"]) == ("compiled", "compiled-reader")
    with pytest.raises(ValueError, match="release_paths"):
        timing_rows(read_packet_log(tmp_path / "l.parquet"), [0, 7], release_paths={"udp": "asm"})

    # the threshold is a parameter: at 10 us three of the UDP packets are late
    strict = by_key(timing_rows(read_packet_log(tmp_path / "l.parquet"), [0, 7], 10_000))[("up", "udp")]
    assert strict["late"] == 3 and strict["late_after_ms"] == 0.01 and strict["link"] == ""


def test_no_delivered_packet_gives_nan_and_kernel_drops_alone_give_a_row(tmp_path: Path) -> None:
    write_log(tmp_path / "l.csv", [(T0, -1, -1, DOWN, LOST, UDP, 0), (T0 + 1, -1, -1, DOWN, OUTAGE, UDP, 0)])
    out = by_key(timing_rows(read_packet_log(tmp_path / "l.csv"), {"up": 3}))
    down, up = out[("down", "udp")], out[("up", "udp")]
    assert (down["packets"], down["delivered"], down["emulated_drops"], down["late"]) == (2, 0, 2, 0)
    assert all(math.isnan(down[k]) for k in ("err_p50_ms", "err_p99_ms", "err_max_ms"))
    # nothing of the up direction reached the log, the kernel dropped 3: still a row, with them
    assert (up["packets"], up["delivered"], up["kernel_drops"]) == (0, 0, 3) and math.isnan(up["err_max_ms"])
    assert set(out) == {("down", "udp"), ("up", "udp")}  # no row for a transport that carried nothing


def test_empty_log_gives_no_rows(tmp_path: Path) -> None:
    PacketLog(tmp_path / "l.parquet").close()
    assert timing_rows(read_packet_log(tmp_path / "l.parquet"), None) == []


def test_old_log_without_scheduled_ns_has_no_error_to_give(tmp_path: Path) -> None:
    """A log from before scheduled_ns: counts as before, errors NaN and late unknown (None), not 0."""
    write_log(tmp_path / "new.parquet", [(T0, T0 + 9, T0 + 5, UP, DELIVERED, UDP, 0), (T0, -1, -1, UP, LOST, UDP, 0)])
    pq.write_table(pq.read_table(tmp_path / "new.parquet").select([c for c in LOG_COLUMNS if c != "scheduled_ns"]),
                   tmp_path / "old.parquet")
    for frame in (read_packet_log(tmp_path / "old.parquet"),
                  read_packet_log(tmp_path / "new.parquet").drop(columns=["scheduled_ns"])):
        (row,) = timing_rows(frame, [0, 0])
        assert (row["packets"], row["delivered"], row["emulated_drops"], row["late"]) == (2, 1, 1, None)
        assert math.isnan(row["err_p50_ms"]) and math.isnan(row["err_max_ms"])


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    write_log(tmp_path / "l.parquet", [(T0, T0 + 9, T0 + 5, UP, DELIVERED, UDP, 0)])
    df = read_packet_log(tmp_path / "l.parquet")
    with pytest.raises(ValueError, match="sideways"):
        timing_rows(df, {"sideways": 1})
    with pytest.raises(ValueError, match="one per direction"):
        timing_rows(df, [1])
    with pytest.raises(ValueError, match="late_after_ns"):
        timing_rows(df, None, -1)
    with pytest.raises(ValueError, match="late_after_ns"):
        timing_rows(df, None, 0.3)  # milliseconds by mistake: refused, not read as 0.3 ns
    write_log(tmp_path / "q.parquet", [(T0, T0 + 9, T0 + 5, UP, DELIVERED, "quic a>b", 0)])
    with pytest.raises(ValueError, match="quic"):
        timing_rows(read_packet_log(tmp_path / "q.parquet"), None)


def test_a_frame_with_plain_strings_gives_the_same_rows(tmp_path: Path) -> None:
    """A frame built by hand (strings, not the reader's categoricals) is summed up the same way."""
    write_log(tmp_path / "l.parquet", [(T0, T0 + 9, T0 + 5, UP, DELIVERED, UDP, 0), (T0, -1, -1, UP, LOST, UDP, 0),
                                       (T0, T0 + 7, T0 + 2, DOWN, DELIVERED, TCP, 0)])
    df = read_packet_log(tmp_path / "l.parquet")
    plain = df.astype({"direction": str, "fate": str, "flow": str})
    assert timing_rows(plain, [1, 2]) == timing_rows(df, [1, 2])
    plain.loc[0, "fate"] = "vanished"
    with pytest.raises(ValueError, match="vanished"):
        timing_rows(plain, None)


def test_the_link_shells_real_packets_have_rows(tmp_path: Path) -> None:
    """The shell's labels (icmp, ipN, ip other) are the ``ip`` transport; a lost TCP segment of a real
    flow entered the link (the kernel resends it as a new packet); TUN kernel drops go to ``ip``."""
    ms = 1_000_000
    seg = "tcp 100.64.0.2:40000>100.64.0.1:5201"
    rows = [
        (T0, T0 + 5 * ms + 1000, T0 + 5 * ms, UP, DELIVERED, seg, 0),
        (T0 + 1, -1, -1, UP, LOST, seg, 0),
        (T0 + 2, T0 + 5 * ms + 2, T0 + 5 * ms + 2, UP, DELIVERED, seg, 0),  # the kernel's resend
        (T0 + 3, T0 + 5 * ms + 500_000, T0 + 5 * ms, UP, DELIVERED, "icmp 100.64.0.2>100.64.0.1", 0),
        (T0 + 4, -1, -1, DOWN, LOST, "ip47 100.64.0.1>100.64.0.2", 0),
        (T0 + 5, T0 + 6, T0 + 6, DOWN, DELIVERED, "ip other", 0),
    ]
    write_log(tmp_path / "s.parquet", rows)
    df = read_packet_log(tmp_path / "s.parquet")
    out = by_key(timing_rows(df, {"down": 0, "up": 4}, model_retransmits=False, kernel_drops_transport="ip"))
    assert set(out) == {("up", "tcp"), ("up", "ip"), ("down", "ip")}
    tcp, ip_up, ip_down = out[("up", "tcp")], out[("up", "ip")], out[("down", "ip")]
    assert (tcp["packets"], tcp["delivered"], tcp["emulated_drops"], tcp["kernel_drops"]) == (3, 2, 1, 0)
    assert (ip_up["packets"], ip_up["delivered"], ip_up["kernel_drops"], ip_up["late"]) == (1, 1, 4, 1)
    assert (ip_down["packets"], ip_down["delivered"], ip_down["emulated_drops"]) == (2, 1, 1)
    # the relays' defaults are unchanged: their model resent the lost segment, kernel drops are UDP's
    relay = by_key(timing_rows(df, {"down": 0, "up": 4}))
    assert relay[("up", "tcp")]["packets"] == 2 and relay[("up", "udp")]["kernel_drops"] == 4
    with pytest.raises(ValueError, match="kernel_drops_transport"):
        timing_rows(df, None, kernel_drops_transport="icmp")
