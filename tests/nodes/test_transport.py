"""ZenohTransport's pipelining, on a stand-in session: what is asked for, in which order, and reused;
and on a real zenoh session, how long a chunk is waited for and what a failure is called."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from testbed.nodes import bus
from testbed.nodes.download import TransportError
from testbed.nodes.transport import ZenohTransport
from tests.waiting import wait_until


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = _Payload(data)


class _Reply:
    def __init__(self, data: bytes) -> None:
        self.ok, self.err = _Sample(data), None


class _Session:
    """Answers every query at once with its own key as the payload; notes the keys in order."""

    def __init__(self) -> None:
        self.asked: list[str] = []
        self.consolidation: list = []

    def get(self, key: str, handler, timeout: float, consolidation=None) -> None:
        self.asked.append(key)
        self.consolidation.append(consolidation)
        handler(_Reply(key.encode()))
        handler.drop()


def _transport(depth: int = 3):
    s = _Session()
    return ZenohTransport("mmwave", lambda _t: s, "ldt/rsu/r/agents", depth=depth), s


def test_prefetch_sends_the_index_then_the_first_chunks_and_fetch_reuses_them():
    tr, s = _transport(depth=3)
    tr.prefetch("a/index", 1.0)
    tr.prefetch("a/chunk/0", 1.0)
    p = "ldt/rsu/r/agents/"
    assert s.asked == [p + "a/index"] + [p + f"a/chunk/{j}" for j in range(4)]
    assert tr.fetch("a/index", 1.0) == (p + "a/index").encode()
    assert tr.fetch("a/chunk/0", 1.0) == (p + "a/chunk/0").encode()
    assert len(s.asked) == 5  # chunk 0 and the depth after it were in flight already, as in steady state
    assert tr.fetch("a/chunk/1", 1.0) == (p + "a/chunk/1").encode()
    assert s.asked[5:] == [p + "a/chunk/4"]  # from here on one new query per chunk


def test_prefetch_does_nothing_without_pipelining_or_a_session():
    tr, s = _transport(depth=0)
    tr.prefetch("a/index", 1.0)
    tr.prefetch("a/chunk/0", 1.0)
    assert s.asked == []
    down = ZenohTransport("mmwave", lambda _t: None, "x", depth=3)
    down.prefetch("a/chunk/0", 1.0)  # the radio is down: no error, nothing held
    assert down._pending == {}


def test_queries_ask_for_no_consolidation():
    # zenoh's default (LATEST) would hold each reply until the queryable's final message is in
    tr, s = _transport(depth=2)
    tr.prefetch("a/index", 1.0)
    tr.fetch("a/index", 1.0)
    tr.fetch("a/chunk/0", 1.0)
    assert s.consolidation and all(c == zenoh.ConsolidationMode.NONE for c in s.consolidation)


def test_no_query_goes_past_the_last_chunk_once_the_count_is_known():
    tr, s = _transport(depth=3)
    p = "ldt/rsu/r/agents/"
    tr.chunk_count("a", 3)
    tr.fetch("a/chunk/0", 1.0)
    assert s.asked == [p + f"a/chunk/{j}" for j in range(3)]
    tr.fetch("a/chunk/1", 1.0)
    tr.fetch("a/chunk/2", 1.0)
    assert len(s.asked) == 3
    tr.fetch("b/chunk/0", 1.0)  # another bundle: its count is not known, the full depth goes out
    assert s.asked[3:] == [p + f"b/chunk/{j}" for j in range(4)]


@pytest.fixture
def silent_store():
    """A real session whose queryable keeps every query and answers none (a link that went down),
    except keys under ``gone/``, which get the store's error reply."""
    session = bus.peer([bus.endpoint("tcp", bus.free_port())])
    held: list = []
    lock = threading.Lock()

    def on_query(query) -> None:
        if "/gone/" in str(query.key_expr):
            query.reply_err("unknown bundle gone")
            return
        with lock:
            held.append(query)  # never answered: the query stays open until its timeout

    queryable = session.declare_queryable("ldt/rsu/r/agents/**", on_query)
    yield session
    queryable.undeclare()
    with lock:
        held.clear()
    session.close()


def test_a_pipelined_chunk_times_out_from_when_it_is_asked_for(silent_store):
    # chunk 1 went out with chunk 0 (depth 3: zenoh may keep it for 4 x 0.3 s); the downloader's
    # timeout still counts from its ask, so a failover is not 1.2 s late
    tr = ZenohTransport("mmwave", lambda _t: silent_store, "ldt/rsu/r/agents", depth=3)
    with pytest.raises(TransportError) as first:
        tr.fetch("a/chunk/0", 0.3)
    assert first.value.kind == "timeout"
    tr.prefetch("a/chunk/1", 0.3)
    t0 = time.monotonic()
    with pytest.raises(TransportError) as held:
        tr.fetch("a/chunk/1", 0.3)
    waited = time.monotonic() - t0
    assert held.value.kind == "timeout"
    assert 0.3 <= waited < 1.0


def test_zenohs_own_timeout_is_a_timeout_and_the_stores_error_is_remote(silent_store):
    tr = ZenohTransport("mmwave", lambda _t: silent_store, "ldt/rsu/r/agents", depth=1)
    tr.prefetch("a/chunk/0", 0.1)  # zenoh gives up on it after 2 x 0.1 s with its error reply "Timeout"
    held = tr._pending["a/chunk/0"][1]
    wait_until(lambda: not held.queue.empty(), 10.0, "zenoh's reply to the held query (it gives up after 0.2 s)")
    with pytest.raises(TransportError) as late:
        tr.fetch("a/chunk/0", 5.0)
    assert late.value.kind == "timeout"
    with pytest.raises(TransportError) as gone:
        tr.fetch("gone/index", 5.0)
    assert gone.value.kind == "remote" and "unknown bundle gone" in str(gone.value)


def test_a_query_nobody_can_answer_is_unreachable_at_once():
    session = bus.peer([bus.endpoint("tcp", bus.free_port())])  # no queryable anywhere
    try:
        tr = ZenohTransport("wifi", lambda _t: session, "ldt/rsu/r/agents", depth=2)
        t0 = time.monotonic()
        with pytest.raises(TransportError) as e:
            tr.fetch("a/index", 5.0)
        assert e.value.kind == "unreachable" and time.monotonic() - t0 < 2.5
    finally:
        session.close()


class _HugePayload:
    """A reply zenoh holds whose length is known: reading it would copy 512 MB."""

    def __len__(self) -> int:
        return 512 * 1024 * 1024

    def to_bytes(self) -> bytes:
        raise AssertionError("an over-size reply was read")


class _HugeSession(_Session):
    def get(self, key: str, handler, timeout: float, consolidation=None) -> None:
        self.asked.append(key)
        reply = _Reply(b"")
        reply.ok.payload = _HugePayload()
        handler(reply)
        handler.drop()


def test_an_over_size_reply_is_refused_unread():
    """The index padded to 512 MB: the transport looks at the reply's length before it reads a byte
    (the old fetch called ``payload.to_bytes()`` on whatever came, and the index was parsed after)."""
    s = _HugeSession()
    tr = ZenohTransport("mmwave", lambda _t: s, "ldt/rsu/r/agents", depth=0)
    with pytest.raises(TransportError) as e:
        tr.fetch("a/index", 1.0, max_bytes=1024 * 1024)
    assert e.value.kind == "oversize" and "not read" in str(e.value)



def test_the_distribution_bench_downloads_over_both_paths():
    """``ldt node download-bench``'s library call, once per path over a real zenoh session. Its sessions
    once had zenoh's shared memory on: the replies skipped the socket, and each run of the bench left a
    /dev/shm/<n>.zenoh segment behind after the process ended."""
    from pathlib import Path

    from testbed.nodes.transport import bench_distribution

    shm = Path("/dev/shm")
    before = set(shm.glob("*.zenoh")) if shm.is_dir() else set()
    res = bench_distribution(str(Path(__file__).resolve().parents[2] / "agents" / "intersection-1-right"), repeat=1)
    assert (set(shm.glob("*.zenoh")) if shm.is_dir() else set()) == before, "a zenoh shared-memory segment"
    tuf, signed = res["paths"]["tuf"], res["paths"]["signed"]
    assert tuf["n"] == signed["n"] == 1 and tuf["image_bytes"] == signed["image_bytes"]
    assert tuf["requests"] > signed["requests"]  # the metadata files
    assert 0 < tuf["last_byte_p50_ms"] <= tuf["loaded_p50_ms"]


def test_the_download_bench_command_runs(capsys):
    import json as _json

    from testbed.cli import main

    assert main(["node", "download-bench", "--repeat", "1", "--json"]) == 0
    out = _json.loads(capsys.readouterr().out)
    assert set(out["paths"]) == {"tuf", "signed"} and out["repeat"] == 1
    assert main(["node", "download-bench", "--repeat", "0"]) == 2


def test_every_query_names_its_cav_so_the_rsu_bounds_each_cav_apart():
    """With ``client`` each query (TUF metadata, index, chunks, pipelined ones too) carries
    ``cav=<id>``, and the RSU's limiter (what ``RsuNode._on_agents`` calls with the query's
    parameters) sees two CAVs as two clients. Before, queries named nobody: every CAV was the one
    anonymous client, and one CAV's download could use up the per-client bound of all."""
    from testbed.nodes.limits import ANONYMOUS, RsuServices
    from testbed.runs.plan import LimitsPlan

    session = bus.peer([bus.endpoint("tcp", bus.free_port())])
    services = RsuServices(LimitsPlan(), now=0.0)
    seen: list[tuple[str, str]] = []
    lock = threading.Lock()

    def on_query(query) -> None:
        ticket = services.admit_query(query.parameters, None, 0.0)
        client = getattr(ticket, "client", "refused")
        if hasattr(ticket, "client"):
            services.agents.release(ticket)
        with lock:
            seen.append((str(query.key_expr), client))
        query.reply(query.key_expr, b"x")

    queryable = session.declare_queryable("ldt/rsu/r/agents/**", on_query)
    try:
        cavs = {c: ZenohTransport("mmwave", lambda _t: session, "ldt/rsu/r/agents", depth=1, client=c)
                for c in ("cav-1", "cav-2")}
        anon = ZenohTransport("mmwave", lambda _t: session, "ldt/rsu/r/agents", depth=0)
        for tr in cavs.values():
            assert tr.fetch("tuf/timestamp.json", 2.0) == b"x"
            assert tr.fetch("a/index", 2.0) == b"x"
            assert tr.fetch("a/chunk/0", 2.0) == b"x"  # and chunk 1, sent ahead
        assert anon.fetch("a/index", 2.0) == b"x"
        wait_until(lambda: len(seen) == 9, 10.0, "every query to reach the queryable")
        with lock:
            got = list(seen)
        p = "ldt/rsu/r/agents/"
        # the parameter is not part of the key: the store answers the same paths
        assert sorted(k for k, _ in got) == sorted([p + "tuf/timestamp.json", p + "a/index", p + "a/chunk/0",
                                                    p + "a/chunk/1"] * 2 + [p + "a/index"])
        assert sorted(c for _, c in got) == ["-"] + ["cav-1"] * 4 + ["cav-2"] * 4
        assert ANONYMOUS == "-"
    finally:
        queryable.undeclare()
        session.close()
