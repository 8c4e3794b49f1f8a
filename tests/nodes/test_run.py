"""``ldt run`` end to end: real processes over real loopback links, faults, and clean shutdown.

Each run is a short real-time scenario (10-16 s of drive); the CAV starts close to the V2I range.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh

from testbed.nodes import bus
from testbed.nodes import cp_message as cpm
from testbed.nodes.cav_logic import DEAD_REOPEN_S, RESUBSCRIBE_S
from testbed.nodes.orchestrator import run_scenario
from testbed.runs.plan import read_plan
from testbed.runs.scenario import parse_scenario
from testbed.runs.tables import read_table
from tests.nodes.freeze_repro import FROZEN_RSU
from tests.nodes.test_orchestrator import assert_no_private_key

HERE = Path(__file__).parent


def scenario(**over) -> dict:
    base = {
        "name": "test", "seed": 3, "duration_s": 12.0, "warmup_s": 5.0,
        "rsus": [{"id": "rsu-1", "intersection": 1, "density": "low"}],
        "cavs": [{"id": "cav-1", "rsu": "rsu-1", "depart_s": 0.0, "start_before_m": 26.0}],
        "cp": {"probe_seconds": 0.5},
    }
    for k, v in over.items():
        base[k] = v
    return base


def run(tmp_path: Path, data: dict):
    return run_scenario(parse_scenario(data, source="test.yaml"), tmp_path / "run", progress=False)


def assert_nothing_left(run_dir: Path) -> None:
    plan = read_plan(run_dir)
    out = subprocess.run(["pgrep", "-f", str(run_dir / "plan.json")], capture_output=True, text=True)
    assert out.stdout.strip() == "", f"node processes left behind: {out.stdout}"
    ports = []
    for link in plan.links:
        ports += [("udp", int(a.rsplit(":", 1)[1])) for a, _ in link.udp]
        ports += [("tcp", int(a.rsplit(":", 1)[1])) for a, _ in link.tcp]
    for rsu in plan.rsus.values():
        for endpoint in (rsu.world_listen, rsu.agents_listen, rsu.direct_listen):
            ports.append(("tcp", int(endpoint.rsplit(":", 1)[1])))
        ports.append(("udp", int(rsu.cp_listen.rsplit(":", 1)[1])))
    for kind, port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM)
        if kind == "tcp":  # connections in TIME_WAIT are not a listener left behind
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))  # still bound by a node or relay: this fails
        finally:
            s.close()
    assert not (run_dir / "keys" / "operator.key").exists()


def hostile_publisher(run_dir: Path, sent: list) -> None:
    """From outside, through the RSU's direct endpoint, publish malformed CP on the RSU's CP key."""
    plan_path = run_dir / "plan.json"
    end = time.monotonic() + 60
    while not plan_path.exists() and time.monotonic() < end:
        time.sleep(0.2)
    plan = read_plan(run_dir)
    rsu = plan.rsus["rsu-1"]
    session = None
    # a closed bus (the default) refuses a session without the run's credentials: a few tries, then
    # the publisher records that it never got in
    if plan.bus.mode == "closed":
        end = min(end, time.monotonic() + 5.0)
    while session is None and time.monotonic() < end:
        try:
            session = bus.client_via(rsu.direct_listen, timeout_ms=500)
        except zenoh.ZError:
            time.sleep(0.3)
    if session is None:
        sent.append("refused")
        return
    rng = np.random.default_rng(0)
    good = cpm.encode(cpm.CpMessage(rsu_id=1, frame=1, seq=1, t=0.0, origin_x=0.0, origin_y=0.0, send_time_ns=1))
    bad_version = bytearray(good)
    bad_version[4] = 99
    kinds = {
        "truncated": bytes(good[:20]),
        "version": bytes(bad_version),
        "magic": b"XXXX" + bytes(good[4:]),
        "oversize": b"LDCP" + bytes(70_000),
        "random": rng.bytes(300),
    }
    pub = session.declare_publisher(bus.K.cp("rsu-1"))
    t_stop = time.monotonic() + 25
    while time.monotonic() < t_stop and not (run_dir / "run.json").exists() or _running(run_dir):
        for name, data in kinds.items():
            pub.put(data)
            sent.append(name)
            time.sleep(0.04)
        if time.monotonic() > t_stop:
            break
    pub.undeclare()
    session.close()


def _running(run_dir: Path) -> bool:
    try:
        return json.loads((run_dir / "run.json").read_text()).get("status") == "running"
    except (OSError, ValueError):
        return True


def test_default_like_run_measures_cp_and_downloads_the_agent(default_like_run):
    """The shared run (tests/nodes/shared_run.py): the cloud crashes as the drive begins, RSUs and CAVs
    keep serving from what they have; a publisher without credentials and the hostile process of
    tests/security/test_hostile_run.py are beside it."""
    sent = default_like_run.sent
    result = default_like_run.result
    run_dir = result.run_dir
    assert result.status == "completed", result.error
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["status"] == "completed" and meta["versions"]["eclipse-zenoh"]
    # a crash, not a scenario fault (killed_by_fault of a kill fault: test_faults_outage_mid_download_rsu_killed)
    assert default_like_run.cloud_killed and meta["killed_by_fault"] == []
    # who ran it, where: a reader can tell later that a "running" run's orchestrator died
    assert meta["orchestrator_pid"] == os.getpid() and meta["orchestrator_host"] == socket.gethostname()
    for node in ("world-rsu-1", "links", "cloud", "rsu-1", "cav-1"):
        assert (run_dir / "logs" / f"{node}.log").is_file()
    # each node froze what it built before its work (tests/nodes/test_gc_watch.py), and said so at its
    # stop; the cloud is killed, so it says nothing
    for node in ("world-rsu-1", "links", "rsu-1", "cav-1"):
        said = re.search(r"garbage collector \((\d+) objects frozen\)", (run_dir / "logs" / f"{node}.log").read_text())
        assert said and int(said.group(1)) > 10_000, node
    s = result.summary
    cav = s["cavs"]["cav-1"]
    # CP: delivered over the Wi-Fi link, PDR computed over the messages sent while in range. ~50 are
    # sent in range on a quiet host; a slow CI host's RSU got one frame in three through (world to send
    # 89 ms: it sends the newest frame and skips the rest), 36 in range, so the floors are 20 and 15
    assert cav["sent_in_range"] >= 20
    assert 0.8 <= cav["pdr"] <= 1.0
    lat = cav["latency_ms"]
    assert lat["n"] >= 15 and 5.5 < lat["p50"] < 12.0  # the wifi-5ghz profile's ~6.6 ms plus the stack
    assert s["cp"]["direct_latency_ms"]["p50"] < lat["p50"] - 4.0  # the direct path has no link delay
    # every CP message the CAV accepted crossed its link: at most as many as the link delivered down
    import pandas as pd

    from testbed.net.packet_log import read_packet_log
    log = pd.DataFrame(read_packet_log(run_dir / "links" / "cav-1.wifi.parquet"))
    down_udp = log[(log["direction"] == "down") & (log["fate"] == "delivered") & log["flow"].str.startswith("udp")]
    rx = read_table(run_dir, "cp_rx")
    assert len(rx) <= len(down_udp[down_udp["bytes"] >= cpm.HEADER_BYTES])
    # a publisher without the run's credentials never got a session (the closed bus), so nothing it
    # made reached the CAV: no CP refused, none unexplained (malformed CP from a credentialed peer:
    # tests/security/test_cp_auth.py, at the CAV's checks)
    assert sent == ["refused"]
    assert not (run_dir / "tables" / "cp_rejects").exists() or read_table(run_dir, "cp_rejects").empty
    assert s["cavs"]["cav-1"].get("unmatched_rx", 0) == 0
    # the capacity probe measured the Wi-Fi link (trace mean 32.1 Mbps; its 1 s windows >= 26)
    assert 18.0 < s["capacity"]["mbps"] < 40.0
    # the agent came over mmWave, verified and loaded, and drove inside the local range
    (dl,) = s["downloads"]
    assert dl["ok"] and dl["bytes_mmwave"] > 300_000 and dl["retries"] == 0
    assert dl["t_loaded_ns"] > dl["t_request_ns"]
    assert s["control"]["local_mode_steps"] > 0
    assert s["world"]["frames"] == 120
    assert default_like_run.left_behind is None, default_like_run.left_behind  # assert_nothing_left


def test_faults_outage_mid_download_rsu_killed(tmp_path):
    data = scenario(
        duration_s=14.0,
        links={"mmwave": str(HERE / "profiles" / "mmwave-slow.yaml")},
        download={"chunk_kib": 32, "chunk_timeout_s": 0.4},
        faults=[
            # mmWave and Wi-Fi both go down mid-download: the rest comes over cellular, via the cloud
            {"kind": "outage", "cav": "cav-1", "link": "mmwave+wifi", "after_bytes": 120_000, "duration_s": 4.0},
            {"kind": "kill", "at_s": 9.0, "node": "rsu-1"},
        ])
    result = run(tmp_path, data)
    run_dir = result.run_dir
    assert result.status == "completed", result.error
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["killed_by_fault"] == ["rsu-1"]
    fired = [f for f in meta["faults_fired"] if f["kind"] == "outage" and f["on"]]
    assert {f["link"] for f in fired} == {"cav-1.mmwave", "cav-1.wifi"}
    (dl,) = result.summary["downloads"]
    assert dl["ok"], dl
    # the links went down after 120 kB on mmWave: the index and 3 whole 32 KiB chunks had crossed;
    # the chunk then on its way was held by the outage (not let through) and came again over cellular
    assert dl["bytes_mmwave"] >= 3 * 32 * 1024 and dl.get("bytes_cellular", 0) > 0
    assert dl["failovers"] >= 1
    # the lossy mmWave link lost segments (retransmitted by the TCP relay's model) and still delivered
    import pandas as pd

    from testbed.net.packet_log import read_packet_log
    mm = pd.DataFrame(read_packet_log(run_dir / "links" / "cav-1.mmwave.parquet"))
    assert (mm["fate"] == "lost").sum() > 0
    # nothing fetched twice beyond what was in flight when the links went down
    chunks = read_table(run_dir, "download_chunks")
    ok = chunks[chunks["outcome"] == "ok"]
    assert ok[ok["chunk"] >= 0]["chunk"].is_unique  # chunk -1: the TUF metadata, asked again per call
    # the RSU was killed mid-stream: the CAV noticed within one control period and fell back
    kill_ns = next(f["t_ns"] for f in meta["faults_fired"] if f.get("node") == "rsu-1")
    st = read_table(run_dir, "cav_state").sort_values("wall_ns")
    after = st[st["wall_ns"] > kill_ns]
    assert len(after) > 5
    first_silent = after[~after["cp_fresh"]]["wall_ns"].min()
    assert first_silent - kill_ns <= 250_000_000  # <= 0.1 s of CP age limit margin + one 0.1 s step
    assert not (after[after["wall_ns"] >= first_silent]["mode"] == "local").any()
    assert_nothing_left(run_dir)


def test_a_bundle_signed_by_another_key_is_refused(tmp_path):
    from testbed.bundles.signing import generate_key

    other = generate_key(tmp_path / "other.key", tmp_path / "other.pub")
    # raw mode too: point-cloud frames of 2,000 points (32 kB, 22 IP fragments each); the CAV drives in
    # closed loop: without a verified agent it stays on its conventional planner, also inside 15 m
    data = scenario(duration_s=12.0, security={"trust_key": str(other.public)},
                    cp={"probe_seconds": 0.0, "mode": "raw", "raw_points": 2000},
                    cavs=[{"id": "cav-1", "rsu": "rsu-1", "depart_s": 0.0, "start_before_m": 26.0, "drive": "closed"}])
    result = run(tmp_path, data)
    assert result.status == "completed", result.error
    rx = read_table(result.run_dir, "cp_rx")
    assert len(rx) > 5 and (rx["bytes"] == cpm.HEADER_BYTES + 2000 * cpm.POINT_BYTES + cpm.TRAILER_BYTES).all()
    (dl,) = result.summary["downloads"]
    assert not dl["ok"] and dl["reason"] == "wrong_key"
    assert result.summary["control"]["local_mode_steps"] == 0  # stayed on the onboard planner
    st = read_table(result.run_dir, "cav_state")
    assert st["in_local_range"].any() and (st["mode"] == "conventional").all()
    assert st["planner_ms"].notna().all()
    assert not (result.run_dir / "cav-agents" / "cav-1" / dl["name"]).exists()


def test_closed_loop_switches_at_the_local_range_and_counts_control_deadline_misses(tmp_path):
    """The CAV's control moves it in SUMO; the agent drives inside the 15 m range only; a frozen CAV process
    (SIGSTOP for 0.5 s, after the pass) leaves the world without control: counted misses."""
    data = scenario(duration_s=15.0, cp={"probe_seconds": 0.0},
                    cavs=[{"id": "cav-1", "rsu": "rsu-1", "depart_s": 0.0, "start_before_m": 26.0, "drive": "closed"}],
                    faults=[{"kind": "stall", "at_s": 13.0, "node": "cav-1", "duration_s": 0.5}])
    result = run(tmp_path, data)
    assert result.status == "completed", result.error
    st = read_table(result.run_dir, "cav_state").sort_values("k")
    local = st[st["mode"] == "local"]
    assert len(local) > 10, "the downloaded agent never drove"
    # the local range: 15 m around the junction centre (RSU frame; the world's pass uses the same one)
    from testbed.rl.env import range_centre

    cx, cy = range_centre(1)
    to_centre = np.hypot(st["x"] - cx, st["y"] - cy)
    assert (to_centre[local.index] <= 15.0).all() and local["agent_loaded"].all()
    assert (st["in_local_range"] == (to_centre <= 15.0)).all()
    modes = st["mode"].tolist()
    first, last = modes.index("local"), len(modes) - 1 - modes[::-1].index("local")
    assert set(modes[:first]) == {"conventional"} and set(modes[last + 1:]) == {"conventional"}
    # it left the local range on the planner; how far it then gets depends on where the agent left it:
    # with the car parked past route #1's right turn in view, the planner waits behind it as long as it
    # stands (testbed/rl/baseline.py), as seen here once CP was fused in the right frame
    assert (to_centre.iloc[last + 1:] > 15.0).all() and to_centre.iloc[-1] > 15.0
    ticks = read_table(result.run_dir, "world_ticks").sort_values("frame")
    missed = ticks[~ticks["control_on_time"].astype(bool)]
    in_stall = missed[(missed["run_t"] >= 12.9) & (missed["run_t"] <= 13.8)]
    assert 3 <= len(in_stall) <= 8  # the 0.5 s stall: 5 steps, give or take the edges (the CAV is frozen)
    assert len(missed) - len(in_stall) <= 3  # elsewhere the CAV keeps its deadlines (a loaded host may cost one)
    assert result.summary["world"]["control_deadline_misses"] == len(missed)
    # SUMO's ego is in the RSU's view: its CP copy is dropped as the ego, and the rest lands on the ground truth
    _fused_on_the_ground_truth(read_table(result.run_dir, "cp_fused"), ego_in_the_world=True)


def _ldt_run_during_drive(tmp_path: Path, sigint_ignored: bool = False):
    """``ldt run`` of a 60 s scenario as a subprocess (own session), returned once the drive is on.

    ``sigint_ignored``: started with SIGINT ignored, as a shell script's background job is; else with
    the default disposition, as from a terminal (whatever this pytest process was started with)."""
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(scenario(duration_s=60.0, cp={"probe_seconds": 0.0})), encoding="utf-8")
    out = tmp_path / "run"
    disposition = signal.SIG_IGN if sigint_ignored else signal.SIG_DFL
    proc = subprocess.Popen([sys.executable, "-m", "testbed.cli", "run", str(path), "--out", str(out),
                             "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, disposition))
    ticks = out / "tables" / "world_ticks" / "world-rsu-1.jsonl"
    end = time.monotonic() + 120
    while time.monotonic() < end and proc.poll() is None:
        if ticks.is_file() and ticks.stat().st_size > 0:  # rows are flushed once a second
            break
        time.sleep(0.2)
    return proc, out


def _wait_for_rows(path: Path, n: int, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    """Until the table file ``path`` holds ``n`` rows (flushed once a second), or ``proc`` ended."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and proc.poll() is None:
        try:
            if len(path.read_bytes().splitlines()) >= n:
                return
        except OSError:
            pass
        time.sleep(0.1)
    pytest.fail(f"{path} did not reach {n} rows within {timeout_s:g} s (ldt run exit code {proc.poll()})")


def _where_it_hangs(proc: subprocess.Popen, out: Path) -> str:
    """Every thread's stack of a hung ``ldt run`` and its nodes (``ldt`` dumps them on SIGUSR1), then kill."""
    nodes = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    pids = [str(proc.pid), *nodes]
    for pid in pids:
        try:
            os.kill(int(pid), signal.SIGUSR1)
        except OSError:
            pass
    time.sleep(1.0)  # a diagnosis of a hang already failed: give faulthandler its second to write the stacks
    os.killpg(proc.pid, signal.SIGKILL)
    _, stderr = proc.communicate(timeout=10)
    logs = "".join(f"\n--- {log.name} (tail)\n" + "\n".join(log.read_text(errors="replace").splitlines()[-40:])
                   for log in sorted((out / "logs").glob("*.stderr")))
    return f"processes {pids}\n--- ldt run stderr (tail)\n{stderr[-6000:]}{logs}"


@pytest.mark.parametrize("sigint_ignored", [False, True], ids=["from-a-terminal", "started-with-sigint-ignored"])
def test_ctrl_c_stops_every_node_and_keeps_the_results(tmp_path, sigint_ignored):
    """From a terminal, Ctrl-C reaches the whole process group, and again and again while ``ldt run``
    stops: the later SIGINTs cannot cut the stop. A background job started with SIGINT ignored gets
    it as a script's ``kill -INT`` sends it, to ``ldt run`` alone, which stops every node itself."""
    proc, out = _ldt_run_during_drive(tmp_path, sigint_ignored)
    try:
        _wait_for_rows(out / "tables" / "world_ticks" / "world-rsu-1.jsonl", 11, proc)  # measured, then Ctrl-C
        if sigint_ignored:
            os.kill(proc.pid, signal.SIGINT)
        else:
            os.killpg(proc.pid, signal.SIGINT)
            end = time.monotonic() + 60
            while proc.poll() is None and time.monotonic() < end:  # Ctrl-C again and again while it stops
                os.kill(proc.pid, signal.SIGINT)
                time.sleep(0.05)
        try:
            stdout, stderr = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail("ldt run still runs 60 s after Ctrl-C:\n" + _where_it_hangs(proc, out))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, stderr + stdout
    assert "Traceback" not in stderr
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "interrupted"
    assert read_table(out, "world_ticks").shape[0] > 10  # what was measured is kept
    assert meta["summary"] and "error" not in meta["summary"]  # the summary was made in full
    assert all(code is not None for code in meta["exit_codes"].values())  # every node was reaped
    assert not list(out.glob("tables/*/*.jsonl"))  # every table converted
    assert_no_private_key(out)
    assert_nothing_left(out)


def test_a_crashed_node_stops_the_run(tmp_path):
    proc, out = _ldt_run_during_drive(tmp_path)
    try:
        assert proc.poll() is None, f"ldt run ended before the drive: {proc.communicate()[1][-2000:]}"
        rsu = subprocess.run(["pgrep", "-f", f"node rsu --plan {out / 'plan.json'}"], capture_output=True,
                             text=True).stdout.split()
        assert len(rsu) == 1
        os.kill(int(rsu[0]), signal.SIGKILL)  # not a scenario fault: a crash
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1
    assert "rsu-1 died" in stderr
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "failed" and "rsu-1" in meta["error"]
    assert_nothing_left(out)


def _fused_on_the_ground_truth(fused, ego_in_the_world: bool) -> None:
    """Every CP object the CAV fused lies on a ground-truth object, within perception noise; with
    ``ego_in_the_world`` (a closed-loop CAV is SUMO's ego, so the RSU sees it), none on the ego.

    The bound: the RSU's position noise is 0.15 m (sd, profiles/twin/intersection-1.yaml), plus its
    tracker's lag and the constant-velocity prediction over the message's age (<= max_age_s); a
    matched object is blended with the onboard one (0.1 m): 1 m is > 5 sd. The RSU's false positives
    (tracked for a few frames, then dropped) lie on nothing; in a low-density twin with a handful of
    objects they were up to 13 % of the CP objects, so the claim is the median and a 75 % share within
    1 m. Fused in the wrong frame (defect 1), every CP object was |origin| = 12.7 m off its object:
    none within 1 m but by chance."""
    err = fused["gt_error_m"].dropna().to_numpy()
    assert len(err) >= 100, f"only {len(err)} fused CP objects to judge"
    assert np.median(err) < 0.5 and (err <= 1.0).mean() >= 0.75, (np.quantile(err, [0.5, 0.75, 0.9]),
                                                                  (err <= 1.0).mean())
    if ego_in_the_world:
        # the RSU's view of the ego was dropped as the ego, not fused beside it as a phantom: whatever
        # lies within 2 m of the ego's centre is another real object (a car parked beside it)
        near = fused[fused["ego_distance_m"] < 2.0]
        assert (near["gt_error_m"] < 1.0).all(), near


def test_cp_is_fused_where_the_ground_truth_is(default_like_run):
    """Defect 1: the CAV fuses the RSU's CP in its own frame. Over the shared default-like run (a scripted
    CAV through intersection 1 on route #1, 12 s of drive, low density; tests/nodes/shared_run.py): in one
    run at load ~10, 223 fused CP objects, median error 0.08 m, 96 % within 1 m, 89 % matched; fused in
    the wrong frame (12.7 m off) none would be within 1 m but by chance. Before, a run of the default
    scenario of its own (middle density, 15 s of drive); the default scenario's run: test_packaging.py."""
    result = default_like_run.result
    assert result.status == "completed", result.error
    fused = read_table(result.run_dir, "cp_fused")
    st = read_table(result.run_dir, "cav_state")
    _fused_on_the_ground_truth(fused, ego_in_the_world=False)  # a scripted CAV is not in SUMO
    # most CP objects the CAV also sees are matched to its own detections (31 of 844 were, fused 12.7 m off)
    seen = st[st["n_cp"] > 0]
    assert seen["n_matched"].sum() >= 0.3 * seen["n_cp"].sum()


def _rows(path: Path) -> list[dict]:
    """The whole rows of a table's JSON lines file that a node is still writing (a cut last line is left out)."""
    try:
        lines = path.read_bytes().splitlines()
    except OSError:
        return []
    rows = []
    for line in lines:
        try:
            rows.append(json.loads(line))
        except ValueError:
            pass
    return rows


def _end_after_the_comeback(out: Path, cancel: threading.Event, cont_run_t: float, after_s: float,
                            ended_ns: list[int]) -> None:
    """Stop the run (``run_scenario``'s ``cancel``, as Ctrl-C would) once CP has come back after the SIGCONT
    at ``cont_run_t`` s of the drive and the drive has gone on ``after_s`` s more. The restart's length is
    the host's (2-8 s); with a fixed end the time left for CP after it was too (1 in ~10 runs left fewer
    than 5 messages); now the end follows the comeback, and the scenario's duration_s only caps it.
    ``ended_ns``: when it stopped the run (the nodes' rows after it are of the stop, not of the drive)."""
    rx_path = out / "tables" / "cp_rx" / "cav-1.jsonl"
    st_path = out / "tables" / "cav_state" / "cav-1.jsonl"
    end = time.monotonic() + 180
    while time.monotonic() < end and not cancel.is_set():
        if (out / "run.json").exists() and not _running(out):
            return
        st = _rows(st_path)
        cont = next((r["wall_ns"] for r in st if r.get("run_t", 0.0) >= cont_run_t), None)
        back = [r["recv_ns"] for r in _rows(rx_path) if cont is not None and r.get("recv_ns", 0) > cont]
        if back and st[-1]["wall_ns"] - min(back) >= after_s * 1e9:
            ended_ns.append(time.time_ns())
            cancel.set()
            return
        time.sleep(0.2)


def test_cp_comes_back_after_the_rsu_was_frozen(tmp_path):
    """Defect 8: the RSU is frozen (SIGSTOP) for 5 s while the CAV is in range, then SIGCONT. Its sessions'
    1 s lease runs out. Before, the CAV re-subscribed only when nothing had come since subscribing: it
    never tried again and CP never came back. Now, while CP is silent in range, it re-arms its liveliness
    watch and re-opens the Wi-Fi session (every DEAD_REOPEN_S while the RSU is gone).

    The RSU side: zenoh 1.10's UDP listener of a peer frozen past its lease while a client reconnected
    often accepts no session after SIGCONT, for good (a bare zenoh peer and client: 6 of 10; this run
    with the RSU as it was: CP came back in 2 of 10). Now the RSU notices its stall (one ``rsu_stalls``
    row, the freeze's length, ``restarted``) and re-executes itself: same pid, fresh sockets, its CP
    numbering going on. CP is back within the restart (run.json ``restarts``: when it was ready again)
    plus one CAV re-open period, the open's connect, and one deaf session's RESUBSCRIBE_S and re-open."""
    # a 5 s stall at 6 s; the drive ends 2 s after CP came back, by 22 s at the latest (the CAV leaves the
    # Wi-Fi range at ~23 s)
    out, cancel, ended_ns = tmp_path / "run", threading.Event(), []
    watcher = threading.Thread(target=_end_after_the_comeback, args=(out, cancel, 11.0, 2.0, ended_ns), daemon=True)
    watcher.start()
    result = run_scenario(parse_scenario(FROZEN_RSU | {"duration_s": 22.0}, source="test.yaml"), out, progress=False,
                          cancel=cancel)
    watcher.join(timeout=10)
    assert result.status == ("interrupted" if cancel.is_set() else "completed"), result.error
    meta = json.loads((result.run_dir / "run.json").read_text())
    fired = meta["faults_fired"]
    stop_ns = next(f["t_ns"] for f in fired if f["kind"] == "stall" and f["on"])
    cont_ns = next(f["t_ns"] for f in fired if f["kind"] == "stall" and not f["on"])
    rx = read_table(result.run_dir, "cp_rx")
    st = read_table(result.run_dir, "cav_state").sort_values("wall_ns")
    if ended_ns:  # the drive is what came before the test stopped it (in the stop, the RSU may go first)
        st = st[st["wall_ns"] <= ended_ns[0]]
    # (on a busy host the Wi-Fi session may take 2 s to open, leaving a few messages before the freeze)
    assert (rx["recv_ns"] < stop_ns).sum() >= 1, "CP did not flow before the stall"
    assert st[st["wall_ns"] >= cont_ns]["in_range"].all(), "the CAV left the range: the test proves nothing"
    # the CAV noticed the silence and re-opened its session while the RSU was gone (the old rule: never)
    reopened = st[st["resubscribes"] >= 1]
    assert len(reopened), "the CAV never re-subscribed while CP was silent"
    assert (reopened["wall_ns"].min() - stop_ns) / 1e9 <= DEAD_REOPEN_S + 0.5
    # the RSU noticed its own freeze, once, after the SIGCONT; a turn slowed past the lease by a busy
    # host would be a short row of its own, not this one
    stalls = read_table(result.run_dir, "rsu_stalls")
    frozen = stalls[stalls["gap_s"] >= 0.5 * (cont_ns - stop_ns) / 1e9]
    # (the orchestrator stamps its SIGCONT after the signal is sent: the resumed RSU may stamp first)
    assert len(frozen) == 1 and frozen["t_ns"].iloc[0] >= cont_ns - 100_000_000, stalls
    assert abs(frozen["gap_s"].iloc[0] - (cont_ns - stop_ns) / 1e9) <= 0.5
    # ... and re-executed itself once, which run.json records with when it was ready again
    assert frozen["restarted"].iloc[0], stalls
    restarts = meta["restarts"]
    assert [r["node"] for r in restarts] == ["rsu-1"] and restarts[0]["ready_ns"] is not None, restarts
    ready_ns = restarts[0]["ready_ns"]
    assert ready_ns > cont_ns and any("rsu-1 re-executed itself" in n for n in meta["notes"]), meta["notes"]
    assert meta["exit_codes"]["rsu-1"] == 0  # the same process, stopped cleanly at the end
    # CP came back: the CAV's next re-open (every DEAD_REOPEN_S, its connect <= 1 s) finds the fresh
    # listener; a session that opens deaf costs RESUBSCRIBE_S and one more re-open
    after = rx[rx["recv_ns"] > cont_ns]
    assert len(after), "CP never came back after the RSU resumed"
    back_s = (after["recv_ns"].min() - ready_ns) / 1e9
    assert back_s <= DEAD_REOPEN_S + 1.0 + RESUBSCRIBE_S + 1.0, back_s
    # and it keeps coming to the end of the drive, which the test put 2 s after the comeback (the restart's
    # length is the host's: on a loaded one it took up to 6.3 s, docs/nodes.md, 7.8 s at load ~10)
    end_gap_s = (st["wall_ns"].max() - after["recv_ns"].max()) / 1e9
    assert len(after) >= 5 and end_gap_s <= 1.0, (
        f"{len(after)} CP messages after the SIGCONT, the last {end_gap_s:.2f} s before the drive's end; the RSU "
        f"was ready {(ready_ns - cont_ns) / 1e9:.2f} s after the SIGCONT, CP back {back_s:.2f} s after that, "
        f"{(st['wall_ns'].max() - after['recv_ns'].min()) / 1e9:.2f} s before the drive's end")
    assert st["rsu_alive"].iloc[-1]
    # the CP numbering went on across the restart: no number twice (the CAV's PDR counts over them)
    tx = read_table(result.run_dir, "cp_tx").sort_values("send_ns")
    assert tx["seq"].tolist() == list(range(1, len(tx) + 1))
    # (a frame queued during the freeze may go out between the SIGCONT and the re-execution: it is
    # numbered in the old life, so the new life starts after it)
    assert tx[tx["send_ns"] > ready_ns]["seq"].min() == restarts[0]["seq"] + 1
