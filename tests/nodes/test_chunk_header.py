"""The chunk replies' header (``store.frame_chunk``, magic ``LDCK``): written by the store, checked
field by field and stripped by the downloader, so that a reply that is not the chunk asked for is
refused by its header (``bad_chunk_header``) before its bytes are hashed, and the hashes (index,
TUF) stay over the chunk's own bytes."""

from __future__ import annotations

import hashlib
import shutil
import struct
from collections.abc import Callable
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from testbed.bundles.signing import sign_bundle
from testbed.bundles.store import (
    CHUNK_HEADER_BYTES,
    CHUNK_MAGIC,
    AgentStore,
    ChunkHeaderError,
    StoreError,
    frame_chunk,
    name_hash,
    unframe_chunk,
)
from testbed.bundles.tuf_repo import TufKeys, publish_store
from testbed.nodes.download import OUTCOMES, REASONS, REFUSALS, Downloader, TransportError, TufRoot

AGENTS = Path(__file__).resolve().parents[2] / "agents"
NAME = "intersection-1-right"
CHUNK = 256 * 1024


def test_the_header_is_the_documented_32_bytes_in_front_of_the_chunk():
    data = bytes(range(256)) * 3
    reply = frame_chunk(NAME, 5, 9, CHUNK, data)
    assert len(reply) == CHUNK_HEADER_BYTES + len(data) == 32 + 768 and reply[32:] == data
    assert reply[:4] == CHUNK_MAGIC == b"LDCK" and reply[4] == 1 and reply[5] == 0
    assert struct.unpack_from("<HIIII", reply, 6) == (32, 5, 9, len(data), CHUNK)
    assert reply[24:32] == hashlib.sha256(NAME.encode()).digest()[:8] == name_hash(NAME)
    assert unframe_chunk(reply, NAME, 5, 9, CHUNK, len(data)) == data


@pytest.mark.parametrize("offset, value, field", [
    (0, b"LDCX", "magic"),
    (4, b"\x02", "version"),
    (5, b"\x01", "flags"),
    (6, struct.pack("<H", 40), "header bytes"),
    (8, struct.pack("<I", 6), "chunk index"),  # another chunk's header
    (12, struct.pack("<I", 10), "chunk count"),
    (16, struct.pack("<I", 767), "payload bytes"),  # declares a length other than the index's
    (20, struct.pack("<I", 2 * CHUNK), "chunk size"),
    (24, name_hash("intersection-2-right"), "bundle name hash"),  # another bundle's chunk
])
def test_every_header_field_is_checked(offset, value, field):
    reply = bytearray(frame_chunk(NAME, 5, 9, CHUNK, b"x" * 768))
    reply[offset:offset + len(value)] = value
    with pytest.raises(ChunkHeaderError, match=f"header's {field} is"):
        unframe_chunk(bytes(reply), NAME, 5, 9, CHUNK, 768)


def test_a_reply_shorter_than_a_header_or_longer_than_declared_is_refused():
    with pytest.raises(ChunkHeaderError, match="shorter than the 32-byte chunk header"):
        unframe_chunk(b"LDCK\x01", NAME, 0, 1, CHUNK, 5)
    with pytest.raises(ChunkHeaderError, match="769 payload bytes after a header that declares 768"):
        unframe_chunk(frame_chunk(NAME, 0, 1, CHUNK, b"x" * 768) + b"y", NAME, 0, 1, CHUNK, 768)
    # a payload cut short keeps its header: the downloader's size check calls it truncated
    assert unframe_chunk(frame_chunk(NAME, 0, 1, CHUNK, b"x" * 768)[:-10], NAME, 0, 1, CHUNK, 768) == b"x" * 758


class Link:
    """The store in process, through ``mutate(key, reply)``: a replier that rewrites chunk replies."""

    name = "mmwave"

    def __init__(self, store: AgentStore, mutate: Callable[[str, bytes], bytes] | None = None) -> None:
        self.store, self.mutate, self.asked = store, mutate, []

    def fetch(self, key: str, timeout_s: float, max_bytes: int | None = None) -> bytes:
        self.asked.append(key)
        try:
            data = self.store.answer(key)
        except StoreError as e:
            raise TransportError(str(e), kind="remote") from None
        if self.mutate is not None:
            data = self.mutate(key, data)
        if max_bytes is not None and len(data) > max_bytes:
            raise TransportError(f"{len(data)} B over {max_bytes}", kind="oversize")
        return data


@pytest.fixture(params=["tuf", "signed"])
def env(tmp_path, request):
    d = tmp_path / "store"
    d.mkdir()
    shutil.copytree(AGENTS / NAME, d / NAME)
    op = Ed25519PrivateKey.generate()
    sign_bundle(d / NAME, op)
    files = publish_store(d, TufKeys.generate(op), chunk_size=CHUNK)
    trusted = TufRoot(files["root.json"], (op.public_key(),)) if request.param == "tuf" else op.public_key()
    store = AgentStore(d, chunk_size=CHUNK)

    def download(mutate=None, **kw):
        link = Link(store, mutate)
        dl = Downloader([link], trusted, out_dir=tmp_path / "cav", state_dir=tmp_path / "state",
                        route=(1, "right"), traffic_side="left", sleep=lambda s: None, **kw)
        return dl.download(NAME), link

    n = store.index(NAME)["chunk_count"]
    assert n >= 5
    return download, store, n


def _chunks(link: Link) -> list[int]:
    return [int(k.rsplit("/", 1)[1]) for k in link.asked if "/chunk/" in k]


def test_the_header_is_stripped_and_counted_as_carried(env):
    download, store, n = env
    res, link = download()
    assert res.ok, res.detail
    assert _chunks(link) == list(range(n)) and res.image_bytes == store.index(NAME)["total_bytes"]
    rows = [r for r in res.chunk_log if r["chunk"] >= 0]
    assert [r["bytes"] for r in rows] == [len(store.answer(f"{NAME}/chunk/{k}")) for k in range(n)]
    assert sum(r["bytes"] for r in rows) == res.image_bytes + n * CHUNK_HEADER_BYTES


def _misroute(k: int, to: int, store: AgentStore) -> Callable[[str, bytes], bytes]:
    """Answer every request for chunk ``k`` with the genuine reply of chunk ``to``."""
    return lambda key, data: store.answer(f"{NAME}/chunk/{to}") if key.endswith(f"/chunk/{k}") else data


def test_another_chunks_reply_is_refused_by_its_header(env):
    """A replier that answers chunk 3 with chunk 2's genuine reply (same length, a valid header):
    refused as ``bad_chunk_header`` naming the index, not a bare hash mismatch. Before the header,
    the same replier was a ``hash_mismatch`` (the bytes did not match chunk 3's sha256)."""
    download, store, n = env
    res, link = download(_misroute(3, 2, store), max_bad_chunk=2)  # the link's two attempts
    assert not res.ok and res.refused and res.reason == "bad_chunk_header" in REFUSALS, (res.reason, res.detail)
    assert "chunk index is 2, expected 3" in res.detail and "chunk 3 of" in res.detail
    assert [r["outcome"] for r in res.chunk_log if r["chunk"] == 3] == ["bad_header"] * 2
    assert max(_chunks(link)) == 3 and res.agent is None  # nothing fetched after the refused chunk
    assert "bad_header" in OUTCOMES and "bad_chunk_header" in REASONS


def test_a_tampered_header_index_is_refused_even_with_the_right_bytes(env):
    """Only the header's index is changed (the chunk bytes are the right ones): still refused."""
    download, store, n = env

    def tamper(key: str, data: bytes) -> bytes:
        if key.endswith("/chunk/1"):
            return data[:8] + struct.pack("<I", 4) + data[12:]
        return data

    res, _ = download(tamper, max_bad_chunk=2)
    assert res.reason == "bad_chunk_header" and "chunk index is 4, expected 1" in res.detail


def test_a_header_declaring_another_length_is_refused(env):
    download, store, n = env

    def tamper(key: str, data: bytes) -> bytes:
        if key.endswith(f"/chunk/{n - 1}"):
            return data[:16] + struct.pack("<I", struct.unpack_from("<I", data, 16)[0] + 1) + data[20:]
        return data

    res, _ = download(tamper, max_bad_chunk=2)
    assert res.reason == "bad_chunk_header" and "payload bytes is" in res.detail


def test_a_header_bad_once_is_fetched_again(env):
    download, store, n = env
    hits: list[str] = []

    def once(key: str, data: bytes) -> bytes:
        if key.endswith("/chunk/2") and not hits:
            hits.append(key)
            return b"LDCX" + data[4:]
        return data

    res, link = download(once)
    assert res.ok and res.retries == 1 and _chunks(link).count(2) == 2
    assert [(r["chunk"], r["outcome"]) for r in res.chunk_log
            if r["chunk"] >= 0 and r["outcome"] != "ok"] == [(2, "bad_header")]
