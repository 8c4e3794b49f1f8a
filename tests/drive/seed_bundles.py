"""Test helper: copies of the shipped #1 agent bundle as other training seeds (a seed set)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from testbed.bundles.manifest import manifest_sha256
from testbed.config import REPO_ROOT

SHIPPED = REPO_ROOT / "agents" / "intersection-1-right"


def seed_bundle(dst: Path, seed: int, **fields) -> Path:
    """A copy of the shipped #1 bundle as training seed ``seed`` (manifest fields set, its sha256 redone).
    The weights are the shipped ones: every copy drives alike, which the tests use."""
    shutil.copytree(SHIPPED, dst)
    m = json.loads((dst / "manifest.json").read_text())
    m.update(seed=seed, **fields)
    m["manifest_sha256"] = manifest_sha256(m)
    (dst / "manifest.json").write_text(json.dumps(m, indent=2, sort_keys=True))
    return dst
