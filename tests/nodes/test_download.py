"""The CAV's download over fake in-process links: clean run, fail-over, fail-back, outage and resume, refusals.

The links share a fake clock: a delivered reply advances it by the link's RTT
plus bytes * 8 / rate, a timeout by the timeout handed to ``fetch``, so the
latencies and rates below are exact, not wall-clock measurements.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from testbed.bundles.manifest import ACTOR_FILE, MANIFEST, manifest_sha256
from testbed.bundles.signing import (
    SIG_FILE,
    generate_key,
    load_private_key,
    load_public_key,
    sign_bundle,
    sign_manifest,
)
from testbed.bundles.store import CHUNK_HEADER_BYTES, AgentStore, StoreError, frame_chunk
from testbed.bundles.tuf_repo import TufKeys, publish_store
from testbed.errors import UserError
from testbed.nodes.download import (
    CHUNK_LOG_COLUMNS,
    REFUSALS,
    Downloader,
    StoreTransport,
    Transport,
    TransportError,
    TransportTimeout,
    TufRoot,
)
from testbed.rl.bundle import load_bundle

AGENTS = Path(__file__).resolve().parents[2] / "agents"
NAME = "intersection-1-right"
#: the shipped bundle is cut into this many chunks whatever its size, so faults can land mid-download
CHUNKS_PER_BUNDLE = 20


def _folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.iterdir() if p.is_file())


#: the chunk size that cuts the signed bundle (its files plus a signature, under 1 kB) into CHUNKS_PER_BUNDLE
CHUNK = 1024 * math.ceil((_folder_bytes(AGENTS / NAME) + 1024) / CHUNKS_PER_BUNDLE / 1024)
#: the fake links' rates scale with the chunk (against 16 KiB, the chunk of a 0.31 MB bundle), so one chunk
#: takes the same time whatever the bundle's size and the hold-offs and outage windows below keep their meaning
RATE = CHUNK / (16 * 1024)


class Clock:
    def __init__(self) -> None:
        self.ns = 1_700_000_000_000_000_000
        self.sleeps: list[float] = []

    def __call__(self) -> int:
        return self.ns

    def advance(self, s: float) -> None:
        self.ns += int(round(s * 1e9))

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.advance(s)


class FakeLink:
    """A link to ``answer`` (a store's answer function): up, down, dying after n chunks, or blocked in a time window."""

    def __init__(self, name: str, answer: Callable[[str], bytes], clock: Clock, *, rate_mbps: float, rtt_ms: float):
        self.name, self.answer, self.clock = name, answer, clock
        self.rate_mbps, self.rtt_ms = rate_mbps, rtt_ms
        self.down = False
        self.die_after_chunks: int | None = None
        self.blocked: Callable[[int], bool] | None = None
        self.mutate: Callable[[str, bytes], bytes] | None = None
        self.requests: list[str] = []
        self.delivered: list[str] = []

    def fetch(self, key: str, timeout_s: float, max_bytes: int | None = None) -> bytes:
        self.requests.append(key)
        chunks = sum("/chunk/" in k for k in self.delivered)
        dead = self.die_after_chunks is not None and chunks >= self.die_after_chunks
        if self.down or dead or (self.blocked is not None and self.blocked(self.clock.ns)):
            self.clock.advance(timeout_s)
            raise TransportTimeout(f"{self.name}: no reply in {timeout_s} s")
        try:
            data = self.answer(key)
        except StoreError as e:
            self.clock.advance(self.rtt_ms / 1e3)
            raise TransportError(str(e), kind="remote") from None
        if self.mutate is not None:
            data = self.mutate(key, data)
        if max_bytes is not None and len(data) > max_bytes:  # as zenoh's reply: its length is known unread
            self.clock.advance(self.rtt_ms / 1e3)
            raise TransportError(f"{self.name}: {len(data)} B over the cap {max_bytes}", kind="oversize")
        self.clock.advance(self.rtt_ms / 1e3 + len(data) * 8 / (self.rate_mbps * 1e6))
        self.delivered.append(key)
        return data


@pytest.fixture
def env(tmp_path, request):
    """Signed copies of the shipped bundles, a store over them, a fake clock and three links.

    Parametrised (indirect) with "tuf", the store also carries TUF metadata and the downloader trusts its
    root (the distribution of a run); by default it trusts the Ed25519 key (the signed-index path)."""
    mode = getattr(request, "param", "signed")
    d = tmp_path / "agents"
    d.mkdir()
    keys = generate_key(tmp_path / "operator.key", tmp_path / "operator.pub")
    priv = load_private_key(keys.private)
    for name in ("intersection-1-right", "intersection-2-right"):
        shutil.copytree(AGENTS / name, d / name)
        sign_bundle(d / name, priv)
    tuf_keys = TufKeys.generate()
    tuf_files = publish_store(d, tuf_keys, chunk_size=CHUNK) if mode == "tuf" else None
    store = AgentStore(d, chunk_size=CHUNK)
    clock = Clock()
    links = {
        "mmwave": FakeLink("mmwave", store.answer, clock, rate_mbps=1000 * RATE, rtt_ms=1),
        "wifi": FakeLink("wifi", store.answer, clock, rate_mbps=30 * RATE, rtt_ms=4),
        "cellular": FakeLink("cellular", store.answer, clock, rate_mbps=10 * RATE, rtt_ms=30),
    }

    class Env:
        pass

    e = Env()
    e.tmp, e.dir, e.store, e.clock, e.links, e.priv = tmp_path, d, store, clock, links, priv
    e.pub = load_public_key(keys.public)
    e.mode, e.tuf_keys = mode, tuf_keys
    e.trusted = TufRoot(tuf_files["root.json"]) if tuf_files else e.pub
    e.out = tmp_path / "cav"

    def downloader(transports=None, **kw) -> Downloader:
        kw.setdefault("chunk_timeout_s", 0.05)
        kw.setdefault("retry_after_s", 0.5)
        return Downloader(list(links.values()) if transports is None else transports, kw.pop("trusted", e.trusted),
                          out_dir=kw.pop("out_dir", e.out), clock=clock, sleep=clock.sleep, **kw)

    e.downloader = downloader
    e.n = store.index(NAME)["chunk_count"]  # CHUNKS_PER_BUNDLE, from the bundle's size and CHUNK
    assert e.n == math.ceil(store.index(NAME)["total_bytes"] / CHUNK) == CHUNKS_PER_BUNDLE
    return e


def _chunk_requests(env, name=NAME) -> dict[int, int]:
    return env.store.stats()["bundles"][name]["chunk_requests"]


def _assert_refused(env, res, reason: str) -> None:
    assert not res.ok and res.refused and res.reason == reason, (res.reason, res.detail)
    assert res.agent is None and res.path is None and not res.resumable
    assert not (env.out / NAME).exists()
    assert not (env.out / ".partial" / NAME).exists()
    assert not [p for p in env.out.glob(".*tmp*")] if env.out.exists() else True


def test_clean_download_loads_the_same_agent(env):
    res = env.downloader().download(NAME)
    assert res.ok and res.reason is None and res.refused is False, res.detail
    original = load_bundle(AGENTS / NAME)
    obs = np.random.default_rng(3).normal(size=(64, 36)).astype(np.float32)
    np.testing.assert_array_equal(res.agent.act(obs), original.act(obs))
    assert res.path == env.out / NAME and res.agent.path == res.path
    assert sorted(p.name for p in res.path.iterdir()) == [ACTOR_FILE, MANIFEST, SIG_FILE]
    for f in (ACTOR_FILE, MANIFEST, SIG_FILE):
        assert (res.path / f).read_bytes() == (env.dir / NAME / f).read_bytes()
    assert res.agent.tree_sha256 == original.tree_sha256
    ix = env.store.index(NAME)
    index_len = len(env.store.answer(f"{NAME}/index"))
    n = ix["chunk_count"]
    assert n == math.ceil(ix["total_bytes"] / CHUNK) and res.chunk_count == n and res.image_bytes == ix["total_bytes"]
    assert res.bytes_total == index_len + ix["total_bytes"] + n * CHUNK_HEADER_BYTES  # what the link carried
    assert res.bytes_per_transport == {"mmwave": res.bytes_total} and res.chunks_per_transport == {"mmwave": n}
    assert res.retries == res.failovers == res.failbacks == res.refetched_chunks == res.chunks_resumed == 0
    assert res.key_id and _chunk_requests(env) == {k: 1 for k in range(n)}
    # exact timings from the fake mmWave link: n + 1 requests of 1 ms RTT + bytes at 1000 * RATE Mbit/s
    expect_ns = (n + 1) * 1_000_000 + res.bytes_total * 8 / RATE
    assert abs((res.t_last_byte_ns - res.t_request_ns) - expect_ns) <= n + 1  # each advance rounds to 1 ns
    assert res.latency_to_last_byte_ms == pytest.approx(expect_ns / 1e6, abs=1e-4)
    assert res.rate_mbps == pytest.approx(res.bytes_total * 8 / (expect_ns / 1e9) / 1e6, rel=1e-6)
    assert res.latency_to_loaded_ms >= res.latency_to_last_byte_ms and res.t_index_ns > res.t_request_ns
    # the log: the index, then the chunks in order, one row each
    log = res.chunk_log
    assert [r["chunk"] for r in log] == list(range(-1, n)) and all(r["outcome"] == "ok" for r in log)
    assert all(tuple(r) == CHUNK_LOG_COLUMNS for r in log)
    assert sum(r["bytes"] for r in log) == res.bytes_total
    assert not (env.out / ".partial" / NAME).exists()


def test_results_go_to_parquet(env, tmp_path):
    import pandas as pd

    res = env.downloader().download(NAME)
    pd.DataFrame(res.chunk_log, columns=list(CHUNK_LOG_COLUMNS)).to_parquet(tmp_path / "chunks.parquet")
    pd.DataFrame([res.summary()]).to_parquet(tmp_path / "downloads.parquet")
    back = pd.read_parquet(tmp_path / "chunks.parquet")
    assert len(back) == env.n + 1 and set(back["transport"]) == {"mmwave"}
    row = pd.read_parquet(tmp_path / "downloads.parquet").iloc[0]
    assert bool(row["ok"]) and json.loads(row["bytes_per_transport"]) == res.bytes_per_transport


def test_in_process_store_transport(env):
    tr = StoreTransport(env.store, name="mmwave")
    assert isinstance(tr, Transport)
    res = Downloader([tr], env.pub, out_dir=env.out).download("intersection-2-right")
    assert res.ok and res.agent.manifest["intersection"] == "intersection-2"
    assert res.rate_mbps is None or res.rate_mbps > 0
    with pytest.raises(TransportError) as e:
        tr.fetch("nope/index", 1.0)
    assert e.value.kind == "remote"


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_mmwave_dying_mid_download_fails_over_to_wifi(env):
    env.links["mmwave"].die_after_chunks = 5
    res = env.downloader().download(NAME)
    assert res.ok, res.detail
    assert res.chunks_per_transport == {"mmwave": 5, "wifi": env.n - 5}
    assert res.bytes_per_transport["mmwave"] > 0 and res.bytes_per_transport["wifi"] > 0
    assert sum(res.bytes_per_transport.values()) == res.bytes_total
    assert _chunk_requests(env) == {k: 1 for k in range(env.n)}  # the store sent every chunk once
    assert res.refetched_chunks == 1  # only chunk 5, in flight when mmWave died
    assert res.failovers == 1 and res.retries == 2  # two timeouts on mmWave (1 + retries_per_transport)
    failed = [r for r in res.chunk_log if r["outcome"] != "ok" and r["chunk"] >= 0]
    assert [(r["chunk"], r["transport"], r["outcome"]) for r in failed] == [(5, "mmwave", "timeout")] * 2
    # Wi-Fi finished the other 15 chunks (~130 ms) inside mmWave's hold-off (retry_after_s 0.5 s): no probe of mmWave
    assert not [r for r in res.chunk_log if r["transport"] == "mmwave" and r["chunk"] > 5]
    np.testing.assert_array_equal(res.agent.act(np.zeros(36, np.float32)),
                                  load_bundle(AGENTS / NAME).act(np.zeros(36, np.float32)))


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_a_failed_link_is_probed_once_per_hold_off(env):
    env.links["mmwave"].die_after_chunks = 5
    res = env.downloader(retry_after_s=0.02).download(NAME)
    assert res.ok and res.chunks_per_transport == {"mmwave": 5, "wifi": env.n - 5}
    mm = [r for r in res.chunk_log if r["transport"] == "mmwave" and r["outcome"] == "timeout"]
    probes = mm[2:]  # the first two are the chunk in flight (1 + retries_per_transport)
    assert probes and res.retries == len(mm) and res.failovers == 1 + len(probes)
    for a, b in zip(probes, probes[1:]):  # one attempt per probe, at least retry_after_s apart
        assert b["t_request_ns"] - a["t_done_ns"] >= 20_000_000
    assert res.refetched_chunks == 1 + len({r["chunk"] for r in probes})  # each probed chunk then came over Wi-Fi
    assert _chunk_requests(env) == {k: 1 for k in range(env.n)}


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_download_returns_to_mmwave_when_it_comes_back(env):
    t0 = env.clock.ns + (4_000_000 if env.mode == "tuf" else 0)  # after the four metadata requests
    # mmWave blocked (a truck in the way) from 3 ms to 100 ms after the request
    env.links["mmwave"].blocked = lambda now: 3_000_000 <= now - t0 < 100_000_000
    res = env.downloader(retry_after_s=0.02).download(NAME)
    assert res.ok, res.detail
    assert res.failovers >= 1 and res.failbacks >= 1
    assert set(res.chunks_per_transport) == {"mmwave", "wifi"}
    ok = [r["transport"] for r in res.chunk_log if r["outcome"] == "ok" and r["chunk"] >= 0]
    assert ok[0] == "mmwave" and ok[-1] == "mmwave" and "wifi" in ok
    assert _chunk_requests(env) == {k: 1 for k in range(env.n)}


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_total_outage_then_resume_fetches_only_the_missing_chunks(env):
    for link in env.links.values():
        link.die_after_chunks = 0
    env.links["mmwave"].die_after_chunks = 7
    dl = env.downloader()
    first = dl.download(NAME)
    assert not first.ok and first.reason == "incomplete" and first.resumable and not first.refused
    assert first.t_last_byte_ns is not None and first.agent is None and not (env.out / NAME).exists()
    assert dl.held_chunks(NAME) == list(range(7))
    assert (env.out / ".partial" / NAME / "index.json").is_file()
    for link in env.links.values():
        link.die_after_chunks = None
    env.clock.advance(5.0)
    second = dl.download(NAME)
    assert second.ok, second.detail
    assert second.chunks_resumed == 7 and second.chunks_per_transport == {"mmwave": env.n - 7}
    assert second.t_first_request_ns == first.t_request_ns < second.t_request_ns
    assert _chunk_requests(env) == {k: 1 for k in range(env.n)}  # nothing fetched twice over both calls
    assert {r["chunk"] for r in second.chunk_log if r["chunk"] >= 0} == set(range(7, env.n))
    assert second.refetched_chunks == 0
    assert not (env.out / ".partial" / NAME).exists()


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_a_restarted_cav_resumes_from_disk(env):
    env.links["mmwave"].die_after_chunks = 4
    env.links["wifi"].down = env.links["cellular"].down = True
    assert env.downloader().download(NAME).reason == "incomplete"
    env.links["mmwave"].die_after_chunks = None
    env.links["wifi"].down = env.links["cellular"].down = False
    # a fresh Downloader (new process) over the same out_dir; one kept chunk was damaged on disk
    image = env.out / ".partial" / NAME / "image"
    size = json.loads((env.out / ".partial" / NAME / "index.json").read_bytes())["chunk_size"]
    assert image.stat().st_size == 4 * size  # chunks 0-3, each at its offset in one file
    with open(image, "r+b") as f:  # damage chunk 3 in place
        f.seek(3 * size + 10)
        f.write(b"garbage")
    fresh = env.downloader()
    assert fresh.held_chunks(NAME) == [0, 1, 2]
    res = fresh.download(NAME)
    assert res.ok and res.chunks_resumed == 3
    assert _chunk_requests(env) == {**{k: 1 for k in range(env.n)}, 3: 2}


def test_outage_wait_rides_out_a_short_total_outage(env):
    t0 = env.clock.ns
    for link in env.links.values():
        link.blocked = lambda now: 2_000_000 <= now - t0 < 3_000_000_000  # every link down for ~3 s
    res = env.downloader(outage_wait_s=10.0, retry_after_s=0.5).download(NAME)
    assert res.ok, res.detail
    assert env.clock.sleeps and sum(env.clock.sleeps) < 10.0
    assert _chunk_requests(env) == {k: 1 for k in range(env.n)}
    assert res.latency_to_last_byte_ms > 2900
    # and a wait shorter than the outage gives up, resumable
    env2_t0 = env.clock.ns
    for link in env.links.values():
        link.blocked = lambda now: now - env2_t0 >= 1_000_000
    short = env.downloader(outage_wait_s=1.0, out_dir=env.tmp / "cav2").download("intersection-2-right")
    assert short.reason == "incomplete" and short.resumable


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_a_changed_bundle_starts_over(env):
    env.links["mmwave"].die_after_chunks = 6
    env.links["wifi"].down = env.links["cellular"].down = True
    dl = env.downloader()
    assert dl.download(NAME).reason == "incomplete" and len(dl.held_chunks(NAME)) == 6
    if env.mode == "tuf":  # the operator republished with another chunk size
        publish_store(env.dir, env.tuf_keys, chunk_size=2 * CHUNK, version=2)
    store2 = AgentStore(env.dir, chunk_size=2 * CHUNK)  # the RSU restarted with another chunk size
    links = [FakeLink("mmwave", store2.answer, env.clock, rate_mbps=1000 * RATE, rtt_ms=1)]
    res = env.downloader(links).download(NAME)
    assert res.ok and res.chunks_resumed == 0 and res.chunk_count == math.ceil(env.n / 2)


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_a_corrupted_chunk_is_fetched_again(env):
    hits = []

    def flip_once(key, data):
        if key.endswith("/chunk/9") and not hits:
            hits.append(key)
            return data[:100] + bytes([data[100] ^ 0x40]) + data[101:]
        return data

    env.links["mmwave"].mutate = flip_once
    res = env.downloader().download(NAME)
    assert res.ok and res.retries == 1 and res.refetched_chunks == 1 and res.failovers == 0
    bad = [r for r in res.chunk_log if r["outcome"] != "ok" and r["chunk"] >= 0]
    assert [(r["chunk"], r["transport"], r["outcome"], r["attempt"]) for r in bad] == [(9, "mmwave", "bad_hash", 1)]
    assert res.chunks_per_transport == {"mmwave": env.n}


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_a_link_that_keeps_corrupting_is_failed_over(env):
    env.links["mmwave"].mutate = lambda key, data: data[:-1] + bytes([data[-1] ^ 1]) if "/chunk/12" in key else data
    res = env.downloader(max_bad_chunk=3).download(NAME)
    assert res.ok and res.failovers == 1 and res.chunks_per_transport["wifi"] >= 1


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_the_same_chunk_bad_everywhere_is_refused(env):
    for link in env.links.values():
        link.mutate = lambda key, data: data[:-1] + bytes([data[-1] ^ 1]) if "/chunk/12" in key else data
    res = env.downloader(max_bad_chunk=3).download(NAME)
    _assert_refused(env, res, "hash_mismatch")
    assert "chunk 12" in res.detail and res.retries == 3
    assert 13 not in _chunk_requests(env)


def test_a_short_last_chunk_is_refused_as_truncated(env):
    for link in env.links.values():
        link.mutate = lambda key, data: data[:-10] if key.endswith(f"/chunk/{env.n - 1}") else data
    res = env.downloader().download(NAME)
    _assert_refused(env, res, "truncated")


def test_unsigned_bundle_is_refused_before_any_chunk(env):
    (env.dir / NAME / SIG_FILE).unlink()
    store = AgentStore(env.dir, chunk_size=CHUNK)
    link = FakeLink("mmwave", store.answer, env.clock, rate_mbps=1000 * RATE, rtt_ms=1)
    res = env.downloader([link]).download(NAME)
    _assert_refused(env, res, "unsigned")
    assert store.stats()["bundles"][NAME]["chunks_served"] == 0 and link.requests == [f"{NAME}/index"]


def test_wrong_key_is_refused_after_the_head_chunk_only(env):
    res = env.downloader(trusted=Ed25519PrivateKey.generate().public_key()).download(NAME)
    _assert_refused(env, res, "wrong_key")
    assert "signed by key" in res.detail
    assert _chunk_requests(env) == {0: 1}  # manifest + signature are in chunk 0; no weights fetched


def test_trusting_several_keys(env):
    res = env.downloader(trusted=[Ed25519PrivateKey.generate().public_key(), env.pub]).download(NAME)
    assert res.ok


def test_tampered_manifest_is_refused_bad_signature(env):
    m = json.loads((env.dir / NAME / MANIFEST).read_text())
    m["intersection"] = "intersection-2"  # consistently rehashed: only the signature can catch it
    m["manifest_sha256"] = manifest_sha256(m)
    (env.dir / NAME / MANIFEST).write_text(json.dumps(m, indent=2, sort_keys=True))
    store = AgentStore(env.dir, chunk_size=CHUNK)
    assert NAME in store.names
    link = FakeLink("mmwave", store.answer, env.clock, rate_mbps=1000 * RATE, rtt_ms=1)
    res = env.downloader([link]).download(NAME)
    _assert_refused(env, res, "bad_signature")
    assert store.stats()["bundles"][NAME]["chunk_requests"] == {0: 1}


def test_malformed_signature_is_refused(env):
    (env.dir / NAME / SIG_FILE).write_text('{"format": "ldt-manifest-signature", "version": 1}')
    store = AgentStore(env.dir, chunk_size=CHUNK)
    res = env.downloader([FakeLink("mmwave", store.answer, env.clock, rate_mbps=1000 * RATE, rtt_ms=1)]).download(NAME)
    _assert_refused(env, res, "malformed_signature")


# ---------------------------------------------------------------- a lying RSU: crafted images and indexes


def _crafted(files: list[tuple[str, bytes]], chunk: int = CHUNK, **index_edits) -> Callable[[str], bytes]:
    """A store answer function serving an arbitrary image, with an index made consistent with it."""
    image = b"".join(b for _, b in files)
    m = json.loads(files[0][1])
    entries, pos = [], 0
    for n, b in files:
        entries.append({"name": n, "offset": pos, "bytes": len(b)})
        pos += len(b)
    count = math.ceil(len(image) / chunk)
    ix = {"format": "ldt-agent-transfer-index", "version": 1, "name": NAME, "files": entries, "signed": True,
          "key_id": None, "total_bytes": len(image), "chunk_size": chunk, "chunk_count": count,
          "chunk_sha256": [hashlib.sha256(image[k * chunk:(k + 1) * chunk]).hexdigest() for k in range(count)],
          "image_sha256": hashlib.sha256(image).hexdigest(), "manifest_sha256": m.get("manifest_sha256"),
          "intersection": m.get("intersection"), "direction": m.get("direction"), "conditions": {}}
    ix.update(index_edits)
    index = json.dumps(ix).encode()

    def answer(path: str) -> bytes:
        name, _, rest = path.partition("/")
        if name != NAME:
            raise StoreError(f"no bundle {name!r}")
        if rest == "index":
            return index
        k = int(rest.split("/")[1])
        return frame_chunk(NAME, k, count, chunk, image[k * chunk:(k + 1) * chunk])  # as the store frames it

    return answer


def _files(env) -> list[tuple[str, bytes]]:
    src = env.dir / NAME
    return [(n, (src / n).read_bytes()) for n in (MANIFEST, SIG_FILE, ACTOR_FILE)]


def _serve(env, answer) -> Downloader:
    return env.downloader([FakeLink("mmwave", answer, env.clock, rate_mbps=1000 * RATE, rtt_ms=1)])


def test_crafted_image_of_the_genuine_files_loads(env):
    assert _serve(env, _crafted(_files(env))).download(NAME).ok


def test_tampered_weights_with_a_matching_index_are_refused(env):
    files = _files(env)
    actor = bytearray(files[2][1])
    actor[-20] ^= 0x10
    files[2] = (ACTOR_FILE, bytes(actor))
    res = _serve(env, _crafted(files)).download(NAME)
    _assert_refused(env, res, "hash_mismatch")
    assert ACTOR_FILE in res.detail


def test_tampered_weights_behind_a_genuine_index_are_refused(env):
    for link in env.links.values():
        link.mutate = lambda key, data: (data[:50] + bytes([data[50] ^ 1]) + data[51:] if key.endswith("/chunk/7")
                                         else data)
    _assert_refused(env, env.downloader().download(NAME), "hash_mismatch")


def test_truncated_image_with_a_matching_index_is_refused(env):
    files = _files(env)
    files[2] = (ACTOR_FILE, files[2][1][:-4096])
    res = _serve(env, _crafted(files)).download(NAME)
    _assert_refused(env, res, "truncated")
    assert ACTOR_FILE in res.detail


@pytest.mark.parametrize("edit", [
    {"intersection": "intersection-2"},
    {"direction": "left"},
    {"manifest_sha256": "0" * 64},
    {"chunk_count": 3},
    {"name": "other"},
    {"chunk_sha256": ["zz"]},
    {"format": "something-else"},
])
def test_an_index_inconsistent_with_itself_or_the_manifest_is_refused(env, edit):
    res = _serve(env, _crafted(_files(env), **edit)).download(NAME)
    _assert_refused(env, res, "index_inconsistent")


def test_an_image_not_matching_the_index_hash_is_refused(env):
    res = _serve(env, _crafted(_files(env), image_sha256="ab" * 32)).download(NAME)
    _assert_refused(env, res, "hash_mismatch")
    assert "image_sha256" in res.detail


def test_an_extra_file_in_the_image_is_refused(env):
    files = _files(env) + [("notes.txt", b"hello")]
    _assert_refused(env, _serve(env, _crafted(files)).download(NAME), "index_inconsistent")


def test_a_signed_but_unloadable_bundle_is_refused(env):
    files = _files(env)
    m = json.loads(files[0][1])
    m["format_version"] = 99
    m["manifest_sha256"] = manifest_sha256(m)
    manifest = json.dumps(m).encode()
    files[0] = (MANIFEST, manifest)
    files[1] = (SIG_FILE, sign_manifest(manifest, env.priv))  # the operator signed a bad bundle
    res = _serve(env, _crafted(files)).download(NAME)
    _assert_refused(env, res, "load_failed")
    assert "format_version" in res.detail


def test_unknown_bundle_is_unavailable_not_refused(env):
    res = env.downloader().download("no-such-agent")
    assert not res.ok and res.reason == "unavailable" and res.resumable and not res.refused
    assert "no bundle 'no-such-agent'" in res.detail
    assert [r["outcome"] for r in res.chunk_log] == ["remote"] * 3  # one definite answer per link, no retries
    bad = env.downloader().download("../etc")  # a row, not an exception (it killed the CAV's download thread)
    assert not bad.ok and bad.refused and bad.reason == "bad_name" and not bad.chunk_log


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_a_new_download_replaces_an_old_one(env):
    dl = env.downloader()
    assert dl.download(NAME).ok
    (env.out / NAME / "stale").write_text("x")
    res = dl.download(NAME)
    assert res.ok and not (env.out / NAME / "stale").exists()
    assert sorted(p.name for p in env.out.iterdir() if p.name != ".tuf-state") == [NAME]


def test_per_transport_timeouts_and_settings(env):
    with pytest.raises(UserError, match="no value for transport"):
        env.downloader(chunk_timeout_s={"mmwave": 0.01})
    with pytest.raises(UserError, match="unique"):
        env.downloader([env.links["wifi"], env.links["wifi"]])
    with pytest.raises(UserError, match="at least one transport"):
        env.downloader([])
    env.links["mmwave"].down = True
    res = env.downloader(chunk_timeout_s={"mmwave": 0.01, "wifi": 0.2, "cellular": 0.5}).download(NAME)
    assert res.ok and res.chunks_per_transport == {"wifi": env.n}
    timeouts = [r for r in res.chunk_log if r["outcome"] == "timeout"]
    assert timeouts and all(r["t_done_ns"] - r["t_request_ns"] == 10_000_000 for r in timeouts)
    assert set(REFUSALS) >= {"unsigned", "wrong_key", "bad_signature", "hash_mismatch", "truncated"}


def test_a_fresh_download_lets_its_first_transport_prefetch_and_a_resumed_one_does_not(env):
    """The index query and then chunk 0's go out before the downloader waits for the index
    (ZenohTransport.prefetch); the chunks are still checked against the signed index."""
    calls: list[tuple[str, str]] = []
    for link in env.links.values():
        link.prefetch = lambda key, timeout_s, name=link.name: calls.append((name, key))
    env.links["mmwave"].die_after_chunks = 7
    for name in ("wifi", "cellular"):
        env.links[name].die_after_chunks = 0
    dl = env.downloader()
    first = dl.download(NAME)
    assert not first.ok and first.resumable
    assert calls == [("mmwave", f"{NAME}/index"), ("mmwave", f"{NAME}/chunk/0")]
    for link in env.links.values():
        link.die_after_chunks = None
    calls.clear()
    env.clock.advance(5.0)
    assert dl.download(NAME).ok
    assert calls == []  # it holds chunks 0-6 already: nothing asked for ahead of time


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_every_transport_hears_the_chunk_count_from_the_index(env):
    """A pipelining transport stops its speculative queries at the last chunk (ZenohTransport.chunk_count)."""
    heard: list[tuple[str, str, int]] = []
    for link in env.links.values():
        link.chunk_count = lambda name, count, link_name=link.name: heard.append((link_name, name, count))
    res = env.downloader().download(NAME)
    assert res.ok
    assert sorted(heard) == sorted((n, NAME, res.chunk_count) for n in env.links)


def test_warm_up_runs_the_tuf_path_offline(tmp_path, monkeypatch):
    """The CAV process's warm-up: a whole metadata refresh against a throwaway repository, nothing left."""
    from testbed.nodes.download import warm_up

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)
    assert warm_up() > 0
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("env", ["tuf"], indirect=True)
def test_the_tuf_image_stays_in_memory(env, monkeypatch):
    """Metadata and image are read through python-tuf's fetcher with its length cap, but not through its
    temporary file (``download_file`` wrote every chunk to a file and read the image back: 2 x the
    bundle copied on the download thread between chunks)."""
    import tempfile

    def no_file(*a, **k):
        raise AssertionError("the image went through a temporary file")

    monkeypatch.setattr(tempfile, "TemporaryFile", no_file)
    res = env.downloader().download(NAME)
    assert res.ok, (res.reason, res.detail)
    assert load_bundle(res.path).manifest == load_bundle(AGENTS / NAME).manifest


@pytest.mark.parametrize("env", ["tuf"], indirect=True)
def test_the_tuf_image_read_stops_at_the_targets_length(env):
    """The fetcher's read keeps python-tuf's length cap: a store whose image is longer than the signed
    target's length is refused as oversize, not read to its end (here: one chunk too many)."""
    from tuf.api import exceptions as tuf_errors

    from testbed.nodes.download import TufFetcher

    class Fetcher(TufFetcher):
        def __init__(self):
            pass

        def _fetch(self, url):
            yield from (b"x" * 100, b"y" * 100, b"z" * 100)

    assert Fetcher().download_bytes("targets/x/image", 300) == b"x" * 100 + b"y" * 100 + b"z" * 100
    with pytest.raises(tuf_errors.DownloadLengthMismatchError):
        Fetcher().download_bytes("targets/x/image", 250)


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_the_partial_image_is_opened_once_per_call(env, monkeypatch):
    """Each verified chunk is one ``pwrite`` into the partial's image, through one descriptor per call
    (not an open and close per chunk), closed when the call ends, also when it ends incomplete."""
    import os

    opened, closed = [], []
    real_open, real_close = os.open, os.close

    def counting_open(path, *a, **k):
        fd = real_open(path, *a, **k)
        if str(path).endswith("/image"):
            opened.append(fd)
        return fd

    def counting_close(fd):
        if fd in opened:
            closed.append(fd)
        return real_close(fd)

    monkeypatch.setattr(os, "open", counting_open)
    monkeypatch.setattr(os, "close", counting_close)
    env.links["mmwave"].die_after_chunks = 5
    env.links["wifi"].down = env.links["cellular"].down = True
    dl = env.downloader()
    first = dl.download(NAME)
    assert first.reason == "incomplete" and dl.held_chunks(NAME) == list(range(5))
    assert len(opened) == 1 and closed == opened
    env.links["mmwave"].die_after_chunks = None
    opened.clear(), closed.clear()
    assert dl.download(NAME).ok
    assert len(opened) == 1 and closed == opened


@pytest.mark.parametrize("env", ["signed", "tuf"], indirect=True)
def test_a_download_splits_its_time_into_waits_and_its_own_work(env):
    """``wait_ns``: the time inside ``Transport.fetch`` (on the fake clock, every reply's RTT and bytes);
    ``work_ms``: the rest of the way to the last byte, the downloader's own (nothing on a fake clock)."""
    res = env.downloader().download(NAME)
    assert res.ok
    waited = sum(r["t_done_ns"] - r["t_request_ns"] for r in res.chunk_log)
    assert res.wait_ns == waited > 0
    assert res.work_ms == pytest.approx(res.latency_to_last_byte_ms - waited / 1e6)
    assert res.work_ms == pytest.approx(0.0, abs=1e-6)
