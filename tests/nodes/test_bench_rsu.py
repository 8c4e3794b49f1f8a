"""The bench's RSU process (testbed.nodes.bench_rsu) and the bench's child-process helper."""

from __future__ import annotations

import sys
import threading

import pytest

from testbed.bundles.signing import generate_key, load_private_key
from testbed.nodes import bus
from testbed.nodes import cp_message as cpm
from testbed.nodes.bench import RsuProcess, _Child, paper_size_bundle
from testbed.nodes.bench_rsu import RSU_ID
from testbed.nodes.download import Downloader
from testbed.nodes.transport import ZenohTransport
from tests.waiting import wait_until

#: bound on every wait below: each returns as soon as what it waits for happens
DEADLINE_S = 10.0


@pytest.fixture
def rsu(tmp_path):
    keys = generate_key(tmp_path / "op.key", tmp_path / "op.pub")
    store = tmp_path / "store"
    store.mkdir()
    paper_size_bundle(store, load_private_key(keys.private), hidden=32)
    port = bus.free_port()
    proc = RsuProcess(tmp_path, store, 4, [bus.endpoint("tcp", port)])
    yield proc, port, keys, tmp_path
    proc.stop()


def test_it_publishes_cp_on_command_and_serves_bundles_through_the_rsu_code(rsu):
    proc, port, keys, tmp = rsu
    assert proc.ready["agents"] == ["paper-size"]
    got: list[bytes] = []
    lock = threading.Lock()
    cav = bus.client_via(bus.endpoint("tcp", port), lowlatency=True)
    try:
        def on_cp(sample):
            with lock:
                got.append(sample.payload.to_bytes())

        def cp_frames() -> list[bytes]:
            with lock:
                return [b for b in got if len(b) > 16]  # the hellos are shorter

        cav.declare_subscriber(bus.K.cp(RSU_ID), on_cp)
        # the subscription reaches the RSU asynchronously: it says hello until the CAV hears one
        wait_until(lambda: proc.ask({"op": "hello"}, timeout_s=10) and bool(got), DEADLINE_S,
                   "the CAV to hear the RSU's hello", poll_s=0.02)
        sent = proc.ask({"op": "cp", "objects": 3, "rate_hz": 200, "messages": 5}, timeout_s=10)
        assert sent["last_seq"] - sent["first_seq"] == 4 and sent["t1_ns"] > sent["t0_ns"]
        wait_until(lambda: len(cp_frames()) >= 5, DEADLINE_S, "the 5 CP messages to reach the CAV",
                   detail=lambda: f"{len(cp_frames())} arrived")
        msgs = [cpm.decode(b) for b in cp_frames()]
        assert [m.seq for m in msgs] == list(range(sent["first_seq"], sent["last_seq"] + 1))
        assert all(len(m.object_id) == 3 for m in msgs) and len(got[-1]) == sent["bytes"]
        # the download path: the real downloader against the RSU's agent store (4 KiB chunks)
        tr = ZenohTransport("direct", lambda _t: cav, bus.K.agents(RSU_ID), depth=3)
        res = Downloader([tr], keys.public, out_dir=tmp / "dl", chunk_timeout_s=5.0).download("paper-size")
        assert res.ok and res.chunk_count > 3, res.detail
    finally:
        cav.close()


def test_a_bad_command_is_refused_by_name_and_the_rsu_goes_on(rsu):
    proc = rsu[0]
    with pytest.raises(RuntimeError, match="unknown op 'nope'"):
        proc.ask({"op": "nope"}, timeout_s=10)
    with pytest.raises(RuntimeError, match="out of range"):
        proc.ask({"op": "cp", "objects": 0, "rate_hz": 10, "messages": 1}, timeout_s=10)
    assert proc.ask({"op": "hello"}, timeout_s=10) == {"ok": True}
    proc.stop()
    assert proc.proc.returncode == 0


def test_a_child_that_dies_is_reported_with_its_stderr(tmp_path):
    with pytest.raises(RuntimeError, match=r"exited while starting \(rc 3\).*no store here"):
        _Child("RSU", [sys.executable, "-c", "import sys; sys.stderr.write('no store here'); sys.exit(3)"],
               tmp_path / "rsu.stderr", "stop\n")


def test_a_silent_child_is_stopped_and_reported(tmp_path):
    with pytest.raises(RuntimeError, match="said nothing for 0.5 s while starting"):
        # the stimulus: a child that hangs without a word (and ignores the stop line) for longer than the test
        _Child("links", [sys.executable, "-c", "import time; time.sleep(30)"], tmp_path / "x.stderr", "stop\n",
               ready_timeout_s=0.5)


def test_the_raw_transfer_takes_at_least_what_the_link_offers():
    """The bench's raw row: a plain TCP request and reply through a shaped relay (32 Mbps, 5 ms)."""
    import socket

    from testbed.net import LinkRelay, load_profile
    from testbed.nodes.bench import download_window_ms, raw_tcp_transfer

    profile = load_profile("example")
    server = socket.create_server(("127.0.0.1", 0))
    relay = LinkRelay(profile, tcp=[(("127.0.0.1", 0), ("127.0.0.1", server.getsockname()[1]))], seed=3).start()
    try:
        payload = bytes(range(256)) * 800  # 200 kB: 50 ms at 32 Mbps
        t0, t1 = raw_tcp_transfer(relay.tcp_addresses[0][1], server, payload, timeout_s=10.0)
        took_ms = (t1 - t0) / 1e6
        # serialization alone (the constant-rate window less its base delay) is a hard floor; jitter is 1 ms sd
        floor_ms = download_window_ms(profile, len(payload), 0, 10**18) - profile.down.delay.base_ms
        assert floor_ms < took_ms < floor_ms + 2 * profile.down.delay.base_ms + 60.0
        server.close()  # nobody behind the relay any more: an error naming the transfer, not a hang
        with socket.create_server(("127.0.0.1", 0)) as elsewhere:
            with pytest.raises(RuntimeError, match=r"raw TCP transfer through the relay: 0 of 204800 B"):
                raw_tcp_transfer(relay.tcp_addresses[0][1], elsewhere, payload, timeout_s=1.0)
    finally:
        relay.stop()
        server.close()


def test_sigterm_closes_the_rsu_and_it_exits_cleanly(rsu):
    import signal

    proc = rsu[0]
    proc.proc.send_signal(signal.SIGTERM)
    assert proc.proc.wait(timeout=20) == 0


def test_with_security_on_the_rsu_is_on_the_closed_bus_signs_cp_and_serves_tuf(tmp_path):
    """``--security on``: the bench's RSU as ``ldt run``'s (issue 17). A session without the bench's
    credentials is refused; the CAV's credentials open one over TLS, its checks accept the signed CP
    (the same messages unsigned: refused), and the TUF download for the CAV's route is loaded."""
    import zenoh

    from testbed.nodes import pki
    from testbed.nodes.bench import Security, _as, stage_security
    from testbed.nodes.cp_auth import CpRejected

    keys = generate_key(tmp_path / "op.key", tmp_path / "op.pub")
    store = tmp_path / "store"
    store.mkdir()
    op = load_private_key(keys.private)
    paper_size_bundle(store, op, hidden=32)
    with pki.RunSecrets.create("bench-test") as secrets:
        sec = stage_security(tmp_path, secrets, store, op, 4, ["cav-1"])
        assert not secrets.dir.is_relative_to(tmp_path)  # private keys outside the bench's folder
        cp_port, tls_port = bus.free_udp_port(), bus.free_port()
        proc = RsuProcess(tmp_path, store, 4, [bus.endpoint("udp", cp_port), bus.endpoint("tls", tls_port)], "on",
                          sec.rsu_args)
        try:
            with pytest.raises(zenoh.ZError):  # no credentials: refused at open (udp: no password)
                bus.client_via(bus.endpoint("udp", cp_port), timeout_ms=1000).close()
            with _as(sec.cav_identity):
                cav = bus.client_via(bus.endpoint("tls", tls_port), lowlatency=True)
            try:
                got: list[bytes] = []
                cav.declare_subscriber(bus.K.cp(RSU_ID), lambda s: got.append(s.payload.to_bytes()))
                wait_until(lambda: proc.ask({"op": "hello"}, timeout_s=10) and bool(got), DEADLINE_S,
                           "the CAV to hear the RSU's hello", poll_s=0.02)
                proc.ask({"op": "cp", "objects": 3, "rate_hz": 200, "messages": 5}, timeout_s=10)
                wait_until(lambda: len([b for b in got if len(b) > 16]) >= 5, DEADLINE_S, "5 CP messages")
                frames = [b for b in got if len(b) > 16]
                checks = sec.verifier()
                assert [checks.check(b, cpm.decode(b).send_time_ns + 1_000_000).seq for b in frames] == \
                    sorted(cpm.decode(b).seq for b in frames)
                unsigned = cpm.encode(cpm.decode(frames[0]), signed=False)
                with pytest.raises(CpRejected) as no:
                    sec.verifier().check(unsigned, cpm.decode(unsigned).send_time_ns + 1_000_000)
                assert no.value.reason == "unsigned"
                assert Security("off").verifier().check(unsigned, cpm.decode(unsigned).send_time_ns + 1_000_000)
                tr = ZenohTransport("direct", lambda _t: cav, bus.K.agents(RSU_ID), depth=3)
                d = Downloader([tr], sec.trust, out_dir=tmp_path / "dl", route=(1, "right"),
                               state_dir=tmp_path / "state", chunk_timeout_s=5.0)
                sel = d.select()  # as the bench and ldt run's CAV: the route's target from signed metadata
                assert sel.ok and sel.name == "paper-size", (sel.reason, sel.detail)
                assert any("timestamp" in str(c) for c in sel.chunk_log)  # over TUF: its metadata first
                res = d.download("paper-size")
                assert res.ok, (res.reason, res.detail)
            finally:
                cav.close()
        finally:
            proc.stop()
