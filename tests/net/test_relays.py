"""UDP and TCP relays over loopback: bytes arrive, in order, late by what the profile says,
replies find their way back, concurrent clients stay apart, and nothing is left behind."""

from __future__ import annotations

import hashlib
import json
import os
import socket
import struct
import threading
import time

import pytest

from testbed.net.packet_log import read_packet_log
from testbed.net.runtime import LinkRelay
from tests.net.conftest import make_profile
from tests.waiting import wait_until

LOCAL = ("127.0.0.1", 0)
#: bound on every wait below: each returns as soon as what it waits for happens
DEADLINE_S = 10.0


def udp_client(timeout: float = 2.0) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(timeout)
    return sock


def echo_round_trips(sock: socket.socket, address, count: int, size: int = 200):
    """Send ``count`` numbered datagrams, one at a time, and collect (seq, rtt_s) of the echoes
    (each waits for its echo, so none queues behind another)."""
    out = []
    for seq in range(count):
        t0 = time.perf_counter()
        sock.sendto(struct.pack("<I", seq) + b"x" * (size - 4), address)
        data, _ = sock.recvfrom(65536)
        out.append((struct.unpack_from("<I", data)[0], time.perf_counter() - t0))
    return out


def up_handled(relay: LinkRelay) -> int:
    """Datagrams the relay's up direction has decided on, whatever their fate (a delivered one
    counts once it has left): the relay has taken them off its socket."""
    return sum(fate["packets"] for fate in relay.counters()["up"].values())


def send_paced(sock: socket.socket, address, payloads: list[bytes], relay: LinkRelay, window: int = 50) -> None:
    """Send ``payloads`` to ``address``, waiting after every ``window`` datagrams until the relay has
    handled them: a burst could overflow the relay's socket buffer (a kernel drop, not a link loss)."""
    for i, payload in enumerate(payloads):
        sock.sendto(payload, address)
        if i % window == window - 1:
            wait_until(lambda n=i + 1: up_handled(relay) >= n, DEADLINE_S, f"the relay to handle datagram {i + 1}",
                       detail=lambda: f"it handled {up_handled(relay)}")


# ----------------------------------------------------------------------------- UDP


def test_udp_round_trip_pays_both_directions_delay(udp_echo, no_leaks):
    profile = make_profile(delay={"base_ms": 3.0})
    with LinkRelay(profile, udp=[(LOCAL, udp_echo.address)]) as relay:
        sock = udp_client()
        trips = echo_round_trips(sock, relay.udp_addresses[0], 50)
        sock.close()
        counters = relay.counters()
    rtts = sorted(rtt for _, rtt in trips)
    assert [seq for seq, _ in trips] == list(range(50))
    # 3 ms each way; the scheduler is never early, and loopback + Python add well under 2 ms
    assert rtts[0] >= 0.006
    assert rtts[len(rtts) // 2] < 0.008
    assert counters["up"]["delivered"]["packets"] == 50
    assert counters["down"]["delivered"]["packets"] == 50


def test_udp_each_client_gets_its_own_upstream_socket(udp_echo, no_leaks):
    profile = make_profile(delay={"base_ms": 1.0})
    with LinkRelay(profile, udp=[(LOCAL, udp_echo.address)]) as relay:
        clients = [udp_client() for _ in range(5)]
        results: dict[int, list] = {}

        def run(i: int) -> None:
            sock = clients[i]
            sock.sendto(f"client-{i}".encode(), relay.udp_addresses[0])
            results[i] = [sock.recvfrom(100)[0] for _ in range(1)]

        threads = [threading.Thread(target=run, args=(i,)) for i in range(5)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for sock in clients:
            sock.close()
    assert {i: r[0] for i, r in results.items()} == {i: f"client-{i}".encode() for i in range(5)}
    assert len(udp_echo.peers) == 5  # the target saw five distinct relay-side sockets


def test_udp_same_seed_same_losses(udp_echo, no_leaks):
    profile = make_profile(loss={"model": "bernoulli", "p": 0.2})

    def lost_sequence(seed: int) -> list[int]:
        receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        receiver.bind(("127.0.0.1", 0))
        receiver.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        receiver.settimeout(0.3)
        with LinkRelay(profile, udp=[(LOCAL, receiver.getsockname())], seed=seed) as relay:
            sender = udp_client()
            send_paced(sender, relay.udp_addresses[0], [struct.pack("<I", seq) for seq in range(400)], relay)
            sender.close()
            got = set()
            try:
                while True:
                    got.add(struct.unpack("<I", receiver.recv(100))[0])
            except TimeoutError:
                pass
            counters = relay.counters()
        receiver.close()
        assert counters["kernel_drops"] == 0
        assert counters["up"]["lost"]["packets"] + len(got) == 400
        return sorted(set(range(400)) - got)

    first, again, other = lost_sequence(7), lost_sequence(7), lost_sequence(8)
    assert first == again
    assert first != other
    # 400 draws at p = 0.2: 80 expected, sd 8; 99.9 % of runs fall in [55, 106]
    assert 55 <= len(first) <= 106


def test_udp_range_and_outage_gate_the_link(udp_echo, no_leaks):
    profile = make_profile(delay={"base_ms": 0.5})
    profile = type(profile)(**{**profile.__dict__, "range_m": 30.0})
    with LinkRelay(profile, udp=[(LOCAL, udp_echo.address)]) as relay:
        sock = udp_client(timeout=0.3)
        address = relay.udp_addresses[0]
        relay.link.set_distance(10.0)
        sock.sendto(b"in range", address)
        assert sock.recvfrom(100)[0] == b"in range"
        relay.link.set_distance(45.0)
        sock.sendto(b"out of range", address)
        with pytest.raises(socket.timeout):
            sock.recvfrom(100)
        relay.link.set_distance(29.0)
        relay.link.set_outage(True)
        sock.sendto(b"outage", address)
        with pytest.raises(socket.timeout):
            sock.recvfrom(100)
        relay.link.set_outage(False)
        sock.sendto(b"back", address)
        assert sock.recvfrom(100)[0] == b"back"
        sock.close()
        counters = relay.counters()
    assert counters["up"]["outage"]["packets"] == 2
    assert counters["up"]["delivered"]["packets"] == 2


def test_udp_oversize_datagram_fragmented_or_dropped(udp_echo, no_leaks):
    for policy, expect in (("fragment", True), ("drop", False)):
        profile = make_profile(mtu=1500, mtu_oversize=policy)
        with LinkRelay(profile, udp=[(LOCAL, udp_echo.address)]) as relay:
            sock = udp_client(timeout=0.3)
            sock.sendto(b"y" * 4000, relay.udp_addresses[0])
            if expect:
                assert len(sock.recvfrom(65536)[0]) == 4000
            else:
                with pytest.raises(socket.timeout):
                    sock.recvfrom(65536)
            sock.close()
            counters = relay.counters()
        assert counters["up"]["mtu_drop"]["packets"] == (0 if expect else 1)


def test_udp_profile_swap_while_running(udp_echo, no_leaks):
    slow = make_profile(delay={"base_ms": 20.0})
    fast = make_profile(delay={"base_ms": 1.0})
    with LinkRelay(slow, udp=[(LOCAL, udp_echo.address)]) as relay:
        sock = udp_client()
        (_, rtt_slow), = echo_round_trips(sock, relay.udp_addresses[0], 1)
        relay.link.set_profile(fast)
        (_, rtt_fast), = echo_round_trips(sock, relay.udp_addresses[0], 1)
        sock.close()
    assert rtt_slow >= 0.040
    assert rtt_fast < 0.020


def test_udp_log_and_pcap_record_every_packet(tmp_path, udp_echo, no_leaks):
    from scapy.utils import rdpcap

    profile = make_profile(loss={"model": "bernoulli", "p": 0.3}, delay={"base_ms": 0.5})
    log_path, pcap_path = tmp_path / "link.parquet", tmp_path / "link.pcap"
    with LinkRelay(profile, udp=[(LOCAL, udp_echo.address)], log_path=log_path, pcap_path=pcap_path, seed=3) as relay:
        sock = udp_client(timeout=0.2)
        send_paced(sock, relay.udp_addresses[0], [struct.pack("<I", seq) for seq in range(100)], relay)
        wait_until(lambda: up_handled(relay) == 100, DEADLINE_S, "the relay to handle all 100 datagrams",
                   detail=lambda: f"it handled {up_handled(relay)}")
        sock.close()
        counters = relay.counters()
    df = read_packet_log(log_path)
    up = df[df.direction == "up"]
    assert len(up) == 100
    assert (up.fate == "lost").sum() == counters["up"]["lost"]["packets"]
    delivered = df[df.fate == "delivered"]
    assert delivered.egress_ns.notna().all()
    assert ((delivered.egress_ns - delivered.ingress_ns) >= 500_000).all()
    assert df[df.fate == "lost"].egress_ns.isna().all()
    packets = rdpcap(str(pcap_path))
    assert len(packets) == len(delivered)


def test_udp_control_port_steers_the_link(udp_echo, no_leaks):
    profile = make_profile(delay={"base_ms": 0.5})
    with LinkRelay(profile, udp=[(LOCAL, udp_echo.address)], control=LOCAL) as relay:
        ctl = udp_client()

        def command(obj) -> dict:
            ctl.sendto(json.dumps(obj).encode() if not isinstance(obj, bytes) else obj, relay.control_bound)
            return json.loads(ctl.recvfrom(65536)[0])

        assert command({"outage": True})["up"] is False
        assert command({"outage": False, "distance_m": 5})["up"] is True
        reply = command({"counters": True})
        assert "up" in reply["counters"]
        bad = command({"distnce_m": 5})
        assert bad["ok"] is False and "distnce_m" in bad["error"]
        assert command(b"{not json")["ok"] is False
        assert command({"profile": "no-such-profile"})["ok"] is False
        ctl.close()


# ----------------------------------------------------------------------------- TCP


def tcp_exchange(address, payload: bytes, timeout: float = 20.0) -> bytes:
    """Send ``payload``, half-close, read the echo until EOF."""
    sock = socket.create_connection(address, timeout=timeout)
    received = bytearray()

    def reader() -> None:
        while True:
            chunk = sock.recv(1 << 16)
            if not chunk:
                return
            received.extend(chunk)

    t = threading.Thread(target=reader)
    t.start()
    sock.sendall(payload)
    sock.shutdown(socket.SHUT_WR)
    t.join(timeout)
    sock.close()
    return bytes(received)


def test_tcp_stream_is_intact_and_shaped(tcp_echo, no_leaks):
    profile = make_profile(delay={"base_ms": 2.0}, rate={"mbps": 40.0, "queue_bytes": 262144})
    payload = os.urandom(1_000_000)
    with LinkRelay(profile, tcp=[(LOCAL, tcp_echo.address)]) as relay:
        t0 = time.perf_counter()
        echoed = tcp_exchange(relay.tcp_addresses[0], payload)
        elapsed = time.perf_counter() - t0
        counters = relay.counters()
    assert hashlib.sha256(echoed).digest() == hashlib.sha256(payload).digest()
    # 1 MB of payload + 40 B per 1460-B segment at 40 Mbps: 0.2055 s each way, pipelined
    # through the echo; the serializer never runs faster than its rate
    assert elapsed >= 0.2055
    assert counters["up"]["delivered"]["bytes"] == len(payload)
    assert counters["up"]["delivered"]["packets"] >= len(payload) // 1460


def test_tcp_bytes_enter_the_link_when_the_kernel_had_them_not_when_the_relay_read_them(tcp_echo, no_leaks, tmp_path):
    """A relay thread that waits for a core must not delay the link: the model admits a read at the
    kernel's arrival stamp of its newest segment (SO_TIMESTAMPNS), which the packet log records."""
    log_path = tmp_path / "link.parquet"
    with LinkRelay(make_profile(delay={"base_ms": 1.0}), tcp=[(LOCAL, tcp_echo.address)], log_path=log_path) as relay:
        sock = socket.create_connection(relay.tcp_addresses[0], timeout=2)
        sock.sendall(b"warm")
        assert sock.recv(100) == b"warm"
        holding = threading.Event()

        def hold() -> None:
            holding.set()
            time.sleep(0.08)  # deliberate: the stimulus, the relay's thread held for 80 ms

        busy = threading.Thread(target=relay.reactor.run_sync, args=(hold,))
        busy.start()
        assert holding.wait(DEADLINE_S), "the relay's thread never ran the hold"
        t_send = time.time_ns()
        sock.sendall(b"late")
        assert sock.recv(100) == b"late"
        busy.join()
        sock.close()
    df = read_packet_log(log_path)
    row = df[(df["direction"] == "up") & (df["ingress_ns"] >= t_send - 1_000_000)].iloc[0]
    assert row["ingress_ns"] - t_send < 20_000_000  # arrived at once (the relay read it ~70 ms later)
    assert row["egress_ns"] - t_send >= 60_000_000  # it could only leave once the relay ran again


def test_tcp_concurrent_connections_stay_apart(tcp_echo, no_leaks):
    profile = make_profile(delay={"base_ms": 1.0}, rate={"mbps": 200.0, "queue_bytes": 262144})
    payloads = [os.urandom(300_000) for _ in range(4)]
    results: list[bytes | None] = [None] * 4
    with LinkRelay(profile, tcp=[(LOCAL, tcp_echo.address)]) as relay:

        def run(i: int) -> None:
            results[i] = tcp_exchange(relay.tcp_addresses[0], payloads[i])

        threads = [threading.Thread(target=run, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert results == payloads
    assert tcp_echo.connections == 4


def test_tcp_loss_becomes_delay_not_missing_bytes(tcp_echo, no_leaks):
    profile = make_profile(delay={"base_ms": 1.0}, loss={"model": "bernoulli", "p": 0.05})
    payload = os.urandom(500_000)
    with LinkRelay(profile, tcp=[(LOCAL, tcp_echo.address)]) as relay:
        echoed = tcp_exchange(relay.tcp_addresses[0], payload)
        counters = relay.counters()
    assert echoed == payload
    # 343 segments each way at p = 0.05: ~17 expected, P(none) = 0.95^343 ~ 2e-8
    assert counters["up"]["lost"]["packets"] > 0
    assert counters["up"]["delivered"]["bytes"] == len(payload)


def test_tcp_refused_target_closes_the_client(no_leaks):
    closed = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    closed.bind(("127.0.0.1", 0))
    target = closed.getsockname()
    closed.close()  # nothing listens there now
    with LinkRelay(make_profile(), tcp=[(LOCAL, target)]) as relay:
        sock = socket.create_connection(relay.tcp_addresses[0], timeout=2)
        try:
            assert sock.recv(10) == b""
        except ConnectionResetError:
            pass
        sock.close()


def test_a_refused_target_leaves_a_pcap_relay_running(tmp_path, tcp_echo, no_leaks):
    """With a pcap, a connection whose target refuses it (the cloud of a run crashed) is closed, and
    the relay's other connections go on; the pcap has the good one's handshake only. On the old code
    closing the refused one in the pcap raised in the reactor and stopped every relay of the link."""
    from scapy.layers.inet import TCP
    from scapy.utils import rdpcap

    closed = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    closed.bind(("127.0.0.1", 0))
    target = closed.getsockname()
    closed.close()  # nothing listens there now
    pcap_path = tmp_path / "link.pcap"
    with LinkRelay(make_profile(), tcp=[(LOCAL, target), (LOCAL, tcp_echo.address)], pcap_path=pcap_path) as relay:
        refused, good = relay.tcp_addresses
        sock = socket.create_connection(refused, timeout=2)
        try:
            assert sock.recv(10) == b""
        except ConnectionResetError:
            pass
        sock.close()
        assert tcp_exchange(good, b"still here" * 100) == b"still here" * 100
    syns = [p for p in rdpcap(str(pcap_path)) if str(p[TCP].flags) == "S"]
    assert [p[TCP].dport for p in syns] == [tcp_echo.address[1]]


def test_tcp_stalls_while_the_link_is_down(tcp_echo, no_leaks):
    with LinkRelay(make_profile(delay={"base_ms": 0.5}), tcp=[(LOCAL, tcp_echo.address)]) as relay:
        sock = socket.create_connection(relay.tcp_addresses[0], timeout=0.3)
        sock.sendall(b"before")
        assert sock.recv(100) == b"before"
        relay.link.set_outage(True)
        sock.sendall(b"during")
        with pytest.raises(socket.timeout):
            sock.recv(100)
        relay.link.set_outage(False)
        sock.settimeout(2)
        assert sock.recv(100) == b"during"  # stalled, not lost
        sock.close()


def test_tcp_outage_holds_what_the_relay_had_already_scheduled(tcp_echo, no_leaks, tmp_path):
    """The relay reads 256 KiB ahead; an outage in mid-stream must stop those bytes too, not only the
    reading, and they pay for the time the link was down (they cross it again when it is back)."""
    profile = make_profile(delay={"base_ms": 0.5}, rate={"mbps": 8.0, "queue_bytes": 16384}, mtu=1500)
    payload = os.urandom(400_000)  # 0.41 s each way at 8 Mbps with the headers, pipelined through the echo
    arrivals: list[tuple[int, int]] = []
    log_path = tmp_path / "link.parquet"
    with LinkRelay(profile, tcp=[(LOCAL, tcp_echo.address)], log_path=log_path) as relay:
        sock = socket.create_connection(relay.tcp_addresses[0], timeout=10)

        def reader() -> None:
            while True:
                chunk = sock.recv(1 << 16)
                if not chunk:
                    return
                arrivals.append((time.time_ns(), len(chunk)))

        t = threading.Thread(target=reader)
        t.start()
        t0 = time.time_ns()
        sock.sendall(payload)
        sock.shutdown(socket.SHUT_WR)
        # mid-stream: a quarter of the echo is back (the relay has read far ahead by then), most is not
        wait_until(lambda: sum(n for _, n in list(arrivals)) >= len(payload) // 4, DEADLINE_S,
                   "a quarter of the echo to come back")
        relay.link.set_outage(True)
        t_on = time.time_ns()
        time.sleep(0.4)  # deliberate: the stimulus, a 400-ms outage in mid-stream
        t_off = time.time_ns()
        relay.link.set_outage(False)
        t.join(20)
        sock.close()
    assert sum(n for _, n in arrivals) == len(payload)
    # grace after the outage begins: a flush that had just found the link up may still write, and the
    # reader thread may stamp a byte late (the old relay went on delivering for ~250 ms of the 400)
    grace = 20_000_000
    during = [(ts, n) for ts, n in arrivals if t_on + grace < ts < t_off]
    assert not during, f"{sum(n for _, n in during)} B arrived while the link was down"
    assert any(ts < t_on for ts, _ in arrivals) and any(ts > t_off for ts, _ in arrivals)
    # what was left when the link went down crossed it afterwards: the outage adds its whole length
    assert arrivals[-1][0] - t0 >= 0.41e9 + (t_off - t_on) - 5_000_000
    log = read_packet_log(log_path)
    up = log[(log["direction"] == "up") & (log["fate"] == "delivered")]
    assert not ((up["egress_ns"] > t_on + grace) & (up["egress_ns"] < t_off)).any()
    # held segments keep their first arrival: the log shows what the outage cost them
    assert (up["egress_ns"] - up["ingress_ns"]).max() >= (t_off - t_on)


# ----------------------------------------------------------------------------- lifecycle


def test_stop_releases_ports_and_is_idempotent(udp_echo, tcp_echo, no_leaks):
    relay = LinkRelay(make_profile(), udp=[(LOCAL, udp_echo.address)], tcp=[(LOCAL, tcp_echo.address)]).start()
    udp_port, tcp_port = relay.udp_addresses[0][1], relay.tcp_addresses[0][1]
    relay.stop()
    relay.stop()
    for kind, port in ((socket.SOCK_DGRAM, udp_port), (socket.SOCK_STREAM, tcp_port)):
        s = socket.socket(socket.AF_INET, kind)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))  # would raise if the relay still held it
        s.close()


def test_a_port_in_use_is_a_clear_error(udp_echo, no_leaks):
    from testbed.errors import UserError

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    with pytest.raises(UserError, match=r"cannot listen on udp 127\.0\.0\.1:\d+"):
        LinkRelay(make_profile(), udp=[(busy.getsockname(), udp_echo.address)]).start()
    busy.close()


def test_in_flight_packets_are_delivered_on_stop(no_leaks):
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(1)
    relay = LinkRelay(make_profile(delay={"base_ms": 100.0}), udp=[(LOCAL, receiver.getsockname())]).start()
    sender = udp_client()
    sender.sendto(b"late", relay.udp_addresses[0])
    # in flight: the relay took it in (made the sender its client and scheduled it 100 ms on)
    wait_until(lambda: relay.reactor.run_sync(lambda: len(relay.udp_relays[0].clients)) == 1, DEADLINE_S,
               "the relay to take the datagram in")
    relay.stop()  # drains for up to 0.5 s: the 100-ms datagram still arrives
    assert receiver.recv(10) == b"late"
    sender.close()
    receiver.close()


def test_plan_describes_the_relay_before_anything_is_bound(no_leaks):
    profile = make_profile(delay={"base_ms": 1.0})
    relay = LinkRelay(profile, udp=[(("127.0.0.1", 7447), ("127.0.0.1", 7448))], seed=3, log_path="x.parquet")
    plan = relay.plan()
    assert plan.udp == (("127.0.0.1:7447", "127.0.0.1:7448"),) and plan.tcp == ()
    assert plan.seed == 3 and plan.log_path == "x.parquet" and plan.transparent == {"down": False, "up": False}
    assert relay.link is None  # nothing started: no socket, no thread
    relay.stop()


# ----------------------------------------------------------------------------- the emulator's own timing


def udp_sink() -> socket.socket:
    """A receiver that never answers, with room for every datagram a test sends it."""
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    sink.bind(("127.0.0.1", 0))
    return sink


def errors_ns(log, direction: str = "up", transport: str = "udp"):
    """actual - scheduled egress of the delivered rows of one direction and transport, from the log."""
    rows = log[(log.fate == "delivered") & (log.direction == direction)
               & log.flow.astype(str).str.startswith(transport + " ")]
    return rows, (rows.egress_ns - rows.scheduled_ns).to_numpy(dtype="int64")


def test_scheduled_and_actual_egress_are_logged_and_summed_up_in_the_table(tmp_path, tcp_echo, no_leaks):
    """An idle link: every delivered row carries the model's egress (ingress + 5 ms, exactly) beside the
    relay's; the timing row holds the error the log shows, and never an early UDP send."""
    import numpy as np

    from testbed.net.tcp_relay import COALESCE_NS
    from testbed.net.timing import LATE_AFTER_NS

    sink = udp_sink()
    log_path = tmp_path / "link.parquet"
    with LinkRelay(make_profile(delay={"base_ms": 5.0}), udp=[(LOCAL, sink.getsockname())],
                   tcp=[(LOCAL, tcp_echo.address)], log_path=log_path) as relay:
        sender = udp_client()
        send_paced(sender, relay.udp_addresses[0], [struct.pack("<I", i) + b"x" * 96 for i in range(200)], relay)
        sender.close()
        payload = os.urandom(300_000)
        assert tcp_exchange(relay.tcp_addresses[0], payload) == payload
    sink.close()
    rows = {(r["direction"], r["transport"]): r for r in relay.timing_rows("cav-1.wifi")}
    log = read_packet_log(log_path)

    delivered, err = errors_ns(log)
    assert len(delivered) == 200
    assert ((delivered.scheduled_ns - delivered.ingress_ns) == 5_000_000).all()  # the model, exactly
    assert err.min() >= 0  # a timer never fires before its deadline
    udp = rows[("up", "udp")]
    assert (udp["link"], udp["packets"], udp["delivered"]) == ("cav-1.wifi", 200, 200)
    assert (udp["emulated_drops"], udp["kernel_drops"], udp["send_errors"]) == (0, 0, 0)
    # the table's error is the log's: every row within err_max, the percentiles and the late count its own
    assert udp["err_max_ms"] == err.max() / 1e6 and (err / 1e6 <= udp["err_max_ms"]).all()
    assert udp["err_p50_ms"] == float(np.percentile(err, 50)) / 1e6
    assert udp["err_p99_ms"] == float(np.percentile(err, 99)) / 1e6
    assert udp["late"] == int((err > LATE_AFTER_NS).sum()) and udp["late_after_ms"] == LATE_AFTER_NS / 1e6

    # TCP, both directions: each segment's scheduled egress is its chunk's admission + 5 ms; it is written
    # when due, or up to COALESCE_NS early together with the segments due just after it
    for direction in ("up", "down"):
        segments, seg_err = errors_ns(log, direction, "tcp")
        assert segments["bytes"].sum() == len(payload)
        assert ((segments.scheduled_ns - segments.ingress_ns) == 5_000_000).all()
        assert seg_err.min() >= -COALESCE_NS
        row = rows[(direction, "tcp")]
        assert (row["packets"], row["delivered"], row["emulated_drops"]) == (len(segments), len(segments), 0)
        assert row["err_max_ms"] == seg_err.max() / 1e6 and row["late"] == int((seg_err > LATE_AFTER_NS).sum())


def test_a_starved_relay_reports_late_packets_and_kernel_drops_not_loss(tmp_path, no_leaks):
    """The relay's thread is held while a burst arrives at a listen socket with a small buffer: the
    kernel drops what does not fit, what fits goes out late. Both are reported under their own names,
    and the lossless link's emulated drops stay 0 (on the old code neither was in any table)."""
    sink = udp_sink()
    log_path = tmp_path / "link.parquet"
    held, release = threading.Event(), threading.Event()
    burst, tail = 200, 0
    with LinkRelay(make_profile(delay={"base_ms": 5.0}), udp=[(LOCAL, sink.getsockname())],
                   log_path=log_path) as relay:
        relay.udp_relays[0].sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a few datagrams
        address = relay.udp_addresses[0]
        relay.reactor.call_soon_threadsafe(lambda: (held.set(), release.wait(DEADLINE_S)))
        assert held.wait(DEADLINE_S)
        sender = udp_client()
        for i in range(burst):
            sender.sendto(struct.pack("<I", i) + b"x" * 196, address)
        time.sleep(0.05)  # the starvation itself: held well past the 5 ms delay and the 0.3 ms lateness bound
        release.set()

        # the kernel tells its drop count with the next datagram it queues: send until the relay has seen it
        def drops_seen() -> int:
            nonlocal tail
            sender.sendto(struct.pack("<I", burst + tail) + b"x" * 196, address)
            tail += 1
            return relay.counters()["kernel_drops_by_direction"]["up"]

        wait_until(drops_seen, DEADLINE_S, "the relay to see the kernel's drops", poll_s=0.02)
        sender.close()
        wait_until(lambda: up_handled(relay) + relay.counters()["kernel_drops"] >= burst + tail, DEADLINE_S,
                   "every datagram sent to be handled or dropped by the kernel")
        counters = relay.counters()
    sink.close()
    (row,) = relay.timing_rows()
    assert row["direction"] == "up" and row["transport"] == "udp"
    assert row["kernel_drops"] == counters["kernel_drops_by_direction"]["up"] > 0
    assert counters["kernel_drops_by_direction"]["down"] == 0
    # on loopback every datagram sent either entered the link or was dropped by the kernel
    assert row["packets"] + row["kernel_drops"] == burst + tail
    # what the kernel had queued waited for the held thread: sent late, measured from its kernel arrival
    assert row["late"] >= 1 and row["err_max_ms"] > row["late_after_ms"]
    # none of it is passed off as the link's loss
    assert row["emulated_drops"] == 0 and row["send_errors"] == 0
    assert counters["up"]["lost"]["packets"] == 0 and row["delivered"] == row["packets"]
    log = read_packet_log(log_path)
    assert set(log.fate.astype(str)) == {"delivered"} and len(log) == row["packets"]


def test_udp_batches_and_reordered_datagrams_leave_at_their_times(tmp_path, no_leaks):
    """Bursts due together leave from one FIFO timer and reordered datagrams from timers of their own:
    every datagram arrives, none leaves before the model's egress time, and the log's scheduled
    times are those the same seeded model decides for the logged arrivals, reordered ones included."""
    import numpy as np

    from testbed.net.link import Link

    sink = udp_sink()
    log_path = tmp_path / "link.parquet"
    profile = make_profile(delay={"base_ms": 5.0, "jitter_ms": 2.0}, reorder={"p": 0.3})
    with LinkRelay(profile, udp=[(LOCAL, sink.getsockname())], seed=3, log_path=log_path) as relay:
        sender = udp_client()
        send_paced(sender, relay.udp_addresses[0], [struct.pack("<I", i) + b"x" * 96 for i in range(300)], relay,
                   window=100)
        sender.close()
    sink.close()
    delivered, err = errors_ns(read_packet_log(log_path))
    assert len(delivered) == 300
    assert err.min() >= 0  # never early, from the FIFO or from a reordered datagram's own timer
    ordered = delivered.sort_values("ingress_ns", kind="stable")
    scheduled = ordered.scheduled_ns.to_numpy(dtype="int64")
    assert (np.diff(scheduled) < 0).any()  # some jumped the delay line
    model = Link(profile, seed=3).up
    expected = [model.admit_datagram(int(t), int(n))[0][1] for t, n in zip(ordered.ingress_ns, ordered["bytes"])]
    assert scheduled.tolist() == expected


def test_tcp_small_records_take_one_segment_each_and_leave_at_their_time(tmp_path, tcp_echo, no_leaks):
    """Records written one by one, each read as a chunk of one segment (the model's one-segment fast
    path): the echo is intact and in order, each delivered row is one record, scheduled exactly
    5 ms after its admission, and written no earlier than the relay's coalescing allows."""
    from testbed.net.tcp_relay import COALESCE_NS

    log_path = tmp_path / "link.parquet"
    records = [struct.pack("<I", i) + os.urandom(196) for i in range(60)]
    with LinkRelay(make_profile(delay={"base_ms": 5.0}), tcp=[(LOCAL, tcp_echo.address)],
                   log_path=log_path) as relay:
        sock = socket.create_connection(relay.tcp_addresses[0], timeout=DEADLINE_S)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        echoed = bytearray()
        for i, record in enumerate(records):
            sock.sendall(record)
            while len(echoed) < 200 * (i + 1):  # one record through and back before the next
                echoed.extend(sock.recv(1 << 16))
        sock.close()
    assert bytes(echoed) == b"".join(records)
    for direction in ("up", "down"):
        segments, err = errors_ns(read_packet_log(log_path), direction, "tcp")
        assert (segments["bytes"] == 200).all() and len(segments) == len(records)
        assert ((segments.scheduled_ns - segments.ingress_ns) == 5_000_000).all()
        assert err.min() >= -COALESCE_NS


def _armed_spins(relay: LinkRelay) -> list[bool]:
    """Record the ``spin`` flag of every timer the relay arms (``Reactor.call_at``)."""
    armed: list[bool] = []
    call_at = relay.reactor.call_at

    def recording(deadline_ns, fn, arg=None, spin=True):
        armed.append(spin)
        call_at(deadline_ns, fn, arg, spin=spin)

    relay.reactor.call_at = recording
    return armed


def test_a_bulk_tcp_transfer_arms_its_flushes_without_spin_a_small_record_with(tcp_echo, no_leaks):
    # a bulk stream is written COALESCE_NS at a time: spinning for each write took the core the
    # download's endpoints needed (docs/nodes.md); a one-segment record keeps its precise release
    profile = make_profile(delay={"base_ms": 1.0}, rate={"mbps": 200.0, "queue_bytes": 262144})
    payload = os.urandom(1_000_000)
    with LinkRelay(profile, tcp=[(LOCAL, tcp_echo.address)]) as relay:
        armed = _armed_spins(relay)
        assert tcp_exchange(relay.tcp_addresses[0], payload) == payload
    assert armed.count(False) > 0.9 * len(armed), (armed.count(False), len(armed))
    with LinkRelay(make_profile(delay={"base_ms": 1.0}), tcp=[(LOCAL, tcp_echo.address)]) as relay:
        armed = _armed_spins(relay)
        assert tcp_exchange(relay.tcp_addresses[0], b"x" * 200) == b"x" * 200
    assert armed and all(armed)


def test_one_segment_records_queued_at_a_fixed_delay_keep_their_spin(tcp_echo, no_leaks):
    # the link bench's TCP segment rows: records of one segment each, many in flight at once
    with LinkRelay(make_profile(delay={"base_ms": 5.0}), tcp=[(LOCAL, tcp_echo.address)]) as relay:
        armed = _armed_spins(relay)
        sock = socket.create_connection(relay.tcp_addresses[0], timeout=DEADLINE_S)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for _ in range(40):
            sock.sendall(b"r" * 200)
            time.sleep(0.0005)
        received = b""
        while len(received) < 40 * 200:
            received += sock.recv(65536)
        sock.close()
    assert received == b"r" * 8000
    assert armed and all(armed), (armed.count(False), len(armed))
