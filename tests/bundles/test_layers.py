"""testbed.bundles sits below rl and nodes: importing it pulls in neither, nor torch.

Run in a fresh interpreter: the test process itself has torch and both
packages loaded already, so only a subprocess can tell what an import pulls in.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

FORBIDDEN = ("torch", "testbed.rl", "testbed.nodes", "testbed.kpi", "testbed.drive")


@pytest.mark.parametrize("module", ["testbed.bundles", "testbed.bundles.manifest", "testbed.bundles.signing",
                                    "testbed.bundles.store", "testbed.bundles.tuf_repo"])
def test_importing_bundles_loads_no_torch_rl_or_nodes(module):
    code = (
        f"import sys, {module}\n"
        f"bad = sorted(m for m in sys.modules if any(m == f or m.startswith(f + '.') for f in {FORBIDDEN!r}))\n"
        "print(' '.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"import {module} loaded {out.stdout.strip()}"


def test_the_store_serves_a_bundle_without_torch(tmp_path):
    """Not only the import: loading a store and answering an index and a chunk stay torch-free."""
    agents = Path(__file__).resolve().parents[2] / "agents"
    code = (
        "import sys\n"
        "from testbed.bundles.store import AgentStore\n"
        f"s = AgentStore({str(agents)!r})\n"
        "assert s.names and not s.skipped, s.skipped\n"
        "name = s.names[0]\n"
        "s.answer(name + '/index'); s.answer(name + '/chunk/0')\n"
        "print(' '.join(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
