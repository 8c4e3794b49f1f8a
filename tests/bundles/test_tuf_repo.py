"""The operator's TUF repository writer: what the metadata holds, who signs it, where it is served."""

from __future__ import annotations

import json
import shutil
from datetime import UTC, datetime
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from securesystemslib.signer import SSlibKey
from tuf.api.metadata import Metadata, Root, Targets

from testbed.bundles.manifest import sha256_hex
from testbed.bundles.store import AgentStore
from testbed.bundles.tuf_repo import Expiry, TufKeys, custom_of, describe, publish_store, target_path
from testbed.errors import UserError

AGENTS = Path(__file__).resolve().parents[2] / "agents"
NAME = "intersection-1-right"


@pytest.fixture
def store_dir(tmp_path):
    d = tmp_path / "store"
    d.mkdir()
    shutil.copytree(AGENTS / NAME, d / NAME)
    return d


def test_targets_carry_length_hash_and_the_signed_chunk_index(store_dir):
    files = publish_store(store_dir, TufKeys.generate(), chunk_size=16 * 1024, version=3, versions={NAME: 7})
    store = AgentStore(store_dir, chunk_size=16 * 1024)
    assert store.names == [NAME] and not store.skipped  # tuf/ is no bundle
    targets = Metadata[Targets].from_bytes(files["targets.json"]).signed
    info = targets.targets[target_path(NAME)]
    image = store.image(NAME)
    assert info.length == len(image) and info.hashes == {"sha256": sha256_hex(image)}
    custom = custom_of(info)
    ix = store.index(NAME)
    assert custom["chunk_sha256"] == ix["chunk_sha256"] and custom["files"] == ix["files"]
    assert custom["intersection"] == "intersection-1" and custom["direction"] == "right"
    assert custom["agent_version"] == 7
    assert {k: v["version"] for k, v in describe(files).items()} == {
        "root.json": 1, "targets.json": 3, "snapshot.json": 3, "timestamp.json": 3}
    for f, data in files.items():
        assert (store_dir / "tuf" / f).read_bytes() == data == store.answer(f"tuf/{f}")


def test_the_operator_key_signs_every_role_and_expiries_are_per_role(store_dir):
    op = Ed25519PrivateKey.generate()
    now = datetime(2026, 1, 1, tzinfo=UTC)
    files = publish_store(store_dir, TufKeys.generate(op), chunk_size=16 * 1024, now=now,
                          expiry=Expiry(timestamp_s=60, snapshot_s=120, targets_s=3600, root_s=86400))
    root = Metadata[Root].from_bytes(files["root.json"])
    kid = SSlibKey.from_crypto(op.public_key()).keyid
    assert all(root.signed.roles[r].keyids == [kid] for r in ("root", "targets", "snapshot", "timestamp"))
    fresh = Metadata[Root].from_bytes(publish_store(store_dir, TufKeys.generate(), chunk_size=16 * 1024)["root.json"])
    assert len({k for r in fresh.signed.roles.values() for k in r.keyids}) == 4  # no operator key: four fresh
    root.signed.verify_delegate("root", root.signed_bytes, root.signatures)  # self-signed
    assert not root.signed.consistent_snapshot
    exp = {f: json.loads(files[f])["signed"]["expires"] for f in ("timestamp.json", "snapshot.json",
                                                                   "targets.json", "root.json")}
    assert exp == {"timestamp.json": "2026-01-01T00:01:00Z", "snapshot.json": "2026-01-01T00:02:00Z",
                   "targets.json": "2026-01-01T01:00:00Z", "root.json": "2026-01-02T00:00:00Z"}
    assert files["1.root.json"] == files["root.json"]


def test_bad_settings_are_refused(store_dir):
    with pytest.raises(UserError, match="timestamp_s"):
        Expiry(timestamp_s=0)
    with pytest.raises(UserError, match="versions start at 1"):
        publish_store(store_dir, TufKeys.generate(), chunk_size=16 * 1024, version=0)
