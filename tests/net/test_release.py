"""The compiled release path (testbed/net/fast/_release.c): the UDP relay's sends at their egress
times on a native thread, without the GIL, with the Python model still deciding every fate.

Behaviour only: order, never early, what a cancel drops, what is recorded; the one timing claim
(a send does not wait for a thread holding the GIL) is shown by the order of events, with the
kernel's own receive stamps."""

from __future__ import annotations

import ctypes
import socket
import struct
import threading
import time

import pytest

from testbed.errors import UserError
from testbed.net import fast
from testbed.net.packet_log import read_packet_log
from testbed.net.reactor import Reactor
from testbed.net.realtime import PRESETS, RealtimeConfig, config_from_mapping
from testbed.net.runtime import LinkRelay
from testbed.net.sockets import ANCILLARY_BYTES, enable_rx_stamps, parse_ancillary
from tests.net.conftest import make_profile
from tests.waiting import wait_until

release = fast.releaser_module()
needs_compiled = pytest.mark.skipif(release is None, reason=f"compiled release path {fast.UNAVAILABLE}")
LOCAL = ("127.0.0.1", 0)


def stamped_sink() -> socket.socket:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    sink.bind(("127.0.0.1", 0))
    enable_rx_stamps(sink)
    sink.settimeout(2.0)
    return sink


def receive(sink: socket.socket, count: int) -> list[tuple[bytes, int]]:
    """``count`` datagrams with the kernel's arrival stamps."""
    out = []
    for _ in range(count):
        data, anc, _flags, _addr = sink.recvmsg(2048, ANCILLARY_BYTES)
        out.append((data, parse_ancillary(anc, -1)[0]))
    return out


_PYDLL = ctypes.PyDLL(None)


def hold_gil(seconds: float) -> int:
    """Sleep in a C call that keeps the GIL (a PyDLL call does not release it): no Python thread
    runs meanwhile, as behind a long zenoh callback or a gc pass. Returns a time before which the
    GIL was held throughout (the hold's start plus its length; a stamp taken after the return could
    come after another thread already ran)."""
    start = time.time_ns()
    _PYDLL.usleep(int(seconds * 1e6))
    return start + int(seconds * 1e9)


# ----------------------------------------------------------------------------- the native releaser


@needs_compiled
def test_sends_in_deadline_order_never_early_and_reports_each_send():
    sink, out = stamped_sink(), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r = release.Releaser(spin_ns=50_000)
    r.start()
    try:
        dest = release.pack_address(*sink.getsockname())
        base = time.time_ns() + 20_000_000
        offsets = [9, 3, 7, 1, 5, 5, 0, 8]  # pushed out of order; two due at the same time
        for i, off in enumerate(offsets):
            r.push(base + off * 1_000_000, out.fileno(), dest, struct.pack("<I", i), "owner", ("item", i))
        got = receive(sink, len(offsets))
        done: list = []
        wait_until(lambda: done.extend(r.drain()) or len(done) == len(offsets), 2.0, "every send reported")
    finally:
        r.stop()
        sink.close()
        out.close()
    order = [struct.unpack("<I", d)[0] for d, _ in got]
    # by deadline, and among equal deadlines in push order
    assert order == sorted(range(len(offsets)), key=lambda i: (offsets[i], i))
    for (owner, item, t_out, result), i in zip(sorted(done, key=lambda d: d[2]), order):
        assert owner == "owner" and item == ("item", i) and result == 4
        assert t_out >= base + offsets[i] * 1_000_000  # never before its time
    stats = r.stats()
    assert stats["sent"] == len(offsets) and stats["send_errors"] == 0


@needs_compiled
def test_sends_while_another_thread_holds_the_gil():
    """Every datagram reaches the kernel at its time although this thread holds the GIL until after
    the last deadline: the kernel's stamps all precede the end of the hold. Sent by reactor timers
    (the Python path), none could leave before the hold ended."""
    sink, out = stamped_sink(), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r = release.Releaser(spin_ns=0)
    r.start()
    try:
        dest = release.pack_address(*sink.getsockname())
        deadlines = [time.time_ns() + (20 + 2 * i) * 1_000_000 for i in range(10)]
        for i, d in enumerate(deadlines):
            r.push(d, out.fileno(), dest, struct.pack("<I", i), None, i)
        hold_start = time.time_ns()
        hold_end = hold_gil(0.08)
        got = receive(sink, len(deadlines))
    finally:
        r.stop()
        sink.close()
        out.close()
    assert hold_start < deadlines[0] and hold_end > deadlines[-1]
    stamps = [t for _, t in got]
    assert all(d <= t < hold_end for d, t in zip(deadlines, stamps))


def test_reactor_timers_wait_for_the_gil():
    """The contrast: the same sends on reactor timers (the Python release path) all leave after the hold."""
    sink, out = stamped_sink(), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    reactor = Reactor(realtime=RealtimeConfig(release="python"))
    reactor.start()
    try:
        address = sink.getsockname()
        deadlines = [time.time_ns() + (20 + 2 * i) * 1_000_000 for i in range(10)]
        reactor.run_sync(lambda: [reactor.call_at(d, lambda i: out.sendto(struct.pack("<I", i), address), i)
                                  for i, d in enumerate(deadlines)])
        hold_start = time.time_ns()
        hold_end = hold_gil(0.08)
        got = receive(sink, len(deadlines))
    finally:
        reactor.close()
        sink.close()
        out.close()
    assert hold_start < deadlines[0] and hold_end > deadlines[-1]
    assert all(t >= hold_end for _, t in got)


@needs_compiled
def test_cancel_drops_only_the_owners_queued_datagrams_and_returns_its_sent_ones():
    sink, out = stamped_sink(), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r = release.Releaser()
    r.start()
    try:
        dest = release.pack_address(*sink.getsockname())
        later = time.time_ns() + 10_000_000_000
        a, b = object(), object()
        for i in range(5):
            r.push(later, out.fileno(), dest, b"a", a, i)
        r.push(time.time_ns() + 5_000_000, out.fileno(), dest, b"b", b, 0)
        assert r.cancel(a) == (5, [])
        assert receive(sink, 1)[0][0] == b"b"
        wait_until(lambda: r.queued() == 1, 2.0, "b's send")  # b's send, waiting to be drained
        # a cancel hands back what was already sent of the owner's, for it to account; drain has none left
        dropped, sent = r.cancel(b)
        assert dropped == 0 and [(item, result) for item, _t, result in sent] == [(0, 1)]
        assert r.drain() == [] and r.queued() == 0
    finally:
        r.stop()
        sink.close()
        out.close()


@needs_compiled
def test_an_entry_handed_over_after_its_deadline_counts_as_the_callers_lateness():
    """pushed_late tells the Python side's lateness (a record admitted after its egress time had
    passed) apart from the thread's own: only the entry already due at the push is counted."""
    sink, out = stamped_sink(), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r = release.Releaser(late_ns=1_000_000)
    r.start()
    address = release.pack_address(*sink.getsockname())
    now = time.time_ns()
    r.push(now - 50_000_000, out.fileno(), address, b"late", None, 0)
    r.push(now + 200_000_000, out.fileno(), address, b"on time", None, 1)
    assert [d for d, _ in receive(sink, 2)] == [b"late", b"on time"]
    r.stop()
    stats = r.stats()
    assert stats["pushed_late"] == 1 and stats["sent"] == 2
    sink.close()
    out.close()


@needs_compiled
def test_a_failed_send_is_reported_with_its_errno():
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r = release.Releaser()
    r.start()
    try:
        # a datagram larger than UDP allows: EMSGSIZE, reported, not raised on the thread
        r.push(time.time_ns(), out.fileno(), release.pack_address("127.0.0.1", 9), b"x" * 70_000, None, 1)
        done: list = []
        wait_until(lambda: done.extend(r.drain()) or done, 2.0, "the failed send reported")
    finally:
        r.stop()
        out.close()
    assert done[0][3] < 0 and r.stats()["send_errors"] == 1


@needs_compiled
def test_pack_address_and_bad_input_refused():
    assert len(release.pack_address("127.0.0.1", 80)) == 16
    assert len(release.pack_address("::1", 80)) == 28
    with pytest.raises(ValueError):
        release.pack_address("localhost", 80)  # names are not resolved on the send path
    with pytest.raises(ValueError):
        release.pack_address("127.0.0.1", 70_000)
    r = release.Releaser()
    with pytest.raises(TypeError):
        r.push(0, 3, None, "text, not bytes", None, None)
    with pytest.raises(ValueError):
        r.push(0, -1, None, b"x", None, None)
    with pytest.raises(ValueError):
        release.Releaser(max_spin_share=0)


# ----------------------------------------------------------------------------- the relay on it


def relay_log(tmp_path, realtime: RealtimeConfig, count: int = 100):
    sink = stamped_sink()
    log_path = tmp_path / f"{realtime.release}.parquet"
    with LinkRelay(make_profile(delay={"base_ms": 5.0}), udp=[(LOCAL, sink.getsockname())], log_path=log_path,
                   realtime=realtime) as relay:
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(count):
            sender.sendto(struct.pack("<I", i) + b"x" * 96, relay.udp_addresses[0])
            time.sleep(0.0005)
        got = receive(sink, count)
        counters = relay.counters()
        sender.close()
    sink.close()
    # the run's link_timing rows name the path that ran (the release column)
    counters["timing_rows_release"] = {(r["direction"], r["transport"]): r["release"] for r in relay.timing_rows()}
    return read_packet_log(log_path), counters, got


@pytest.mark.parametrize("path", ["python", "compiled"])
def test_the_relay_logs_the_models_schedule_and_its_sends_on_either_path(tmp_path, path, no_leaks):
    if path == "compiled" and release is None:
        pytest.skip(f"compiled release path {fast.UNAVAILABLE}")
    log, counters, got = relay_log(tmp_path, RealtimeConfig(release=path))
    assert [struct.unpack("<I", d[:4])[0] for d, _ in got] == list(range(100))
    up = log[(log.direction == "up") & (log.fate == "delivered")]
    assert len(up) == 100
    assert ((up.scheduled_ns - up.ingress_ns) == 5_000_000).all()  # the model decided, as before
    assert (up.egress_ns >= up.scheduled_ns).all()  # never early
    assert counters["up"]["delivered"]["packets"] == 100  # counted at once, not one collection later
    assert counters["timing"]["release"] == path
    assert counters["timing"]["mechanisms"]["compiled_release"] == ("on" if path == "compiled" else "off")
    assert counters["timing_rows_release"] == {("up", "udp"): path}


class _RecordsLate:
    """The compiled module, with a release thread that waits ``hold_ns`` between a batch's sends and
    their record: the window in which a receiver already holds a datagram the thread has not
    recorded, which a loaded host opens now and then (CI once counted 99 of 100)."""

    def __init__(self, module, hold_ns: int):
        self._module, self._hold_ns = module, hold_ns

    def __getattr__(self, name):
        return getattr(self._module, name)

    def Releaser(self, **kwargs):  # noqa: N802 (the module's class name)
        return self._module.Releaser(record_delay_ns=self._hold_ns, **kwargs)


@needs_compiled
def test_counters_read_after_the_last_arrival_count_every_send(tmp_path, monkeypatch, no_leaks):
    import testbed.net.reactor as reactor_module

    monkeypatch.setattr(reactor_module, "releaser_module", lambda: _RecordsLate(release, 30_000_000))
    _log, counters, got = relay_log(tmp_path, RealtimeConfig(release="compiled"), count=10)
    assert len(got) == 10
    assert counters["up"]["delivered"]["packets"] == 10  # the batch in flight was waited for


@needs_compiled
def test_the_control_ports_counters_count_every_send(monkeypatch, no_leaks):
    import json

    import testbed.net.reactor as reactor_module

    monkeypatch.setattr(reactor_module, "releaser_module", lambda: _RecordsLate(release, 30_000_000))
    sink = stamped_sink()
    ctl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ctl.settimeout(5.0)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with LinkRelay(make_profile(delay={"base_ms": 5.0}), udp=[(LOCAL, sink.getsockname())], control=LOCAL,
                       realtime=RealtimeConfig(release="compiled")) as relay:
            for i in range(10):
                sender.sendto(struct.pack("<I", i), relay.udp_addresses[0])
                time.sleep(0.0005)
            receive(sink, 10)
            ctl.sendto(json.dumps({"counters": True}).encode(), relay.control_bound)
            reply = json.loads(ctl.recvfrom(65536)[0])
    finally:
        for sock in (sink, ctl, sender):
            sock.close()
    assert reply["counters"]["up"]["delivered"]["packets"] == 10


@needs_compiled
def test_a_settled_drain_waits_for_the_batch_in_flight(no_leaks):
    sink = stamped_sink()
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r = release.Releaser(record_delay_ns=200_000_000)
    r.start()
    try:
        r.push(time.time_ns(), out.fileno(), release.pack_address(*sink.getsockname()), b"x", None, 1)
        sink.recv(16)  # arrived: the thread now holds it unrecorded for 200 ms
        assert r.drain() == []  # the plain drain does not wait (the loop's own, every 2 ms)
        settled = r.drain(settle=True)
    finally:
        r.stop()
        out.close()
        sink.close()
    assert [(item, result) for _owner, item, _t, result in settled] == [(1, 1)]
    with pytest.raises(ValueError, match="record_delay_ns"):
        release.Releaser(record_delay_ns=-1)


def test_without_the_extension_the_relay_falls_back_and_says_why(tmp_path, monkeypatch, no_leaks):
    import testbed.net.reactor as reactor_module

    monkeypatch.setattr(reactor_module, "releaser_module", lambda: None)
    monkeypatch.setattr(reactor_module, "UNAVAILABLE", "not built (test)")
    log, counters, _got = relay_log(tmp_path, RealtimeConfig(release="compiled"), count=20)
    assert counters["up"]["delivered"]["packets"] == 20
    assert counters["timing"]["release"] == "python"
    assert counters["timing"]["mechanisms"]["compiled_release"] == "refused: not built (test)"


def test_release_is_validated_and_rt_asks_for_the_compiled_path():
    assert PRESETS["rt"].release == "compiled" and PRESETS["off"].release == "python"
    with pytest.raises(UserError, match="release"):
        config_from_mapping({"base": "rt", "release": "asm"}, "x.yaml")
    with pytest.raises(UserError, match="release"):
        config_from_mapping({"release": 1}, "x.yaml")
    assert config_from_mapping({"base": "rt", "release": "python"}).release == "python"


@needs_compiled
def test_a_stopped_reactor_leaves_no_release_thread_and_counts_its_sends():
    reactor = Reactor(realtime=RealtimeConfig(release="compiled"))
    reactor.start()
    assert reactor.run_sync(lambda: reactor.releaser is not None)
    reactor.close()
    info = reactor.timing_info()
    assert reactor.releaser is None and info["release"] == "compiled" and info["release_thread"]["sent"] == 0


# ----------------------------------------------------------------------------- TCP records on it


def connect_through(relay: LinkRelay, server: socket.socket) -> tuple[socket.socket, socket.socket]:
    """A client connected through ``relay``'s first TCP relay (no Nagle) to ``server``, and the
    server's side of it, both with a 5 s timeout."""
    client = socket.create_connection(relay.tcp_addresses[0], timeout=5)
    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    server.settimeout(5)
    conn, _ = server.accept()
    conn.settimeout(5)
    return client, conn


def tcp_through(tmp_path, records: list[bytes], stall_s: float = 0.0, pace_s: float = 0.0005,
                release_path: str = "compiled-tcp"):
    """``records`` sent one by one through a compiled-release relay (5 ms) to a target that reads
    nothing for ``stall_s`` with a 4 KB window (the relay's writes fall short meanwhile); what the
    target received, the packet log, and the release thread's counters."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    log_path = tmp_path / "tcp.parquet"
    received = bytearray()
    with LinkRelay(make_profile(delay={"base_ms": 5.0}), tcp=[(LOCAL, server.getsockname())], log_path=log_path,
                   realtime=RealtimeConfig(release=release_path)) as relay:
        client, conn = connect_through(relay, server)
        # the relay's side of the target connection: a small send buffer too, so writes fall short soon
        relay.reactor.run_sync(lambda: [c.upstream.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
                                        for c in relay.tcp_relays[0].connections.values()])
        t_read = time.monotonic() + stall_s
        for record in records:
            client.sendall(record)
            time.sleep(pace_s)
        time.sleep(max(t_read - time.monotonic(), 0))
        client.shutdown(socket.SHUT_WR)
        while chunk := conn.recv(1 << 16):
            received.extend(chunk)
        conn.close()
        client.close()
        info = relay.counters()["timing"]
    server.close()
    return bytes(received), read_packet_log(log_path), info


#: the TCP paths on the release thread: read by the reactor (Python), or by the compiled reader thread
TCP_COMPILED = ["compiled-tcp", "compiled-reader"]


@needs_compiled
@pytest.mark.parametrize("path", TCP_COMPILED)
def test_tcp_records_leave_on_the_release_thread_at_their_time(tmp_path, path, no_leaks):
    records = [struct.pack("<I", i) + bytes(196) for i in range(80)]
    received, log, info = tcp_through(tmp_path, records, release_path=path)
    assert received == b"".join(records)
    up = log[(log.direction == "up") & (log.fate == "delivered")]
    # TCP keeps no record boundaries: on a busy host the relay reads two records at once (76 reads of 80)
    assert 0 < len(up) <= 80 and up["bytes"].sum() == 80 * 200
    assert ((up.scheduled_ns - up.ingress_ns) == 5_000_000).all()
    assert (up.egress_ns >= up.scheduled_ns).all()  # written at its time, not coalesced early
    # one write per segment read (coalesced reads are one segment), every one on the release thread
    assert info["release_thread"]["sent"] == len(up) and info["release_tcp"]
    assert info["release_path"] == {"udp": "compiled", "tcp": path}
    if path == "compiled-reader":  # every byte came through the reader thread, with the kernel's stamps
        # the client's EOF; the target's close may come before the relay stops, or after
        assert info["reader_thread"]["bytes"] == 80 * 200 and info["reader_thread"]["eofs"] in (1, 2)
        # bytes that reached the accepted socket before the relay turned its stamps on have none:
        # the first record or two, read with the thread's own clock
        assert 0 < info["reader_thread"]["reads"] - 2 <= info["reader_thread"]["kernel_stamps"]


@needs_compiled
def test_plain_compiled_leaves_tcp_records_on_reactor_timers(tmp_path, no_leaks):
    records = [struct.pack("<I", i) + bytes(196) for i in range(20)]
    received, _log, info = tcp_through(tmp_path, records, release_path="compiled")
    assert received == b"".join(records)
    assert info["release"] == "compiled" and not info["release_tcp"] and info["release_thread"]["sent"] == 0
    assert info["release_path"] == {"udp": "compiled", "tcp": "python"} and info["tcp_reader"] == "python"


@needs_compiled
@pytest.mark.parametrize("path", TCP_COMPILED)
def test_a_tcp_target_that_stops_reading_gets_the_stream_intact_and_in_order(tmp_path, path, no_leaks):
    """The release thread's writes fall short while the target reads nothing: it stops writing to that
    socket, the relay takes back what it held and writes the rest itself, in order. Without the block
    after a short write, a later record would go out before the rest of the short one."""
    records = [struct.pack("<I", i) + bytes([i % 251]) * 996 for i in range(300)]
    received, log, info = tcp_through(tmp_path, records, stall_s=0.3, pace_s=0.0002, release_path=path)
    assert info["release_thread"]["short_writes"] >= 1
    assert len(received) == len(records) * 1000
    assert received == b"".join(records)
    up = log[(log.direction == "up") & (log.fate == "delivered")]
    assert up["bytes"].sum() == len(received)


@needs_compiled
@pytest.mark.parametrize("path", TCP_COMPILED)
def test_an_outage_takes_back_what_the_release_thread_holds(tmp_path, path, no_leaks):
    """Records 0.5 ms apart through a 20 ms link, then the link goes down for 0.2 s: within a
    collection the pipe takes back the ~40 records the release thread held, none reaches the target
    while the link is down, and all arrive, in order, after it."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    arrivals: list[tuple[int, bytes]] = []
    with LinkRelay(make_profile(delay={"base_ms": 20.0}), tcp=[(LOCAL, server.getsockname())],
                   realtime=RealtimeConfig(release=path)) as relay:
        client, conn = connect_through(relay, server)
        enable_rx_stamps(conn)

        def read() -> None:  # the kernel's stamp of each read's newest segment: when it reached the target
            while True:
                data, anc, _flags, _addr = conn.recvmsg(1 << 16, ANCILLARY_BYTES)
                if not data:
                    return
                arrivals.append((parse_ancillary(anc, time.time_ns())[0], data))

        reader = threading.Thread(target=read)
        reader.start()
        records = [struct.pack("<I", i) + bytes(96) for i in range(200)]
        for record in records[:100]:
            client.sendall(record)
            time.sleep(0.0005)
        relay.link.set_outage(True)
        t_on = time.time_ns()
        time.sleep(0.2)  # deliberate: the stimulus, a 200 ms outage with records in the thread
        t_off = time.time_ns()
        relay.link.set_outage(False)
        for record in records[100:]:
            client.sendall(record)
        client.shutdown(socket.SHUT_WR)
        reader.join(10)
        conn.close()
        client.close()
        info = relay.counters()["timing"]
    server.close()
    assert b"".join(c for _, c in arrivals) == b"".join(records)
    assert any(t < t_on for t, _ in arrivals) and any(t > t_off for t, _ in arrivals)
    # the grace: one collection (2 ms) for the pipe to see the outage, and this thread's own lateness
    grace = 10_000_000
    assert not [n for t, n in arrivals if t_on + grace < t < t_off], "records reached the target during the outage"
    assert info["release_thread"]["sent"] >= 1
