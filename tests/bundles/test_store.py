"""The RSU's agent store: loading (bad bundles skipped), transfer image and index, answers, select, prefetch, stats."""

from __future__ import annotations

import hashlib
import json
import shutil
import threading
from pathlib import Path

import pytest

from testbed.bundles.manifest import ACTOR_FILE, MANIFEST, check_bundle, manifest_sha256
from testbed.bundles.signing import (
    SIG_FILE,
    generate_key,
    load_private_key,
    sign_bundle,
)
from testbed.bundles.store import (
    CHUNK_HEADER_BYTES,
    CHUNK_MAGIC,
    DEFAULT_CHUNK_SIZE,
    AgentStore,
    StoreError,
    image_order,
    normalize_intersection,
    unframe_chunk,
)
from testbed.errors import UserError

AGENTS = Path(__file__).resolve().parents[2] / "agents"
SHIPPED = ("intersection-1-right", "intersection-2-right")


class Clock:
    def __init__(self) -> None:
        self.ns = 1_000

    def __call__(self) -> int:
        self.ns += 1_000
        return self.ns


def _variant(src: Path, dst: Path, **fields) -> Path:
    """A copy of bundle ``src`` at ``dst`` with manifest fields replaced (rehashed, so it loads)."""
    shutil.copytree(src, dst)
    m = json.loads((dst / MANIFEST).read_text())
    m.update(fields)
    m["manifest_sha256"] = manifest_sha256(m)
    (dst / MANIFEST).write_text(json.dumps(m, indent=2, sort_keys=True))
    (dst / SIG_FILE).unlink(missing_ok=True)
    return dst


@pytest.fixture
def agents_dir(tmp_path) -> Path:
    d = tmp_path / "agents"
    d.mkdir()
    keys = generate_key(tmp_path / "op.key", tmp_path / "op.pub")
    priv = load_private_key(keys.private)
    for name in SHIPPED:
        shutil.copytree(AGENTS / name, d / name)
        sign_bundle(d / name, priv)
    return d


def test_loads_the_shipped_bundles_and_skips_bad_ones(agents_dir, caplog):
    bad = agents_dir / "broken"
    shutil.copytree(agents_dir / SHIPPED[0], bad)
    data = bytearray((bad / ACTOR_FILE).read_bytes())
    data[100] ^= 0xFF
    (bad / ACTOR_FILE).write_bytes(bytes(data))
    shutil.copytree(agents_dir / SHIPPED[0], agents_dir / "bad name")
    shutil.copytree(agents_dir / SHIPPED[0], agents_dir / ".tmp-half-written")
    (agents_dir / "README.md").write_text("not a bundle")
    (agents_dir / "empty").mkdir()
    with caplog.at_level("WARNING"):
        store = AgentStore(agents_dir)
    assert store.names == list(SHIPPED)
    assert set(store.skipped) == {"broken", "bad name", "empty"}
    assert "actor.safetensors" in store.skipped["broken"] and "sha256" in store.skipped["broken"]
    assert "manifest.json: missing" in store.skipped["empty"]
    assert "skipping broken" in caplog.text
    assert store.chunk_size == DEFAULT_CHUNK_SIZE == 256 * 1024
    assert store.manifest(SHIPPED[0])["intersection"] == "intersection-1"


def test_index_and_chunks_rebuild_the_files(agents_dir):
    store = AgentStore(agents_dir, chunk_size=16 * 1024)
    name = SHIPPED[0]
    ix = json.loads(store.answer(f"{name}/index"))
    assert ix == store.index(name)
    src = agents_dir / name
    order = [MANIFEST, SIG_FILE, ACTOR_FILE]
    assert [f["name"] for f in ix["files"]] == order == image_order([ACTOR_FILE, SIG_FILE, MANIFEST])
    image = b"".join((src / n).read_bytes() for n in order)
    assert ix["total_bytes"] == len(image) == sum(f["bytes"] for f in ix["files"])
    assert ix["chunk_size"] == 16 * 1024 and ix["chunk_count"] == -(-len(image) // (16 * 1024)) >= 2
    n = ix["chunk_count"]
    replies = [store.answer(f"{name}/chunk/{k}") for k in range(n)]
    assert all(r[:4] == CHUNK_MAGIC for r in replies)  # each chunk behind its header
    chunks = [unframe_chunk(r, name, k, n, 16 * 1024, len(r) - CHUNK_HEADER_BYTES) for k, r in enumerate(replies)]
    assert all(len(c) == 16 * 1024 for c in chunks[:-1]) and 0 < len(chunks[-1]) <= 16 * 1024
    assert b"".join(chunks) == image
    assert [hashlib.sha256(c).hexdigest() for c in chunks] == ix["chunk_sha256"]
    assert ix["image_sha256"] == hashlib.sha256(image).hexdigest()
    m = check_bundle(src).manifest
    assert (ix["intersection"], ix["direction"], ix["conditions"]) == ("intersection-1", "right", {})
    assert ix["manifest_sha256"] == m["manifest_sha256"] and ix["signed"] is True and len(ix["key_id"]) == 64
    for f in ix["files"]:
        assert image[f["offset"]: f["offset"] + f["bytes"]] == (src / f["name"]).read_bytes()


def test_default_chunk_size_cuts_a_shipped_bundle_by_its_size(agents_dir):
    ix = AgentStore(agents_dir).index(SHIPPED[1])
    image = sum((agents_dir / SHIPPED[1] / n).stat().st_size for n in (MANIFEST, SIG_FILE, ACTOR_FILE))
    assert ix["total_bytes"] == image and ix["chunk_count"] == -(-image // DEFAULT_CHUNK_SIZE) >= 2
    # the manifest and its signature fit the head chunk: a CAV checks them before any weight arrives
    assert ix["files"][0]["bytes"] + ix["files"][1]["bytes"] < ix["chunk_size"]


def test_unsigned_bundle_is_served_and_says_so(agents_dir):
    (agents_dir / SHIPPED[0] / SIG_FILE).unlink()
    ix = AgentStore(agents_dir).index(SHIPPED[0])
    assert ix["signed"] is False and ix["key_id"] is None
    assert [f["name"] for f in ix["files"]] == [MANIFEST, ACTOR_FILE]


@pytest.mark.parametrize("path, match", [
    ("nope/index", "no bundle 'nope'"),
    ("intersection-1-right/chunk/{n}", r"chunks 0..{last}, not {n}"),
    ("intersection-1-right/chunk/-1", "not a decimal integer"),
    ("intersection-1-right/chunk/01", "not a decimal integer"),
    ("intersection-1-right/chunk/", "not a decimal integer"),
    ("intersection-1-right/chunks/0", "bad request path"),
    ("intersection-1-right", "bad request path"),
    ("", "bad request path"),
    ("a/b/c/d", "bad request path"),
])
def test_bad_requests_are_store_errors(agents_dir, path, match):
    store = AgentStore(agents_dir)
    n = store.index(SHIPPED[0])["chunk_count"]  # one past the last chunk, from the bundle's size
    path, match = path.format(n=n), match.format(n=n, last=n - 1)
    with pytest.raises(StoreError, match=match):
        store.answer(path)
    assert isinstance(StoreError("x"), UserError)
    assert store.stats()["bad_requests"] == 1


def test_prefetch_and_on_demand_build_are_stamped(agents_dir):
    clock = Clock()
    store = AgentStore(agents_dir, clock=clock)
    assert store.prepared(SHIPPED[0]) is None and store.stats()["bundles"][SHIPPED[0]]["image_bytes"] is None
    stamps = store.prefetch([SHIPPED[0]])
    t, by = store.prepared(SHIPPED[0])
    assert stamps == {SHIPPED[0]: t} and by == "prefetch"
    assert store.prefetch([SHIPPED[0]]) == stamps  # built once
    store.answer(f"{SHIPPED[1]}/chunk/1")
    t2, by2 = store.prepared(SHIPPED[1])
    assert by2 == "request" and t2 > t
    with pytest.raises(StoreError, match="no bundle"):
        store.prefetch(["unknown"])


def test_stats_count_what_was_served(agents_dir):
    store = AgentStore(agents_dir, chunk_size=64 * 1024)
    name = SHIPPED[0]
    index = store.answer(f"{name}/index")
    c0, c1 = store.answer(f"{name}/chunk/0"), store.answer(f"{name}/chunk/1")
    store.answer(f"{name}/chunk/1")
    s = store.stats()["bundles"][name]
    assert s["index_requests"] == 1 and s["chunks_served"] == 3 and s["chunk_requests"] == {0: 1, 1: 2}
    assert s["bytes_served"] == len(index) + len(c0) + 2 * len(c1) and s["signed"]
    assert store.stats()["bundles"][SHIPPED[1]]["chunks_served"] == 0


def test_select_by_intersection_direction_and_conditions(agents_dir, tmp_path):
    src = agents_dir / SHIPPED[0]
    _variant(src, agents_dir / "i1-right-rain", conditions={"weather": ["rain", "drizzle"]})
    _variant(src, agents_dir / "i1-right-night-clear", conditions={"time_of_day": "night", "weather": "clear"})
    _variant(src, agents_dir / "i1-left", direction="left")
    store = AgentStore(agents_dir)
    assert store.select("intersection-1", "right") == "intersection-1-right"  # general beats specialised when unknown
    assert store.select(1, "right") == store.select("1", "RIGHT") == "intersection-1-right"
    assert store.select(2, "right") == "intersection-2-right"
    assert store.select(1, "left") == "i1-left"
    assert store.select(1, "straight") is None and store.select(3, "right") is None
    assert store.select(1, "right", weather="Rain") == "i1-right-rain"
    assert store.select(1, "right", weather="drizzle", time_of_day="day") == "i1-right-rain"
    assert store.select(1, "right", weather="clear", time_of_day="night") == "i1-right-night-clear"
    assert store.select(1, "right", weather="snow") == "intersection-1-right"  # only the general one matches
    assert store.select(2, "right", weather="rain", time_of_day="night") == "intersection-2-right"
    assert normalize_intersection("Intersection-1") == normalize_intersection(1) == "intersection-1"


def test_a_bundle_changed_after_loading_is_not_served(agents_dir):
    store = AgentStore(agents_dir)
    data = bytearray((agents_dir / SHIPPED[0] / ACTOR_FILE).read_bytes())
    data[7] ^= 1
    (agents_dir / SHIPPED[0] / ACTOR_FILE).write_bytes(bytes(data))
    with pytest.raises(StoreError, match="changed since it was loaded"):
        store.answer(f"{SHIPPED[0]}/index")
    assert store.answer(f"{SHIPPED[1]}/index")


def test_bad_settings_are_user_errors(tmp_path, agents_dir):
    with pytest.raises(UserError, match="no such folder"):
        AgentStore(tmp_path / "nowhere")
    with pytest.raises(UserError, match="chunk_size"):
        AgentStore(agents_dir, chunk_size=10)


def test_concurrent_answers(agents_dir):
    store = AgentStore(agents_dir, chunk_size=4096)
    name = SHIPPED[0]
    n = store.index(name)["chunk_count"]
    errors: list[BaseException] = []
    got: dict[int, bytes] = {}

    def worker(i: int) -> None:
        try:
            for k in range(i, n, 8):
                got[k] = store.answer(f"{name}/chunk/{k}")[CHUNK_HEADER_BYTES:]
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(got) == n
    assert hashlib.sha256(b"".join(got[k] for k in range(n))).hexdigest() == store.index(name)["image_sha256"]
    assert store.stats()["bundles"][name]["chunks_served"] == n
