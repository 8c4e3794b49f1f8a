"""A CAV takes the agent of its own route (intersection, movement, approach) and refuses another's.

Before, the signed TUF metadata and the downloader's route check named intersection and movement
only, so an agent selected and evaluated on the east approach's right turn was taken by a CAV on the
south approach's. Now a bundle may name its approach (``manifest.approach``, written by training
with ``--route``); the CAV's choice skips one of another approach of its twin and prefers one of its
own over one that names none, and an agent of another approach or movement, forced by name (the
scenario's ``agent:``, or a hijacked reply), is ``wrong_target`` before any chunk. Set-up as in
``tests/security/test_agent_side.py``: the operator's store on TUF, an in-process link, a fake clock.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from testbed.bundles.manifest import MANIFEST, SIGNATURE, manifest_sha256
from testbed.bundles.store import AgentStore, choose_target
from testbed.bundles.tuf_repo import TufKeys, publish_store
from testbed.nodes.download import Downloader, StoreTransport, TufRoot

AGENTS = Path(__file__).resolve().parents[2] / "agents"
CHUNK = 1024 * 1024


class Clock:
    def __init__(self) -> None:
        self.ns = 1_700_000_000_000_000_000

    def __call__(self) -> int:
        return self.ns

    def advance(self, s: float) -> None:
        self.ns += int(round(s * 1e9))


class Counting(StoreTransport):
    def __init__(self, store: AgentStore) -> None:
        super().__init__(store, name="mmwave")
        self.requests: list[str] = []

    def fetch(self, key: str, timeout_s: float, max_bytes: int | None = None) -> bytes:
        self.requests.append(key)
        return super().fetch(key, timeout_s, max_bytes)


def _bundle(dst: Path, **fields) -> None:
    shutil.copytree(AGENTS / "intersection-1-right", dst)
    m = json.loads((dst / MANIFEST).read_text())
    m.update(fields)
    m["manifest_sha256"] = manifest_sha256(m)
    (dst / MANIFEST).write_text(json.dumps(m, indent=2, sort_keys=True))
    (dst / SIGNATURE).unlink(missing_ok=True)


OFFERED = {"a-south": {"approach": "S2C", "route": "S2C-right"},
           "b-east": {"approach": "E2C", "route": "E2C-right"},
           "c-any": {},  # made before bundles named an approach
           "d-south-left": {"approach": "S2C", "route": "S2C-left", "direction": "left"}}


def _cav(tmp_path: Path, route: tuple, offered: dict[str, dict]) -> tuple[Downloader, Counting]:
    d = tmp_path / "store"
    for name, fields in offered.items():
        _bundle(d / name, **fields)
    operator = Ed25519PrivateKey.generate()
    v1 = publish_store(d, TufKeys.generate(operator), chunk_size=CHUNK)
    link = Counting(AgentStore(d, chunk_size=CHUNK))
    clock = Clock()
    dl = Downloader([link], TufRoot(v1["root.json"], (operator.public_key(),)), out_dir=tmp_path / "cav-agents",
                    state_dir=tmp_path / "cav-state", route=route, traffic_side="left", clock=clock,
                    sleep=clock.advance, chunk_timeout_s=1.0)
    return dl, link


def test_the_cav_chooses_the_agent_of_its_approach(tmp_path):
    dl, _ = _cav(tmp_path, (1, "right", "E2C"), OFFERED)
    sel = dl.select()
    assert sel.ok and sel.name == "b-east", (sel.reason, sel.detail)
    res = dl.download(sel.name)
    assert res.ok and res.agent.manifest["route"] == "E2C-right"


def test_an_approach_without_its_own_agent_takes_a_general_one_never_another_approachs(tmp_path):
    dl, _ = _cav(tmp_path, (1, "right", "N2C"), OFFERED)
    sel = dl.select()
    assert sel.ok and sel.name == "c-any", (sel.reason, sel.detail)


def test_an_agent_of_another_approach_or_movement_forced_by_name_is_refused_before_any_chunk(tmp_path):
    dl, link = _cav(tmp_path, (1, "right", "E2C"), OFFERED)
    for name, says in (("a-south", "from S2C, this CAV drives intersection-1 right from E2C"),
                       ("d-south-left", "signed for intersection-1 left")):
        res = dl.download(name)
        row = res.summary()
        assert row["ok"] is False and row["reason"] == "wrong_target" and row["refused"] is True, row
        assert says in row["detail"], row["detail"]
        assert not (tmp_path / "cav-agents" / name).exists()
    assert [k for k in link.requests if "/chunk/" in k or k.endswith("/image")] == []


def test_the_stores_rule_is_the_same():
    offered = {n: {"intersection": "intersection-1", "direction": f.get("direction", "right"), "conditions": {},
                   **f} for n, f in OFFERED.items()}
    assert choose_target(offered, (1, "right", "S2C")) == "a-south"
    assert choose_target(offered, (1, "right")) in {"a-south", "b-east", "c-any"}  # no approach: any of them
    assert choose_target(offered, (2, "right", "S2C")) is None  # another twin's agents are not its own
