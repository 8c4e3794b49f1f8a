"""The namespace layer of ``ldt run --isolation netns`` (testbed.net.shell.namespaces): namespaces held by
descriptors, a bridge of veth wires, TUN pairs whose packets cross the link model, and nothing left.

Needs root, /dev/net/tun and namespaces; skipped with the reason where missing."""

from __future__ import annotations

import ipaddress
import socket
import time

import pytest

from testbed.net.reactor import Reactor
from testbed.net.shell.forwarder import ShellLink
from testbed.net.shell.namespaces import NamespaceSet, missing_privileges, namespaces_alive
from tests.net.conftest import make_profile
from tests.net.test_shell import REASON

needs_netns = pytest.mark.skipif(REASON is not None or missing_privileges() is not None,
                                 reason=REASON or missing_privileges() or "")


def _udp(ns: NamespaceSet, name: str, bind: tuple[str, int]) -> socket.socket:
    with ns.inside(name):  # a socket belongs to the namespace it was made in
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(bind)
    s.settimeout(0.3)
    return s


def _received(sock: socket.socket, n: int) -> list[tuple[bytes, int]]:
    out = []
    deadline = time.monotonic() + 1.0
    while len(out) < n and time.monotonic() < deadline:
        try:
            out.append((sock.recv(2048), time.monotonic_ns()))
        except TimeoutError:
            break
    return out


@needs_netns
def test_a_tun_pair_carries_every_byte_through_the_link_and_nothing_around_it(tmp_path) -> None:
    """Two namespaces on a bridge and a TUN link: packets to the link's far end cross the model (its
    delay, its log's bytes equal the devices' counters), an outage lets nothing through, the link
    address has no other route, and after close no namespace, device or descriptor is left."""
    ns = NamespaceSet()
    link = None
    reactor = Reactor()
    try:
        for name in ("cav", "rsu"):
            ns.add(name)
        wires = ns.bridge("hub", {"cav": "10.201.0.1", "rsu": "10.201.0.2"}, 24)
        assert wires == {"cav": "h0", "rsu": "h0"}
        pair = ns.tun_pair("cav.wifi", "cav", "rsu", "wifi", "cav-wifi", ipaddress.IPv4Network("10.202.0.0/30"),
                           offload=False)
        assert (pair.inside_addr, pair.outside_addr) == ("10.202.0.2", "10.202.0.1")
        link = ShellLink(make_profile(delay={"base_ms": 20.0}), pair.inside_fd, pair.outside_fd,
                         log_path=tmp_path / "l.parquet", reactor=reactor)
        link.start()
        reactor.start(name="test-links")
        ns.handed_over([])  # nothing handed over: the set keeps its TUN descriptors
        # the harness wire works without the link (no delay), and does not reach the link's addresses
        harness = _udp(ns, "rsu", ("10.201.0.2", 9000))
        sender = _udp(ns, "cav", ("0.0.0.0", 0))
        sender.sendto(b"h" * 100, ("10.201.0.2", 9000))
        assert len(_received(harness, 1)) == 1
        rx = _udp(ns, "rsu", ("10.202.0.1", 9001))
        t0 = time.monotonic_ns()
        for _ in range(20):
            sender.sendto(b"x" * 500, ("10.202.0.1", 9001))
        got = _received(rx, 20)
        assert len(got) == 20 and all(t - t0 >= 19_000_000 for _, t in got)
        link.link.set_outage(True)
        for _ in range(10):
            sender.sendto(b"y" * 500, ("10.202.0.1", 9001))
        assert _received(rx, 1) == []  # the link is out: nothing takes another path
        link.link.set_outage(False)
        routes = ns.routes("cav")
        assert [r for r in routes if r[0].startswith("10.202.")] == [("10.202.0.1/32", "wifi")]
        assert not any(r[0] == "0.0.0.0/0" for r in routes)
        devices = ns.devices("cav")
        counters = link.counters()
        up = counters["up"]
        assert up["delivered"]["packets"] == 20 and up["outage"]["packets"] == 10
        assert devices["wifi"]["tx_packets"] == 30
        # the bytes the CAV's kernel sent into the link are the bytes the link took in (IP packets)
        entered = sum(v["bytes"] for v in up.values())
        assert devices["wifi"]["tx_bytes"] == entered == 30 * (500 + 28)
        inodes = ns.inodes()
        assert set(inodes) == {"cav", "rsu", "hub"}
        for s in (harness, sender, rx):
            s.close()
    finally:
        if link is not None:
            link.stop(drain_s=0.0)
        reactor.close()
        ns.close()
    time.sleep(0.05)
    assert namespaces_alive(inodes) == {}
    assert not [n for _, n in socket.if_nameindex() if n in ("wifi", "cav-wifi", "br0")]


def test_missing_tools_or_root_are_said_in_one_line(monkeypatch) -> None:
    import shutil

    monkeypatch.setattr("os.geteuid", lambda: 0)
    monkeypatch.setattr("os.path.exists", lambda p: True)
    real = shutil.which
    monkeypatch.setattr(shutil, "which", lambda t: None if t == "setpriv" else real(t) or "/usr/bin/" + t)
    assert missing_privileges() == "starting processes in network namespaces needs setpriv (util-linux), not found"
    monkeypatch.setattr("os.geteuid", lambda: 1000)
    why = missing_privileges()
    assert "need root" in why and "\n" not in why
