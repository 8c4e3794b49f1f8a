"""The sessions of bus.py stay on their relays: every CP byte a CAV gets crossed its link."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from testbed.net import LinkRelay, load_profile
from testbed.nodes import bus, pki
from tests.waiting import wait_matched, wait_until

#: bound on every wait below: each returns as soon as what it waits for happens
DEADLINE_S = 10.0


@pytest.fixture
def rsu_peer():
    cp_port, tcp_port = bus.free_udp_port(), bus.free_port()
    session = bus.peer([bus.endpoint("udp", cp_port), bus.endpoint("tcp", tcp_port)])
    yield session, cp_port, tcp_port
    session.close()


def _relay(target_port: int, seed: int = 1) -> LinkRelay:
    return LinkRelay(load_profile("example"), udp=[(("127.0.0.1", 0), ("127.0.0.1", target_port))], seed=seed).start()


def test_cp_crosses_the_link_and_stops_in_an_outage(rsu_peer):
    rsu, cp_port, _ = rsu_peer
    relay = _relay(cp_port)
    try:
        cav = bus.client_via(bus.endpoint("udp", relay.udp_addresses[0][1]))
        got: list[bytes] = []
        lock = threading.Lock()

        def on(sample):
            with lock:
                got.append(sample.payload.to_bytes())

        def received() -> list[bytes]:
            with lock:
                return list(got)

        def dropped(since: dict) -> int:
            """Packets the link's down direction did not deliver since ``since`` (every fate but delivered)."""
            now = relay.counters()["down"]
            return sum(now[f]["packets"] - since[f]["packets"] for f in now if f != "delivered")

        sub = cav.declare_subscriber("ldt/rsu/t/cp", on)
        pub = rsu.declare_publisher("ldt/rsu/t/cp", congestion_control=zenoh.CongestionControl.DROP,
                                    reliability=zenoh.Reliability.BEST_EFFORT, express=True)
        wait_matched(pub, DEADLINE_S, "the RSU to see the CAV's CP subscription across the link")
        start = relay.counters()["down"]
        n = 200
        for i in range(n):
            pub.put(i.to_bytes(4, "little") + bytes(996))
            time.sleep(0.002)  # deliberate: a CP-like stream (1000 B every 2 ms), not one burst into the sockets
        wait_until(lambda: len(received()) + dropped(start) >= n, DEADLINE_S,
                   f"each of the {n} CP messages to reach the CAV or be dropped by the link",
                   detail=lambda: f"{len(received())} received, {dropped(start)} dropped")
        got_now = received()  # before the counters: a message the CAV has, the link has counted
        after = relay.counters()["down"]
        delivered = after["delivered"]["packets"] - start["delivered"]["packets"]
        lost = after["lost"]["packets"]
        received_n = len(got_now)
        # every message the CAV got was a datagram the link delivered; none came another way
        assert 0 < received_n <= delivered
        assert received_n >= n - lost - 5  # the 2 % loss of the example profile, and nothing else
        assert after["delivered"]["bytes"] - start["delivered"]["bytes"] >= received_n * 1000
        # the client has exactly one neighbour, the RSU, and only through the relay
        assert len(cav.info.peers_zid()) + len(cav.info.routers_zid()) == 1

        relay.link.set_outage(True)
        into_outage = relay.counters()["down"]
        during = b"x" * 1000  # a payload of its own: stragglers from above cannot be mistaken for it
        for _ in range(50):
            pub.put(during)
            time.sleep(0.002)  # deliberate: the same stream, now into the outage
        # the outage ends only once the link has had all 50 (an express put is one datagram): a put that
        # left the RSU's zenoh late, on a busy host, would otherwise cross after the outage and count as
        # a bypass (it did once in CI: "1 CP messages reached the CAV while its link was in outage")
        wait_until(lambda: dropped(into_outage) >= 50, DEADLINE_S, "the 50 CP messages put in the outage to reach "
                   "the link", detail=lambda: f"{dropped(into_outage)} dropped by it so far")
        relay.link.set_outage(False)
        # absence shown by an event, not a fixed wait: a message sent after the outage crosses the link
        # (5 ms); had the 50 above a way around the link, they would be at the CAV before it
        after_outage = b"after the outage"
        wait_until(lambda: pub.put(after_outage) or after_outage in received(), DEADLINE_S,
                   "a CP message sent after the outage to reach the CAV", poll_s=0.02)
        leaked = sum(m == during for m in received())
        assert leaked == 0, f"{leaked} CP messages reached the CAV while its link was in outage: a bypass"
        sub.undeclare()
        pub.undeclare()
        cav.close()
    finally:
        relay.stop()


def test_two_radios_of_one_cav_do_not_meet_around_their_relays(rsu_peer):
    rsu, cp_port, _ = rsu_peer
    relays = [_relay(cp_port, seed=s) for s in (1, 2)]
    sessions = []
    try:
        sizes: list[list[int]] = [[], []]  # payload sizes each radio received

        def make(k):
            def on(sample):
                sizes[k].append(len(sample.payload.to_bytes()))
            return on

        for k, r in enumerate(relays):
            s = bus.client_via(bus.endpoint("udp", r.udp_addresses[0][1]))
            sessions.append((s, s.declare_subscriber("ldt/rsu/t/cp", make(k))))
        pub = rsu.declare_publisher("ldt/rsu/t/cp", congestion_control=zenoh.CongestionControl.DROP,
                                    reliability=zenoh.Reliability.BEST_EFFORT, express=True)
        # both subscriptions routed: each radio hears a probe through its own link (so radio 0 hearing
        # nothing below means its link is down, not that it never subscribed)
        probe = b"probe"
        wait_until(lambda: pub.put(probe) or all(len(probe) in got for got in sizes), DEADLINE_S,
                   "both radios to hear the RSU through their own links", poll_s=0.02)
        relays[0].link.set_outage(True)
        for _ in range(60):
            pub.put(bytes(500))
            time.sleep(0.002)  # deliberate: a CP-like stream, not one burst into the sockets
        wait_until(lambda: sizes[1].count(500) >= 50, DEADLINE_S, "radio 1 to get 50 of the 60 messages",
                   detail=lambda: f"it got {sizes[1].count(500)}")
        assert sizes[0].count(500) == 0, "radio 0 got data while its link was down: the two sessions found each other"
        pub.undeclare()
    finally:
        for s, sub in sessions:
            sub.undeclare()
            s.close()
        for r in relays:
            r.stop()


def test_client_via_a_dead_endpoint_fails_fast():
    port = bus.free_port()
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        bus.client_via(bus.endpoint("tcp", port), timeout_ms=300)
    assert time.monotonic() - t0 < 5.0


def test_key_expressions_are_distinct():
    keys = [bus.K.truth("r"), bus.K.cavs("r"), bus.K.cp("r"), bus.K.cp_direct("r"), bus.K.probe("r"),
            bus.K.probe_data("r", "c"), bus.K.agents("r"), bus.K.alive("r"), bus.K.plan("r")]
    assert len(set(keys)) == len(keys)
    # a CP subscriber must not match the direct mirror (else the mirror's copies would be counted as CP)
    assert not zenoh.KeyExpr(bus.K.cp("r")).intersects(zenoh.KeyExpr(bus.K.cp_direct("r")))


@pytest.fixture
def identities(tmp_path, monkeypatch):
    """``bus.Identity`` by name, from credentials issued by a CA of this test's own (no access control)."""
    monkeypatch.setenv(pki.SECRETS_BASE_ENV, str(tmp_path / "secrets"))
    names = ["rsu.rsu-1", "cav.cav-1"]
    with pki.RunSecrets.create("test-bus") as sec:
        pki.issue(names, sec, tmp_path / "certs", valid_s=600)
        yield {n: bus.Identity(pki.credentials(sec, tmp_path / "certs", n)) for n in names}
    bus.use_identity(None)


def _as(identity: bus.Identity | None, opener):
    bus.use_identity(identity)
    try:
        return opener()
    finally:
        bus.use_identity(None)


@pytest.mark.parametrize("proto", ["tcp", "tls"])
def test_large_replies_cross_the_link_not_shared_memory(proto, identities):
    """zenoh would move >= 3 KiB between local processes through shared memory; bus turns it off.
    Over ``tls/`` (the closed bus) the TCP relay forwards the TLS records unchanged, so the same
    shaping holds: the link's serialisation time and at least the payload's bytes."""
    import os

    tls = proto == "tls"
    port = bus.free_port()
    rsu = _as(identities["rsu.rsu-1"] if tls else None, lambda: bus.peer([bus.endpoint(proto, port)]))
    q = rsu.declare_queryable("ag/**", lambda query: query.reply(query.key_expr, os.urandom(32768)))
    profile = load_profile(str(__import__("pathlib").Path(__file__).parent / "profiles" / "mmwave-slow.yaml"))
    relay = LinkRelay(profile, tcp=[(("127.0.0.1", 0), ("127.0.0.1", port))]).start()
    try:
        cav = _as(identities["cav.cav-1"] if tls else None,
                  lambda: bus.client_via(bus.endpoint(proto, relay.tcp_addresses[0][1])))
        for k in range(4):
            before = relay.counters()["down"]["delivered"]["bytes"]
            t0 = time.perf_counter()
            (reply,) = list(cav.get(f"ag/c{k}", timeout=5.0))
            dt = time.perf_counter() - t0
            assert len(reply.ok.payload.to_bytes()) == 32768
            assert relay.counters()["down"]["delivered"]["bytes"] - before >= 32768
            assert dt >= 32768 * 8 / 8e6 * 0.9  # the 8 Mbps link's serialisation time
        cav.close()
    finally:
        q.undeclare()
        relay.stop()
        rsu.close()


def test_lowlatency_is_per_transport_and_does_not_fragment():
    """What the CP sessions rely on (bus module doc): an RSU peer that offers zenoh's low-latency
    transport still serves a normal client 256 KiB replies (fragmented), gives a low-latency client
    CP-sized messages, and loses without an error what is larger than it carries; if a zenoh
    upgrade makes the last assertion fail, the RSU's size guard (rsu_node._send) can go."""
    udp, tcp = bus.free_udp_port(), bus.free_port()
    rsu = bus.peer([bus.endpoint("udp", udp), bus.endpoint("tcp", tcp)], lowlatency=True)
    sessions = [rsu]
    try:
        big = bytes(256 * 1024)
        q = rsu.declare_queryable("ldt/t/chunk", lambda query: query.reply("ldt/t/chunk", big))
        pub = rsu.declare_publisher("ldt/rsu/t/cp", congestion_control=zenoh.CongestionControl.DROP,
                                    reliability=zenoh.Reliability.BEST_EFFORT, express=True)
        normal = bus.client_via(bus.endpoint("tcp", tcp))
        sessions.append(normal)
        replies = [r.ok.payload.to_bytes() for r in normal.get("ldt/t/chunk", timeout=5) if r.ok]
        assert [len(r) for r in replies] == [len(big)]
        fast = bus.client_via(bus.endpoint("udp", udp), lowlatency=True)
        sessions.append(fast)
        got: list[int] = []
        sub = fast.declare_subscriber("ldt/rsu/t/cp", lambda s: got.append(len(s.payload.to_bytes())))
        wait_matched(pub, DEADLINE_S, "the RSU to see the low-latency client's subscription")
        for k, n in enumerate((3456, bus.LOWLATENCY_MAX_BYTES)):  # each one in, before the next goes
            pub.put(bytes(n))
            wait_until(lambda k=k: len(got) > k, DEADLINE_S, f"the {n}-B message to arrive", detail=lambda: got)
        pub.put(bytes(70_000))
        pub.put(bytes(100))  # behind the 70,000 B on the same transport: it arrives after it, if that arrives
        wait_until(lambda: 100 in got, DEADLINE_S, "the 100-B message sent after the 70,000-B one", detail=lambda: got)
        assert got == [3456, bus.LOWLATENCY_MAX_BYTES, 100]
        for h in (sub, pub, q):
            h.undeclare()
    finally:
        for s in reversed(sessions):
            s.close()


def test_a_cav_session_drops_a_reply_over_its_receive_bound():
    """A reply larger than the client's ``max_message_bytes`` never reaches the caller: zenoh drops
    the fragmented message at reassembly instead of buffering it whole. Before the bound, a CAV's
    session took zenoh's default of 1 GiB, so a store padding a chunk to 200 MB had it received in
    full (629 MB for the issue's over-size chunk) before the transport's own cap could refuse it.
    The default bound is above every legitimate reply (a chunk of up to 16 MiB, a raw CP frame)."""
    import os

    from testbed.nodes.cp_message import MAX_RAW_MESSAGE_BYTES

    assert bus.RX_MAX_MESSAGE_BYTES > MAX_RAW_MESSAGE_BYTES + 64 * 1024  # a signed raw frame fits
    assert bus.RX_MAX_MESSAGE_BYTES > 16384 * 1024 + 64 * 1024  # the scenario's largest chunk_kib fits
    port = bus.free_port()
    sizes = {"small": 300 * 1024, "big": 3 * 1024 * 1024}
    rsu = bus.peer([bus.endpoint("tcp", port)])
    q = rsu.declare_queryable("ag/**", lambda query: query.reply(
        query.key_expr, os.urandom(sizes[str(query.key_expr).rsplit("/", 1)[-1]])))
    try:
        cav = bus.client_via(bus.endpoint("tcp", port), max_message_bytes=1024 * 1024)
        try:
            (reply,) = list(cav.get("ag/small", timeout=5.0))
            assert len(reply.ok.payload.to_bytes()) == sizes["small"]  # under the bound: delivered
            got = [r for r in cav.get("ag/big", timeout=1.0) if r.ok is not None]
            assert got == []  # over it: dropped while reassembling
            (reply,) = list(cav.get("ag/small", timeout=5.0))  # and the session still serves
            assert len(reply.ok.payload.to_bytes()) == sizes["small"]
        finally:
            cav.close()
    finally:
        q.undeclare()
        rsu.close()
