"""ZenohTransport's pipelining, on a stand-in session: what is asked for, in which order, and reused."""

from __future__ import annotations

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

    def get(self, key: str, timeout: float):
        self.asked.append(key)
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
