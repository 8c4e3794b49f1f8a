"""The compiled TCP reader (testbed/net/fast/_release.c, ``Reader``): a native thread that reads the
TCP relay's sockets as the kernel gets bytes and stamps each read, without the GIL.

Behaviour only: order, tokens, what a removed socket leaves in the kernel, EOF and errors reported
once, bad input refused; the one timing claim (a read does not wait for a thread holding the GIL) is
shown by the order of events, as in test_release."""

from __future__ import annotations

import os
import select
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from testbed.net import fast
from testbed.net.packet_log import read_packet_log
from testbed.net.reactor import Reactor
from testbed.net.realtime import RealtimeConfig
from testbed.net.runtime import LinkRelay
from testbed.net.sockets import ANCILLARY_BYTES, enable_rx_stamps, parse_ancillary
from tests.net.conftest import make_profile
from tests.net.test_release import connect_through, hold_gil

release = fast.releaser_module()
needs_compiled = pytest.mark.skipif(release is None, reason=f"compiled reader {fast.UNAVAILABLE}")


def tcp_pair(stamps: bool = True) -> tuple[socket.socket, socket.socket]:
    """(sender, receiver) of one loopback TCP connection, Nagle off; the receiver with kernel stamps."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    sender = socket.create_connection(server.getsockname(), timeout=5)
    sender.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    receiver, _ = server.accept()
    server.close()
    receiver.setblocking(False)
    if stamps:
        enable_rx_stamps(receiver)
    return sender, receiver


def drain_until(reader, count: int, timeout: float = 5.0) -> list[tuple[int, int, bytes, int]]:
    """At least ``count`` reads, waiting on the reader's eventfd as the reactor does."""
    out: list = []
    deadline = time.monotonic() + timeout
    while len(out) < count and time.monotonic() < deadline:
        select.select([reader.fileno()], [], [], 0.2)
        out += reader.drain()
    return out


@pytest.fixture
def reader():
    r = release.Reader()
    r.start()
    yield r
    r.stop()


@needs_compiled
def test_reads_come_in_order_with_their_token_and_the_kernels_stamp(reader):
    sender, receiver = tcp_pair()
    reader.add(receiver.fileno(), 7)
    sent_at = []
    for i in range(5):
        sent_at.append(time.time_ns())
        sender.sendall(struct.pack("<I", i) * 50)
        got = drain_until(reader, 1)  # one read each: the next is sent only once this one was read
        assert [(token, data, err) for token, _, data, err in got] == [(7, struct.pack("<I", i) * 50, 0)]
        stamp = got[0][1]
        assert sent_at[-1] <= stamp <= time.time_ns()  # when the kernel had the bytes, before the drain
    stats = reader.stats()
    assert stats["reads"] == 5 and stats["bytes"] == 1000 and stats["kernel_stamps"] == 5
    sender.close()
    receiver.close()


@needs_compiled
def test_a_removed_socket_is_read_no_more_and_its_bytes_stay_in_the_kernel(reader):
    sender, receiver = tcp_pair()
    reader.add(receiver.fileno(), 1)
    assert reader.remove(receiver.fileno()) is True
    assert reader.remove(receiver.fileno()) is False  # not watched any more
    sender.sendall(b"kept")
    receiver.setblocking(True)
    receiver.settimeout(5)
    assert receiver.recv(16) == b"kept"  # the thread did not take them
    assert reader.drain() == [] and reader.stats()["reads"] == 0
    sender.close()
    receiver.close()


@needs_compiled
def test_eof_is_reported_once_and_the_socket_leaves_the_set(reader):
    sender, receiver = tcp_pair()
    reader.add(receiver.fileno(), 3)
    sender.sendall(b"last")
    sender.close()
    got = drain_until(reader, 2)
    assert [(t, d, e) for t, _, d, e in got] == [(3, b"last", 0), (3, b"", 0)]
    stats = reader.stats()
    assert stats["eofs"] == 1 and stats["watched"] == 0
    receiver.close()


@needs_compiled
def test_a_descriptor_number_closed_without_remove_and_reused_is_read_again(reader):
    """A socket closed without remove() leaves the epoll set by itself; a new socket on the same
    number, added again, is watched (not taken for the old one still listed) and read with its token."""
    sender, receiver = tcp_pair()
    fd = receiver.fileno()
    reader.add(fd, 1)
    receiver.close()
    sender.close()
    sender2, receiver2 = tcp_pair()
    if receiver2.fileno() != fd:  # (the kernel may have given it that number already)
        os.dup2(receiver2.fileno(), fd)  # the same number, now the new connection's socket
        receiver2.close()
    try:
        reader.add(fd, 2)
        sender2.sendall(b"new")
        got = drain_until(reader, 1)
        assert [(t, d) for t, _, d, _ in got] == [(2, b"new")]
    finally:
        reader.remove(fd)
        if receiver2.fileno() == fd:
            receiver2.close()
        else:
            os.close(fd)
        sender2.close()


@needs_compiled
def test_a_read_does_not_wait_for_a_thread_holding_the_gil(reader):
    """Without kernel stamps the thread stamps its read with its own clock: the stamp falls inside a
    GIL hold that began right after the send, so the read did not wait for the GIL."""
    sender, receiver = tcp_pair(stamps=False)
    reader.add(receiver.fileno(), 9)
    sender.sendall(b"while held")
    held_until = hold_gil(0.3)
    got = drain_until(reader, 1)
    assert got and got[0][2] == b"while held" and got[0][1] < held_until
    assert reader.stats()["kernel_stamps"] == 0
    sender.close()
    receiver.close()


@needs_compiled
def test_bad_input_refused():
    with pytest.raises(ValueError):
        release.Reader(fifo_priority=100)
    with pytest.raises(ValueError):
        release.Reader(chunk=0)
    r = release.Reader()
    with pytest.raises(ValueError):
        r.add(-1, 1)
    with pytest.raises(TypeError):
        r.add("3", 1)
    with pytest.raises(OSError):
        r.add(999_999, 1)  # not an open descriptor: epoll refuses it
    with pytest.raises(TypeError):
        r.add(3)


# ----------------------------------------------------------------------------- the relay on it


def test_without_the_extension_the_tcp_relay_reads_in_python_and_says_why(monkeypatch, no_leaks):
    import testbed.net.reactor as reactor_module

    monkeypatch.setattr(reactor_module, "releaser_module", lambda: None)
    monkeypatch.setattr(reactor_module, "UNAVAILABLE", "not built (test)")
    reactor = Reactor(realtime=RealtimeConfig(release="compiled-reader"))
    reactor.start()
    assert reactor.run_sync(lambda: reactor.tcp_reader is None and reactor.releaser is None)
    reactor.close()
    info = reactor.timing_info()
    assert info["mechanisms"]["compiled_reader"] == "refused: not built (test)"
    assert info["release_path"] == {"udp": "python", "tcp": "python"}


@needs_compiled
def test_records_sent_during_an_outage_wait_and_arrive_in_order_after_it(no_leaks):
    """The reader thread reads what arrives while the link is down; the pipe keeps it (it does not
    enter the link) and sends it once the link is back, in order, none of it during the outage."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    arrivals: list[tuple[int, bytes]] = []
    with LinkRelay(make_profile(delay={"base_ms": 2.0}), tcp=[(("127.0.0.1", 0), server.getsockname())],
                   realtime=RealtimeConfig(release="compiled-reader")) as relay:
        client, conn = connect_through(relay, server)
        enable_rx_stamps(conn)
        records = [struct.pack("<I", i) + bytes(60) for i in range(30)]
        client.sendall(records[0])
        assert conn.recv(64) == records[0]
        relay.link.set_outage(True)
        for record in records[1:]:
            client.sendall(record)
        time.sleep(0.1)  # deliberate: the stimulus, records that arrive during a 100 ms outage
        t_off = time.time_ns()
        relay.link.set_outage(False)
        client.shutdown(socket.SHUT_WR)
        while True:
            data, anc, _flags, _addr = conn.recvmsg(1 << 16, ANCILLARY_BYTES)
            if not data:
                break
            arrivals.append((parse_ancillary(anc, time.time_ns())[0], data))
        conn.close()
        client.close()
        info = relay.counters()["timing"]
        stalls = relay.tcp_relays[0].stalls
    server.close()
    assert stalls >= 1  # the pipe found the link down with bytes the thread had read
    assert b"".join(d for _, d in arrivals) == b"".join(records[1:])
    assert all(t >= t_off for t, _ in arrivals)  # nothing crossed the link while it was down
    assert info["reader_thread"]["reads"] >= 1 and info["release_path"]["tcp"] == "compiled-reader"


#: a child that sends 4 records 80 ms apart on the connected socket it inherits (descriptor 3 here)
_SENDER = ("import socket, time; s = socket.socket(fileno=3); time.sleep(0.05)\n"
           "for i in range(4):\n    s.sendall(bytes([i]) * 64); time.sleep(0.08)")


@pytest.mark.parametrize("path", ["compiled", "compiled-reader"])
def test_records_that_arrive_while_the_gil_is_held_keep_their_own_ingress(tmp_path, path, no_leaks):
    """The defect the reader thread removes: 4 records arrive 80 ms apart while this process holds
    the GIL. The reactor reads them only afterwards, in one read with one stamp (the newest's), so
    the first three enter the link up to 240 ms late; the reader thread reads and stamps each."""
    if path == "compiled-reader" and release is None:
        pytest.skip(f"compiled reader {fast.UNAVAILABLE}")
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    log_path = tmp_path / "tcp.parquet"
    with LinkRelay(make_profile(delay={"base_ms": 1.0}), tcp=[(("127.0.0.1", 0), server.getsockname())],
                   log_path=log_path, realtime=RealtimeConfig(release=path)) as relay:
        client, conn = connect_through(relay, server)
        child = subprocess.Popen([sys.executable, "-S", "-c", _SENDER.replace("fileno=3", f"fileno={client.fileno()}")],
                                 pass_fds=[client.fileno()])
        held_until = hold_gil(0.8)  # the child sends all 4 meanwhile
        assert child.wait(10) == 0
        received = b""
        while len(received) < 256:
            received += conn.recv(1024)
        conn.close()
        client.close()
    server.close()
    assert received == b"".join(bytes([i]) * 64 for i in range(4))
    up = read_packet_log(log_path)
    up = up[(up.direction == "up") & (up.fate == "delivered")]
    if path == "compiled-reader":
        assert len(up) == 4 and up.ingress_ns.is_monotonic_increasing and up.ingress_ns.nunique() == 4
        assert (up.ingress_ns < held_until).all()  # stamped while the GIL was held
    else:
        assert len(up) < 4  # read together after the hold: fewer stamps than records


def test_record_parts_puts_each_record_in_the_segment_that_holds_its_last_byte():
    from testbed.net.bench import record_parts

    # 3 records of 100 B in 2 segments (150 B, 150 B): records 0 and 1 end in segment 0 and 1
    # (offsets 100 and 200), record 2 at 300 in segment 1; record 3 is past the log's end
    log = {"bytes": [150, 150], "ingress": [1_000_000, 3_000_000], "scheduled": [6_000_000, 8_000_000],
           "egress": [6_100_000, 8_500_000]}
    rows = np.array([[0, 0, 6_200_000, 100], [1, 1_000_000, 8_600_000, 100], [2, 2_000_000, 8_700_000, 100],
                     [3, 3_000_000, 9_000_000, 100]], dtype=np.int64)
    parts = record_parts(rows, log, 100, direct_median_ms=0.05)
    assert np.allclose(parts["ingress"], [1.0 - 0.05, 2.0 - 0.05, 1.0 - 0.05])
    assert np.allclose(parts["send"], [0.1, 0.5, 0.5])
    assert np.allclose(parts["out"], [0.1 - 0.05, 0.1 - 0.05, 0.2 - 0.05])
    assert all(len(v) == 0 for v in record_parts(rows[:0], log, 100, 0.0).values())
