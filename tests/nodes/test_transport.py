"""ZenohTransport's pipelining, on a stand-in session: what is asked for, in which order, and reused."""

from __future__ import annotations

import zenoh

from testbed.nodes.transport import ZenohTransport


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

    def get(self, key: str, timeout: float, consolidation=None):
        self.asked.append(key)
        self.consolidation.append(consolidation)
        return [_Reply(key.encode())]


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
