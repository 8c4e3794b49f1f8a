"""How ``ldt run`` starts its nodes: every process at once, each told ``start`` once what it connects
to is ready; a node that fails while the others load fails the run at once, naming it; a stop while
they load leaves nothing. And run.json says the scenario the run ran (issue 22: ``--duration``).

The orchestrator is the real one (``run_scenario``: plan, staging, secrets, the children's pipes,
the stop); the node processes are stand-ins (``tests/nodes/fake_node.py``) that load nothing, so
each run takes a second or two. The real nodes' side of the gate (``NodeContext.wait_start``) is the
last test, on a real cloud node.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from testbed.nodes import bus, orchestrator, pki
from testbed.nodes.orchestrator import START_STAGES, make_plan, run_scenario, scenario_as_run
from testbed.nodes.runtime import START_GATE_ENV
from testbed.runs.scenario import parse_scenario

HERE = Path(__file__).parent
#: a run's processes: one world, the links, the cloud, one RSU, two CAV processes
NODES = {"world-rsu-1": "world", "links": "links", "cloud": "cloud", "rsu-1": "rsu", "cav-1": "cav", "cav-2": "cav"}


def _scenario(agents: Path, **keys):
    return parse_scenario({
        "name": "start", "seed": 1, "duration_s": 25.0, "warmup_s": 1.0,
        "rsus": [{"id": "rsu-1", "intersection": 1, "density": "low", "agents": str(agents)}],
        "cavs": [{"id": "cav-1", "rsu": "rsu-1"}, {"id": "cav-2", "rsu": "rsu-1"}], **keys}, source="test.yaml")


@pytest.fixture
def fake_run(tmp_path, monkeypatch):
    """``run(**behaviour)``: a run of stand-in nodes; returns (RunResult, run.json, the event lines)."""
    log = tmp_path / "events.txt"
    log.touch()
    (tmp_path / "agents").mkdir()
    monkeypatch.setenv(pki.SECRETS_BASE_ENV, str(tmp_path / "secrets"))
    monkeypatch.setattr(orchestrator, "node_argv", lambda role, node_id, plan_path, extra=():
                        [sys.executable, str(HERE / "fake_node.py"), role, node_id, str(log), str(plan_path)])

    def run(cancel: threading.Event | None = None, scenario: dict | None = None, keys: dict | None = None,
            **how) -> tuple:
        """``scenario``: fields replaced on the parsed scenario (as ``--duration`` does); ``keys``:
        scenario keys; ``how``: what each stand-in node does (tests/nodes/fake_node.py)."""
        monkeypatch.setenv("LDT_FAKE_NODES", json.dumps(how))
        scn = dataclasses.replace(_scenario(tmp_path / "agents", **(keys or {})), **(scenario or {}))
        result = run_scenario(scn, tmp_path / "run", progress=False, cancel=cancel)
        meta = json.loads((tmp_path / "run" / "run.json").read_text())
        return result, meta, log.read_text().splitlines()

    return run


def test_every_node_loads_at_once_and_starts_once_what_it_connects_to_is_ready(fake_run, tmp_path):
    """The world is ready only once all six processes have loaded: started one after another (each
    once the previous was ready, the old order) it never was. Each stage's ``start`` comes after the
    ``ready`` of every node of the stages before it."""
    result, meta, lines = fake_run(**{"world-rsu-1": {"ready_when_loaded": len(NODES)}})
    assert result.status == "completed", result.error
    assert {line.split()[0] for line in lines if line.endswith(" loaded")} == set(NODES)
    stage = {node: next(k for k, roles in enumerate(START_STAGES) if role in roles) for node, role in NODES.items()}
    for node in NODES:
        start = lines.index(f"{node} start")
        earlier = [n for n in NODES if stage[n] < stage[node]]
        assert all(lines.index(f"{n} ready") < start for n in earlier), (node, lines)
    assert lines.index("world-rsu-1 ready") < lines.index("world-rsu-1 go")
    assert set(meta["startup"]["nodes"]) == set(NODES)  # the orchestrator's own figures, per node
    assert all(t["ready_s"] is not None for t in meta["startup"]["nodes"].values())
    assert meta["exit_codes"] == {n: 0 for n in NODES}  # each stopped by its "stop", none killed


def test_a_node_that_fails_while_the_world_loads_fails_the_run_at_once_naming_it(fake_run, tmp_path):
    """cav-2 (the last stage) dies while loading and the world is never ready: the run fails on
    cav-2 with its stderr, not on the world's 180 s timeout; every process is stopped and reaped,
    the secrets folder is gone."""
    result, meta, lines = fake_run(**{"world-rsu-1": {"never_ready": True}, "cav-2": {"exit": 1}})
    assert result.status == "failed"
    assert result.error.startswith("cav-2 exited (code 1) before it was ready")
    assert "ImportError: cav-2 could not load" in result.error
    assert meta["status"] == "failed" and meta["error"] == result.error
    assert all(code is not None for code in meta["exit_codes"].values()), meta["exit_codes"]
    assert meta["exit_codes"]["cav-2"] == 1
    assert list((tmp_path / "secrets").rglob("*.key")) == []  # the run's secrets are gone
    assert subprocess.run(["pgrep", "-f", str(tmp_path / "events.txt")], capture_output=True).stdout == b""


def test_a_stop_while_the_nodes_load_stops_each_at_its_start_and_leaves_nothing(fake_run, tmp_path):
    """Ctrl-C (the ``cancel`` event, as the experiment stops its runs) once every node has loaded
    and the world has not got ready: every node, waiting for its ``start``, exits 0 on ``stop``."""
    cancel = threading.Event()
    log = tmp_path / "events.txt"

    def stop_when_loaded() -> None:
        end = time.monotonic() + 60
        while time.monotonic() < end and sum(x.endswith(" loaded") for x in log.read_text().splitlines()) < len(NODES):
            time.sleep(0.02)
        cancel.set()

    threading.Thread(target=stop_when_loaded, daemon=True).start()
    result, meta, lines = fake_run(cancel=cancel, **{"world-rsu-1": {"never_ready": True}})
    assert result.status == "interrupted" and meta["status"] == "interrupted"
    assert meta["exit_codes"] == {n: 0 for n in NODES}
    assert {x.split()[0] for x in lines if x.endswith(" stop")} == set(NODES)
    assert not [x for x in lines if x.endswith(" start") and not x.startswith("world-rsu-1") and
                not x.startswith("cloud")]  # only the first stage was told to start
    assert list((tmp_path / "secrets").rglob("*.key")) == []  # the run's secrets are gone
    assert subprocess.run(["pgrep", "-f", str(log)], capture_output=True).stdout == b""


def _cloud(plan_path: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "testbed.cli", "node", "cloud", "--plan", str(plan_path),
                             "--id", "cloud"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ, **{START_GATE_ENV: "1"}))


def _port_is_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_a_real_node_opens_nothing_before_start_and_a_stop_there_ends_it(tmp_path):
    """``ldt node cloud`` under the gate says ``loaded`` and binds nothing (its router's port stays
    free); ``stop`` instead of ``start``: it exits 0, never ready. Without the gate it would have
    opened its router and said ``ready``. (``start`` itself: every real run of the suite.)"""
    scn = parse_scenario({"name": "gate", "seed": 1, "duration_s": 1.0, "security": {"bus": "open"},
                          "rsus": [{"id": "rsu-1", "intersection": 1}], "cavs": [{"id": "cav-1", "rsu": "rsu-1"}]},
                         source="test.yaml")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    plan = make_plan(scn, run_dir)
    port = int(plan.cloud_listen.rsplit(":", 1)[1])
    proc = _cloud(plan.write(run_dir))
    try:
        assert json.loads(proc.stdout.readline())["event"] == "loaded"
        assert _port_is_free(port)
        proc.stdin.write("stop\n")
        proc.stdin.flush()
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        bus.release_ports(orchestrator.plan_ports(plan))
    assert proc.returncode == 0, err
    assert '"ready"' not in out
    assert "loaded; waiting for start" in (run_dir / "logs" / "cloud.log").read_text()


def test_run_json_says_the_duration_the_run_used_not_the_files(fake_run):
    """Issue 22: after ``ldt run --duration 40`` (the command replaces ``duration_s`` on the parsed
    scenario) run.json's scenario said the file's ``duration_s: 25``. The stand-in world is done at
    its ``go``, so the run is short whatever the duration."""
    result, meta, _ = fake_run(scenario={"duration_s": 40.0})
    assert result.status == "completed", result.error
    assert meta["scenario"]["duration_s"] == 40.0
    assert meta["scenario_overrides"] == {"duration_s": {"scenario": 25.0, "run": 40.0}}
    assert meta["scenario"]["rsus"][0]["id"] == "rsu-1"  # the rest as given


def test_scenario_as_run_changes_only_what_the_run_changed(tmp_path):
    scn = _scenario(tmp_path)
    assert scenario_as_run(scn) == (scn.raw, {})
    data, over = scenario_as_run(dataclasses.replace(scn, seed=9, cavs_per_process=2))
    # cavs_per_process is not in the mapping: its default (1) is what the mapping said
    assert over == {"seed": {"scenario": 1, "run": 9}, "cavs_per_process": {"scenario": 1, "run": 2}}
    assert (data["seed"], data["cavs_per_process"], data["duration_s"]) == (9, 2, 25.0)


def test_the_real_nodes_of_the_shared_run_started_in_stages(default_like_run):
    """The same order over the real nodes (the shared default-like run, tests/nodes/shared_run.py):
    every process was started before any node was ready, and told ``start`` only after every node
    of the earlier stages was ready (run.json's ``startup``, the orchestrator's record)."""
    meta = json.loads((default_like_run.run_dir / "run.json").read_text())
    nodes = meta["startup"]["nodes"]
    # the shared run is recorded (--mcap), so the bus tap runs too
    roles = {"world-rsu-1": "world", "links": "links", "cloud": "cloud", "rsu-1": "rsu", "cav-1": "cav", "tap": "tap"}
    assert set(nodes) == set(roles)
    assert max(t["spawned_s"] for t in nodes.values()) < min(t["ready_s"] for t in nodes.values())
    assert all(t["loaded_s"] is not None for t in nodes.values())  # each said ``loaded`` at its gate
    for node, t in nodes.items():
        k = next(i for i, stage in enumerate(START_STAGES) if roles[node] in stage)
        earlier = [nodes[n]["ready_s"] for n in nodes if roles[n] in sum(START_STAGES[:k], ())]
        assert all(r <= t["start_s"] for r in earlier), (node, nodes)
        assert t["start_s"] <= t["ready_s"] <= meta["startup"]["go_s"]


def test_a_full_disk_in_finalize_keeps_the_rows_readable_and_fails_the_run_in_one_line(fake_run, tmp_path,
                                                                                      monkeypatch):
    """The RSU is killed by a scenario fault (its table stays as JSON lines), then Parquet cannot be
    written (ENOSPC): the run fails in one line naming the JSON lines, no cut Parquet is left beside
    them, and the reader reads the rows from them. (Moved from test_orchestrator.py, where it cost a
    real run: the stand-in RSU writes its cp_tx rows through the real Table.)"""
    import errno

    import pandas as pd

    from testbed.runs.reader import open_run
    from tests.nodes.test_orchestrator import assert_no_private_key, wait_gone

    def full(self, path, *a, **k):  # noqa: ANN001
        Path(path).write_bytes(b"PAR1 cut short")  # a partial file, as a full disk leaves it
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(pd.DataFrame, "to_parquet", full)
    out = tmp_path / "run"
    result, meta, _ = fake_run(keys={"faults": [{"kind": "kill", "at_s": 0.5, "node": "rsu-1"}]},
                               **{"rsu-1": {"cp_tx_rows": 25}, "world-rsu-1": {"drive_s": 2.0}})
    assert result.status == "failed"
    assert "No space left on device" in result.error and "\n" not in result.error
    assert ".jsonl" in result.error
    assert meta["status"] == "failed" and meta["error"] == result.error
    assert meta["killed_by_fault"] == ["rsu-1"]
    left = sorted(out.glob("tables/*/rsu-1.jsonl"))
    assert left and not [p for p in left if p.with_suffix(".parquet").exists()]  # no cut Parquet beside them
    monkeypatch.undo()
    tx = open_run(out).table("cp_tx")  # the reader reads the rows from the JSON lines
    assert len(tx) == 25 and set(tx["node"]) == {"rsu-1"}
    assert_no_private_key(out)
    assert wait_gone(out) == []
