"""tools/ldt_cp.lua, the Wireshark dissector of the CP messages, read by tshark on a pcap the
link's own writer made: every header and object field as cp_message.encode wrote it."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from testbed.net.pcap import PcapWriter
from testbed.nodes import cp_message as cp

LUA = Path(__file__).resolve().parents[1] / "tools" / "ldt_cp.lua"
FIELDS = ("ldcp.rsu_id", "ldcp.frame", "ldcp.seq", "ldcp.send_time_ns", "ldcp.t", "ldcp.n_objects",
          "ldcp.flags.signed", "ldcp.object.object_id", "ldcp.object.x", "ldcp.object.label", "ldcp.length")

pytestmark = pytest.mark.skipif(shutil.which("tshark") is None, reason="tshark is not installed (install.sh does)")


def message(seq: int, n: int, signed: bool = False) -> bytearray:
    rng = np.random.default_rng(seq)
    objects = {name: rng.uniform(0.1, 0.9, n).astype(np.float32) for name in cp.OBJECT_FIELDS[1:16]}
    objects["x"] = rng.uniform(-20, 20, n).astype(np.float32)
    msg = cp.CpMessage(rsu_id=3, frame=100 + seq, seq=seq, t=10.0 + seq / 10, origin_x=1.5, origin_y=-2.0,
                       send_time_ns=1_700_000_000_123_456_789 + seq, object_id=np.arange(n, dtype=np.uint32) + 7,
                       label=np.full(n, 1, np.uint8), shape_type=np.zeros(n, np.uint8),
                       orientation_availability=np.ones(n, np.uint8), **objects)
    return cp.encode(msg, signed=signed)


def test_tshark_reads_every_cp_message_inside_its_framing(tmp_path):
    pcap = tmp_path / "cp.pcap"
    with PcapWriter(pcap) as w:
        # zenoh's framing in front, as on the bus; a packet without a message; a signed one
        w.udp(1_700_000_000_000_000_000, ("10.0.0.1", 7447), ("10.0.0.2", 7448), b"\x05\x01zenoh" + message(1, 2))
        w.udp(1_700_000_000_100_000_000, ("10.0.0.1", 7447), ("10.0.0.2", 7448), b"no message here" * 8)
        w.udp(1_700_000_000_200_000_000, ("10.0.0.1", 7447), ("10.0.0.2", 7448), b"\x00" + message(2, 1, signed=True))
    r = subprocess.run(["tshark", "-n", "-X", f"lua_script:{LUA}", "-r", str(pcap), "-Y", "ldcp", "-T", "fields",
                        "-E", "separator=;", *[a for f in FIELDS for a in ("-e", f)]],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rows = [line.split(";") for line in r.stdout.splitlines()]
    assert len(rows) == 2, r.stdout + r.stderr  # the packet without a message is not one
    by = [dict(zip(FIELDS, row)) for row in rows]
    for row, (seq, n) in zip(by, ((1, 2), (2, 1))):
        decoded = cp.decode(message(seq, n, signed=seq == 2))
        assert row["ldcp.rsu_id"] == "3" and row["ldcp.frame"] == str(100 + seq) and row["ldcp.seq"] == str(seq)
        assert row["ldcp.send_time_ns"] == str(1_700_000_000_123_456_789 + seq)  # all 64 bits
        assert float(row["ldcp.t"]) == pytest.approx(decoded.t)
        assert row["ldcp.n_objects"] == str(n)
        assert row["ldcp.length"] == str(len(message(seq, n, signed=seq == 2)))  # header to trailer
        assert row["ldcp.object.object_id"].split(",") == [str(7 + i) for i in range(n)]
        xs = [float(x) for x in row["ldcp.object.x"].split(",")]
        assert xs == pytest.approx(decoded.x.tolist(), rel=1e-5)  # tshark prints 6 significant digits
        assert row["ldcp.object.label"].split(",") == ["1"] * n
    assert by[0]["ldcp.flags.signed"] in ("False", "0") and by[1]["ldcp.flags.signed"] in ("True", "1")


def test_tshark_reads_the_cp_of_a_real_run_off_its_wifi_pcap(default_like_run):
    """The shared default-like run is made with ``pcap=True`` (``tests/nodes/shared_run.py``). CP
    goes on the RSU's ``udp/`` endpoint, unencrypted, through the CAV's wifi link: every message the
    CAV logged in ``cp_rx`` is in that link's pcap, read by the dissector with the header's values,
    and every message the dissector finds is one the RSU sent (``cp_tx``)."""
    from testbed.runs.reader import open_run

    run = open_run(default_like_run.run_dir)
    assert run.plan.links_pcap and run.plan.rsus["rsu-1"].cp_listen.startswith("udp/")
    pcap = default_like_run.run_dir / "links" / "cav-1.wifi.pcap"
    fields = ("ldcp.rsu_id", "ldcp.seq", "ldcp.send_time_ns", "ldcp.n_objects", "ldcp.length", "ldcp.sig.magic")
    r = subprocess.run(["tshark", "-n", "-X", f"lua_script:{LUA}", "-r", str(pcap), "-Y", "ldcp", "-T", "fields",
                        "-E", "separator=;", "-E", "occurrence=f", *[a for f in fields for a in ("-e", f)]],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rows = [dict(zip(fields, line.split(";"))) for line in r.stdout.splitlines()]
    seen = {(int(x["ldcp.seq"]), int(x["ldcp.send_time_ns"]), int(x["ldcp.n_objects"]), int(x["ldcp.length"]))
            for x in rows}
    rx, tx = run.table("cp_rx"), run.table("cp_tx")
    assert len(rx) > 0
    logged = {(int(s), int(t), int(n), int(b)) for s, t, n, b in zip(rx.seq, rx.send_ns, rx.objects, rx.bytes)}
    sent = {(int(s), int(t), int(n), int(b)) for s, t, n, b in zip(tx.seq, tx.send_ns, tx.objects, tx.bytes)}
    assert logged <= seen, sorted(logged - seen)[:5]  # every CP message the CAV took, seen on the wire
    assert seen <= sent, sorted(seen - sent)[:5]  # and nothing the RSU did not send
    assert {x["ldcp.rsu_id"] for x in rows} == {"1"}
    assert run.plan.cp.auth != "signed" or {x["ldcp.sig.magic"] for x in rows} == {"LDSG"}


# ---------------------------------------------------------------------- the download's chunks (LDCK)

CHUNK_LUA = LUA.with_name("ldt_chunk.lua")
CHUNK_FIELDS = ("ldck.index", "ldck.count", "ldck.length", "ldck.chunk_size", "ldck.offset", "ldck.name_hash",
                "ldck.head", "ldck.captured")


def _tshark_chunks(pcap: Path, *extra: str) -> list[dict[str, list[str]]]:
    """One dict per packet with a chunk header: field -> its values in that packet (one per header)."""
    r = subprocess.run(["tshark", "-n", "-X", f"lua_script:{CHUNK_LUA}", *extra, "-r", str(pcap), "-Y", "ldck",
                        "-T", "fields", "-E", "separator=;", *[a for f in CHUNK_FIELDS for a in ("-e", f)]],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return [{f: v.split(",") for f, v in zip(CHUNK_FIELDS, line.split(";"))} for line in r.stdout.splitlines()]


def test_tshark_reads_every_chunk_header_inside_zenoh_like_tcp_framing(tmp_path):
    """Chunk replies as the store frames them, behind a zenoh-like batch prefix (2-byte length, a few
    message bytes) on a TCP stream the project's PcapWriter writes: a chunk spread over segments, a
    segment with two headers, a header cut in two by a segment boundary, and a decoy "LDCK" with
    implausible fields. tshark's fields are what frame_chunk wrote."""
    from testbed.bundles.store import CHUNK_HEADER_BYTES, frame_chunk, name_hash

    name, size = "intersection-1-right", 4096
    image = bytes((7 * i) % 251 for i in range(4 * size + 100))
    count = 5
    chunks = [image[k * size:(k + 1) * size] for k in range(count)]
    replies = [frame_chunk(name, k, count, size, c) for k, c in enumerate(chunks)]

    def batch(body: bytes) -> bytes:  # zenoh 1.x on TCP: a little-endian batch length, then its messages
        return len(body).to_bytes(2, "little") + b"\x05\x00\x1f" + body

    s0, s1, s2, s3, s4 = (batch(r) for r in replies)
    cut = 3 + 2 + 10  # inside chunk 2's header
    segments = [s0[:1000], s0[1000:] + b"LDCK\x09" + b"\x00" * 40,  # chunk 0 over two segments; a decoy
                s1 + s2[:cut], s2[cut:],  # chunk 2's header across a segment boundary
                s3 + s4]  # two headers in one segment (the last chunk is the short one)
    pcap = tmp_path / "chunks.pcap"
    t = 1_700_000_000_000_000_000
    with PcapWriter(pcap) as w:
        w.tcp_open(1, ("10.0.0.2", 40000), ("10.0.0.1", 7447), t)
        w.tcp_data(1, "up", t + 1000, b"query bytes LDCK")
        for i, seg in enumerate(segments):
            w.tcp_data(1, "down", t + 2000 * (i + 1), seg)
        w.tcp_close(1, t + 100_000)
    rows = _tshark_chunks(pcap)
    assert [row["ldck.index"] for row in rows] == [["0"], ["1"], ["2"], ["3", "4"]], rows
    got = {int(k): {f: row[f][j] for f in CHUNK_FIELDS} for row in rows for j, k in enumerate(row["ldck.index"])}
    for k in range(count):
        assert (got[k]["ldck.count"], got[k]["ldck.length"], got[k]["ldck.chunk_size"]) == (
            str(count), str(len(chunks[k])), str(size))
        assert int(got[k]["ldck.offset"]) == k * size and got[k]["ldck.name_hash"] == name_hash(name).hex()
        assert got[k]["ldck.head"] == chunks[k][:16].hex()
    # the chunk bytes each packet holds: chunk 0's first segment; the header cut in two, then the rest
    assert [got[k]["ldck.captured"] for k in range(count)] == [
        str(1000 - 5 - CHUNK_HEADER_BYTES), str(size), str(len(s2) - 5 - CHUNK_HEADER_BYTES), str(size), "100"]


def _bindable(port: int) -> bool:
    import socket

    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a connection in TIME_WAIT is no listener
        try:
            s.bind(("127.0.0.1", port))
            s.listen()
        except OSError:
            return False
    return True


def test_tshark_finds_every_chunk_of_a_real_open_bus_download_through_the_tcp_relay(tmp_path):
    """A real transfer: the store's chunks answered by a zenoh queryable on plain ``tcp/`` (an open
    bus), fetched by the downloader's zenoh transport through the TCP relay, which writes the pcap
    (as ``ldt run --pcap`` does). tshark finds every chunk index 0..n-1 with the header the store
    wrote; zenoh cut each 256 KiB reply into 64 KiB batches and the relay into MSS segments, so each
    header is in one packet (or across two: the dissector joins them). Every socket is closed after."""
    import zenoh
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from testbed.bundles.signing import sign_bundle
    from testbed.bundles.store import AgentStore, name_hash
    from testbed.net.runtime import LinkRelay
    from testbed.nodes.download import Downloader
    from testbed.nodes.transport import ZenohTransport, _free_port, plain_config, store_answerer
    from tests.net.conftest import make_profile

    name = "intersection-1-right"
    store_dir = tmp_path / "store"
    store_dir.mkdir()
    shutil.copytree(Path(__file__).resolve().parents[1] / "agents" / name, store_dir / name)
    op = Ed25519PrivateKey.generate()
    sign_bundle(store_dir / name, op)
    store = AgentStore(store_dir)
    ix = store.index(name)
    n = ix["chunk_count"]
    assert n >= 5
    prefix, port = "ldt/rsu/rsu-1/agents", _free_port()

    answer, conf = store_answerer(store, prefix), plain_config

    pcap = tmp_path / "mmwave.pcap"
    server = zenoh.open(conf(mode='"peer"', listen__endpoints=f'["tcp/127.0.0.1:{port}"]'))
    try:
        q = server.declare_queryable(prefix + "/**", answer)
        with LinkRelay(make_profile(), tcp=[(("127.0.0.1", 0), ("127.0.0.1", port))], pcap_path=pcap) as relay:
            relay_port = relay.tcp_addresses[0][1]
            client = zenoh.open(conf(mode='"client"', connect__endpoints=f'["tcp/127.0.0.1:{relay_port}"]'))
            try:
                tr = ZenohTransport("mmwave", lambda _t: client, prefix, depth=2)
                res = Downloader([tr], op.public_key(), out_dir=tmp_path / "cav", chunk_timeout_s=5.0).download(name)
            finally:
                client.close()
        q.undeclare()
    finally:
        server.close()
    assert res.ok, res.detail
    assert _bindable(port) and _bindable(relay_port)  # the store's and the relay's ports are free again
    rows = _tshark_chunks(pcap)
    got = {int(k): {f: row[f][j] for f in CHUNK_FIELDS} for row in rows for j, k in enumerate(row["ldck.index"])}
    assert sorted(got) == list(range(n)), sorted(got)
    for k, row in got.items():
        size = min(ix["chunk_size"], ix["total_bytes"] - k * ix["chunk_size"])
        assert (row["ldck.count"], row["ldck.length"], row["ldck.chunk_size"], row["ldck.offset"]) == (
            str(n), str(size), str(ix["chunk_size"]), str(k * ix["chunk_size"]))
        assert row["ldck.name_hash"] == name_hash(name).hex()


def test_a_default_runs_chunks_are_ciphertext_on_its_pcap(default_like_run):
    """The shared run's bus is closed (``tls/``): the agent came over mmWave, and that link's pcap
    holds no readable chunk header: the header says nothing on the wire of a default run."""
    from testbed.runs.reader import open_run

    run = open_run(default_like_run.run_dir)
    dl = run.table("downloads")
    assert run.plan.bus.mode == "closed" and run.plan.links_pcap
    assert len(dl) == 1 and bool(dl.ok.iloc[0]) and int(dl.bytes_mmwave.iloc[0]) > 0
    assert _tshark_chunks(default_like_run.run_dir / "links" / "cav-1.mmwave.pcap") == []
