"""The downloader's transport over a zenoh session, with request pipelining.

``download.Downloader`` asks for one chunk at a time (its failover and resume
logic is simpler so). Stop-and-wait would leave the link idle for a round trip
and the middleware's turn between chunks: at 1.2 Gbps and 1 MiB chunks that is
a third of the time. So when chunk *k* is asked for, this transport also sends
the queries for chunks *k+1 .. k+depth* (zenoh queries are asynchronous:
``get`` returns at once) and hands their replies over when the downloader asks.
A speculative query that is never asked for (the last chunks, a failover) is
dropped; at most ``depth`` chunks beyond the one in flight cross a link that
then fails.

``prefetch`` starts that pipeline before the downloader asks: on a fresh
download it prefetches the index and then chunk 0 (with the ``depth`` after
it), in that order, so the first chunks follow the index over the link
instead of one round trip later (the serial index round trip was the
largest fixed cost of a download over mmWave; docs/nodes.md). The
downloader still checks every chunk against the signed index before it keeps
it; a refused index leaves those replies unread. Once it has read the index,
the downloader tells the transport how many chunks there are
(``chunk_count``), so that no query goes out for a chunk past the last one
(before that, a bundle shorter than the prefetch gets error replies for the
chunks it does not have).

The downloader's chunk timeout runs from when it asks for a chunk, also for
one whose query went out earlier: zenoh's handlers have no timed receive, so
each query's replies go through a callback into a queue that ``fetch`` waits
on with the deadline. A speculative query's own zenoh timeout is longer (the
``depth`` chunks ahead of it may take that long to cross a slow link); a
query zenoh gave up on (its error reply ``Timeout``) is a timeout, not an
error from the store.

Queries ask for no consolidation: zenoh's default for a plain key expression
(``AUTO``, which is ``LATEST``) holds every reply back until the queryable's
final message has arrived, and on a link that final message can sit behind
the next chunk's first 64 KB batch, so the index reached the downloader
milliseconds after the relay had delivered it (docs/nodes.md). Each key here
has one queryable (its RSU), so there is nothing to consolidate.

Reply sizes: ``fetch(key, timeout_s, max_bytes)`` looks at a reply's length
(zenoh's ``ZBytes`` knows it) before it copies or parses a byte of it, and
answers an over-size reply with ``TransportError(kind="oversize")``: a chunk
padded to hundreds of MB, or an index or metadata file of 512 MB, is dropped
unread (zenoh itself still received it; its own ``max_message_size`` bounds
that, on the session's configuration: ``bus.RX_MAX_MESSAGE_BYTES``).
The transport hands a reply over as it came: a chunk reply starts with the
store's 32-byte ``LDCK`` header (``store.frame_chunk``), which the downloader
checks against the chunk it asked for and strips (its cap for a chunk is the
chunk's signed size plus that header).

Who asks: with ``client`` (the CAV's id) every query carries ``?cav=<id>``
(index, chunks, TUF metadata), so that the RSU's per-client bound on
concurrent queries (``testbed.nodes.limits``) counts each CAV on its own;
without it all CAVs would be one anonymous client and share one bound. The
parameter is not part of the key: the store answers the same path.
"""

from __future__ import annotations

import queue
import re
import time
from collections.abc import Callable

import zenoh

from testbed.nodes.download import TransportError

__all__ = ["ZenohTransport", "bench_distribution"]

_CHUNK = re.compile(r"^(?P<head>.+/chunk/)(?P<k>\d+)$")
#: the error reply zenoh itself gives a query that outlived its timeout
ZENOH_TIMEOUT_REPLY = "Timeout"
_OVER = object()  # the query is over: no more replies


class _Replies:
    """One query's replies, to wait for with a deadline."""

    __slots__ = ("queue",)

    def __init__(self) -> None:
        self.queue: queue.SimpleQueue = queue.SimpleQueue()

    def handler(self) -> zenoh.handlers.Callback:
        # run on zenoh's own thread (indirect=False): a put is all it does, no thread per query
        return zenoh.handlers.Callback(self.queue.put, lambda: self.queue.put(_OVER), indirect=False)

    def next(self, deadline: float):
        """The next reply, ``_OVER`` when there are no more, None at ``deadline`` (time.monotonic)."""
        try:
            return self.queue.get(timeout=max(deadline - time.monotonic(), 0.0))
        except queue.Empty:
            return None


class ZenohTransport:
    """``download.Transport`` over ``session_of()`` (None while the radio is down)."""

    def __init__(self, name: str, session_of: Callable[[float], zenoh.Session | None], prefix: str,
                 depth: int = 2, why_down: Callable[[], str] = lambda: "no session",
                 client: str | None = None) -> None:
        self.name = name
        self.client = client  # the CAV's id, named in every query (``cav=``; see the module doc)
        self.session_of = session_of
        self.prefix = prefix
        self.depth = int(depth)
        self.why_down = why_down
        self._pending: dict[str, tuple[zenoh.Session, _Replies]] = {}  # key -> (session, its replies)
        self._chunk_counts: dict[str, int] = {}  # "<name>/chunk/" -> chunks the bundle has

    def _issue(self, session: zenoh.Session, key: str, timeout_s: float) -> _Replies:
        replies = _Replies()
        selector = f"{self.prefix}/{key}"
        if self.client:
            selector += (";" if "?" in key else "?") + f"cav={self.client}"
        session.get(selector, replies.handler(), timeout=timeout_s,
                    consolidation=zenoh.ConsolidationMode.NONE)
        return replies

    def chunk_count(self, name: str, count: int) -> None:
        """Bundle ``name`` has ``count`` chunks (its index says so): pipelining stops at the last."""
        self._chunk_counts[f"{name}/chunk/"] = int(count)

    def prefetch(self, key: str, timeout_s: float) -> None:
        """Send the query for ``key`` now (for a chunk, also the ``depth`` after it), for
        ``fetch`` to hand over later; nothing when pipelining is off or the radio is down."""
        if self.depth <= 0:
            return
        session = self.session_of(0.0)
        if session is None:
            return
        m = _CHUNK.match(key)
        try:
            self._hold(session, [key] + ([] if m is None else self._following(m, int(m["k"]))), timeout_s)
        except zenoh.ZError:
            self._pending.clear()

    def _following(self, m: re.Match, k: int) -> list[str]:
        """Keys of the ``depth`` chunks after chunk ``k`` (``m``: a match of a chunk key)."""
        end = min(k + 1 + self.depth, self._chunk_counts.get(m["head"], k + 1 + self.depth))
        return [f"{m['head']}{j}" for j in range(k + 1, end)]

    def _hold(self, session: zenoh.Session, keys: list[str], timeout_s: float) -> None:
        """Send the queries for ``keys`` not in flight yet, for ``fetch`` to hand over."""
        for nxt in keys:
            if nxt not in self._pending:
                # it waits behind up to ``depth`` chunks before the downloader asks for it and its own
                # timeout starts: zenoh must not give up on it first
                self._pending[nxt] = (session, self._issue(session, nxt, timeout_s * (self.depth + 1)))

    def discard(self, prefix: str) -> None:
        """Drop the queries sent ahead for keys under ``prefix`` (their replies are not wanted)."""
        for k in [k for k in self._pending if k.startswith(prefix)]:
            del self._pending[k]

    def fetch(self, key: str, timeout_s: float, max_bytes: int | None = None) -> bytes:
        deadline = time.monotonic() + timeout_s
        session = self.session_of(min(timeout_s, 0.5))
        if session is None:
            self._pending.clear()
            raise TransportError(f"{self.name}: no session ({self.why_down()})", kind="unreachable")
        try:
            held = self._pending.pop(key, None)
            if held is not None and held[0] is session:
                replies = held[1]
            else:
                replies = self._issue(session, key, timeout_s)
            m = _CHUNK.match(key)
            if m and self.depth > 0:
                k = int(m["k"])
                self._hold(session, self._following(m, k), timeout_s)
                for old in [p for p in self._pending if (c := _CHUNK.match(p)) and int(c["k"]) <= k]:
                    del self._pending[old]
        except zenoh.ZError as exc:
            self._pending.clear()
            raise TransportError(f"{self.name}: {exc}", kind="unreachable") from None
        reply = replies.next(deadline)
        if reply is _OVER:
            # zenoh ends a query at once when no queryable matches it: the session has lost its route
            self._pending.clear()
            raise TransportError(f"{self.name}: the query ended without a reply (no store reachable)",
                                 kind="unreachable")
        if reply is not None:
            if reply.ok is not None:
                payload = reply.ok.payload
                if max_bytes is not None and len(payload) > max_bytes:
                    raise TransportError(f"{self.name}: reply of {len(payload)} B to {key[:120]} is over its cap "
                                         f"of {max_bytes} B; not read", kind="oversize")
                return payload.to_bytes()
            why = reply.err.payload.to_string()
            if why != ZENOH_TIMEOUT_REPLY:
                raise TransportError(f"{self.name}: error reply: {why}", kind="remote")
        self._pending.clear()
        raise TransportError(f"{self.name}: no reply within {timeout_s:g} s", kind="timeout")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def plain_config(**kv: str) -> zenoh.Config:
    """A loopback session's config without the run's security: ``listen__endpoints=...`` sets
    ``listen/endpoints``. No scouting, and as every session of a run (bus._config) the replies cross
    the socket, not shared memory: zenoh's segment (/dev/shm/<n>.zenoh) outlived the process that made it."""
    c = zenoh.Config()
    for k, v in kv.items():
        c.insert_json5(k.replace("__", "/"), v)
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", "false")
    return c


def store_answerer(store, prefix: str) -> Callable[[zenoh.Query], None]:
    """A queryable callback that answers ``<prefix>/<path>`` from an ``AgentStore`` as the RSU does,
    a StoreError as an error reply."""
    from testbed.bundles.store import StoreError

    def answer(query: zenoh.Query) -> None:
        try:
            query.reply(query.key_expr, store.answer(str(query.key_expr)[len(prefix) + 1:]))
        except StoreError as e:
            query.reply_err(str(e))

    return answer


def bench_distribution(bundle_dir: str, *, repeat: int = 20, chunk_kib: int = 256, depth: int = 6,
                       advance=None) -> dict:
    """Download one bundle ``repeat`` times per path over a real zenoh session on loopback (no link
    emulation, so the figures are the paths' own cost): TUF (``TufRoot``: four metadata files, then the
    image through python-tuf) and the Ed25519 signed-index path, interleaved (ABBA) so that both see the
    same host. Each download starts from an empty CAV state (the first download of a run). Returns the
    per-path latencies (to the last byte, to loaded, ms), bytes and requests. ``advance(1, step)``
    after each download, ``2 * (repeat + 1)`` in all (``ldt node download-bench``'s progress)."""
    import shutil
    import statistics
    import tempfile
    from pathlib import Path

    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from testbed.bundles.signing import sign_bundle
    from testbed.bundles.store import AgentStore
    from testbed.bundles.tuf_repo import TufKeys, publish_store
    from testbed.nodes.download import Downloader, TufRoot

    src = Path(bundle_dir)
    name = src.name
    out: dict = {"bundle": name, "repeat": repeat, "chunk_kib": chunk_kib, "depth": depth, "paths": {}}
    with tempfile.TemporaryDirectory(prefix="ldt-dist-bench-") as tmp:
        tmp_p = Path(tmp)
        store_dir = tmp_p / "store"
        store_dir.mkdir()
        shutil.copytree(src, store_dir / name)
        op = Ed25519PrivateKey.generate()
        sign_bundle(store_dir / name, op)
        files = publish_store(store_dir, TufKeys.generate(op), chunk_size=chunk_kib * 1024)
        store = AgentStore(store_dir, chunk_size=chunk_kib * 1024)
        prefix = "ldt/bench/agents"
        port = _free_port()

        answer, conf = store_answerer(store, prefix), plain_config

        server = zenoh.open(conf(mode='"peer"', listen__endpoints=f'["tcp/127.0.0.1:{port}"]'))
        try:
            q = server.declare_queryable(prefix + "/**", answer)
            client = zenoh.open(conf(mode='"client"', connect__endpoints=f'["tcp/127.0.0.1:{port}"]'))
            try:
                trusted = {"tuf": TufRoot(files["root.json"], (op.public_key(),)), "signed": op.public_key()}
                rows: dict[str, list] = {"tuf": [], "signed": []}
                for i in range(repeat + 1):  # the first round warms zenoh's route and python's imports
                    for mode in (("tuf", "signed") if i % 2 == 0 else ("signed", "tuf")):
                        tr = ZenohTransport("mmwave", lambda _t: client, prefix, depth=depth)
                        d = tmp_p / f"{mode}-{i}"
                        res = Downloader([tr], trusted[mode], out_dir=d / "agents", state_dir=d / "state",
                                         chunk_timeout_s=5.0).download(name)
                        if not res.ok:
                            raise RuntimeError(f"bench download {mode}: {res.reason}: {res.detail}")
                        if i:
                            rows[mode].append(res)
                        shutil.rmtree(d, ignore_errors=True)
                        if advance is not None:
                            advance(1, f"round {i + 1} of {repeat + 1}" + (" (warm-up)" if not i else ""))
            finally:
                client.close()
            q.undeclare()
        finally:
            server.close()
    for mode, rs in rows.items():
        last = sorted(r.latency_to_last_byte_ms for r in rs)
        loaded = sorted(r.latency_to_loaded_ms for r in rs)
        out["paths"][mode] = {
            "n": len(rs), "bytes": rs[0].bytes_total, "image_bytes": rs[0].image_bytes,
            "requests": len(rs[0].chunk_log),
            "last_byte_p50_ms": statistics.median(last), "last_byte_max_ms": last[-1],
            "loaded_p50_ms": statistics.median(loaded), "loaded_max_ms": loaded[-1],
        }
    return out

