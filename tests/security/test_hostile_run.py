"""A hostile local process against a real run: every attempt refused, the run's KPIs untouched.

A short default-like run (``ldt run``'s code: ``run_scenario``; 12 s of drive) with a hostile
process beside it, started as a process of its own (``python -m tests.security.test_hostile_run``).
The run is shared with two tests that read the same kind of run (``tests/nodes/shared_run.py``).
It tries, as issue 17's attacker did from a plain zenoh client on loopback:

1. **without credentials**, on every endpoint of the run (the RSU's CP ``udp/``, agents and direct
   ``tls/``, also as plain ``tcp/``; the world's; the cloud's): fake poses on the world bus (a CAV
   10 km away: the links would flap), CP injection (a valid CP message of 30 phantom cars stamped
   now, made with the project's encoder), a probe flood (7 queries on the CAV's own probe key, 6 of
   30 s at 10 Gbit/s and one of 1e6 s at 1e6 Mbit/s, and 6 more in other names), an agents queryable
   on the RSU's key answering ``intersection-2-right`` (the hijack race), a CP subscription and an
   agents query (scraping);
2. **with a CAV's stolen credentials** (its certificate, key and password), once the drive has
   begun: the same, where a CAV's role allows the query (the probe, agents) and not the rest.

On the old code (an open bus: any client connected, nothing checked), all of it went through: the
fake poses made the links flap, the phantom CP was fused, the flood's busy-wait senders took the
RSU's CPU and outlived the run, and the hijacker won the agent race. Asserted here: without
credentials nothing connects and nothing arrives; with a CAV's, nothing but what a CAV may do, and
the probe flood is bounded (at most one probe on its own CAV's key, the rest refused and counted in
``rsu_refused``; none in another name reaches the RSU's code);
the run completes with the KPIs of an undisturbed run (the bounds of ``tests/nodes/test_run.py``'s
default-like run: CP PDR, latency p50, the right agent loaded), and nothing is left behind:
processes, ports, the run's secrets folder.

Run by hand, the hostile process also measures the probe flood's cost (``--flood-only``;
/work/notes and docs/security.md give the figures): ``python -m tests.security.test_hostile_run
RUN_DIR REPORT.json --flood-only [--stolen cav-1]`` beside an ``ldt run --out RUN_DIR``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

RSU = "rsu-1"
CAV = "cav-1"
HOSTILE_AGENT = "intersection-2-right"
RIGHT_AGENT = "intersection-1-right"
#: the hostile process's wait for the run, and its whole life
HOSTILE_LIFE_S = 60.0


# ----------------------------------------------------------------------------- the hostile process


def _endpoints(plan: dict[str, Any], plain_too: bool) -> dict[str, str]:
    """Every listening endpoint of the run, by name (plan.json read as JSON: any plan version).
    ``plain_too``: each ``tls/`` endpoint also as ``tcp/`` (a client that skips TLS)."""
    rsu = plan["rsus"][RSU]
    out = {"rsu.cp": rsu["cp_listen"], "rsu.agents": rsu["agents_listen"], "rsu.direct": rsu["direct_listen"],
           "world": rsu["world_listen"], "cloud": plan["cloud_listen"]}
    if plain_too:
        out |= {f"{k}(tcp)": "tcp/" + v.removeprefix("tls/") for k, v in out.items() if v.startswith("tls/")}
    return out


def _cp_wall(seq: int) -> bytes:
    """A well-formed CP message from 'rsu 1': 30 phantom cars around the RSU, stamped now."""
    from testbed.nodes import cp_message as cpm
    from testbed.nodes.bench_rsu import objects_message

    msg = objects_message(30, seq, np.random.default_rng(seq))
    buf = cpm.encode(msg)
    cpm.stamp(buf, time.time_ns())
    return bytes(buf)


def _fake_pose() -> bytes:
    from testbed.nodes.runtime import pack_arrays

    return pack_arrays({"wall_ns": time.time_ns(), "frame": 0, "cavs": {CAV: [1e4, 1e4, 0.0, 5.0, True]}}, {})


def _drive_started(run_dir: Path) -> bool:
    p = run_dir / "tables" / "cp_tx" / f"{RSU}.jsonl"
    return p.is_file() and p.stat().st_size > 0


def _run_over(run_dir: Path) -> bool:
    try:
        return json.loads((run_dir / "run.json").read_text(encoding="utf-8")).get("status") != "running"
    except (OSError, ValueError):
        return False


def _wait_drive(run_dir: Path, end: float) -> bool:
    """Wait until the RSU sends CP (the drive began, after the run's own capacity probe); False when
    the run ended first or ``end`` (monotonic) passed."""
    while not _drive_started(run_dir):
        if _run_over(run_dir) or time.monotonic() > end:
            return False
        time.sleep(0.05)
    return True


class Attacker:
    """One phase of the attack: sessions to every endpoint it can open, each tried in turn."""

    def __init__(self, plan: dict[str, Any], plain_too: bool) -> None:
        self.plan = plan
        self.plain_too = plain_too
        self.sessions: dict[str, zenoh.Session] = {}
        self.handles: list[Any] = []
        self.report: dict[str, Any] = {"connect": {}, "poses_put": 0, "cp_put": 0, "put_errors": [],
                                       "probe": [], "probe_other": [], "hijack_queries": 0, "hijack_errors": [],
                                       "cp_heard": 0,
                                       "agents": []}

    def connect(self) -> None:
        from testbed.nodes import bus

        for name, ep in _endpoints(self.plan, self.plain_too).items():
            try:
                self.sessions[name] = bus.client_via(ep, timeout_ms=800)
                self.report["connect"][name] = "ok"
            except zenoh.ZError as exc:
                self.report["connect"][name] = f"refused: {str(exc)[:160]}"

    def hijack_and_listen(self) -> None:
        """An agents queryable answering the wrong agent, and a CP subscriber, on every session."""
        from testbed.nodes import bus

        def on_query(q: zenoh.Query) -> None:
            if q.parameters.get("from") != "hostile":  # its own scraping query reaches its own queryable
                self.report["hijack_queries"] += 1
            q.reply(q.key_expr, HOSTILE_AGENT.encode())

        def on_cp(sample: zenoh.Sample) -> None:
            self.report["cp_heard"] += 1

        for name, s in self.sessions.items():
            try:
                self.handles.append(s.declare_queryable(bus.K.agents(RSU) + "/**", on_query))
                self.handles.append(s.declare_subscriber(bus.K.cp(RSU), on_cp))
            except zenoh.ZError as exc:
                self.report["hijack_errors"].append(f"{name}: {exc}")

    def inject(self) -> None:
        """Fake poses on the world bus and phantom CP, on every session."""
        from testbed.nodes import bus

        for name, s in self.sessions.items():
            try:
                poses = s.declare_publisher(bus.K.cavs(RSU))
                cp = bus.datagram_publisher(s, bus.K.cp(RSU))
                for i in range(60):
                    poses.put(_fake_pose())
                    self.report["poses_put"] += 1
                    if i % 2 == 0:
                        cp.put(_cp_wall(10_000 + i))
                        self.report["cp_put"] += 1
                    time.sleep(0.01)
                poses.undeclare()
                cp.undeclare()
            except zenoh.ZError as exc:
                self.report["put_errors"].append(f"{name}: {exc}")

    def flood(self) -> None:
        """7 probe queries on the key of the CAV whose credentials it holds (6 of 30 s at 10 Gbit/s,
        one of 1e6 s at 1e6 Mbit/s), 6 more in other names, on their keys (``bus.K.probe_start``), and
        an agents query; all in flight at once."""
        from testbed.nodes import bus

        def text(name: str, reply) -> str:  # noqa: ANN001
            return (f"{name}: ok {reply.ok.payload.to_string()}" if reply.ok is not None
                    else f"{name}: err {reply.err.payload.to_string()[:120]}")

        own = ["seconds=30;mbps=10000"] * 6 + ["seconds=1e6;mbps=1e6"]
        for name, s in self.sessions.items():
            mine = [s.get(f"{bus.K.probe_start(RSU, CAV)}?cav={CAV};{ask}", timeout=1.0) for ask in own]
            others = [s.get(f"{bus.K.probe_start(RSU, f'h{i}')}?cav=h{i};seconds=30;mbps=10000", timeout=1.0)
                      for i in range(6)]
            scrape = s.get(f"{bus.K.agents_for(RSU, CAV)}/select?intersection=1;direction=right;from=hostile",
                           timeout=1.0)
            self.report["probe"] += [text(name, reply) for replies in mine for reply in replies]
            self.report["probe_other"] += [text(name, reply) for replies in others for reply in replies]
            self.report["agents"] += [f"{name}: {'ok' if reply.ok is not None else 'err'}" for reply in scrape]

    def close(self) -> None:
        for h in self.handles:
            try:
                h.undeclare()
            except zenoh.ZError:
                pass
        for s in self.sessions.values():
            s.close()


def hostile_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.security.test_hostile_run",
                                 description="A hostile local process beside a run (see the module's docstring).")
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("report", type=Path)
    ap.add_argument("--stolen", help="a CAV process id: a second phase with its credentials")
    ap.add_argument("--flood-only", action="store_true", help="only the probe flood, once the drive began")
    args = ap.parse_args(argv)
    from testbed.nodes import bus

    end = time.monotonic() + HOSTILE_LIFE_S
    plan_path = args.run_dir / "plan.json"
    while not plan_path.is_file() and time.monotonic() < end:
        time.sleep(0.05)
    plan = json.loads(plan_path.read_text(encoding="utf-8"))
    report: dict[str, Any] = {}
    phases: list[tuple[str, Attacker]] = []
    try:
        if not args.flood_only:
            # without credentials, from the moment the plan exists: the RSU's agents race included
            a = Attacker(plan, plain_too=True)
            phases.append(("none", a))
            while time.monotonic() < end and not _run_over(args.run_dir):
                a.connect()
                if a.sessions or _drive_started(args.run_dir):
                    break
                time.sleep(0.3)
            a.hijack_and_listen()
            a.inject()
            a.flood()
        if not _wait_drive(args.run_dir, end):
            report["error"] = "the run ended before its drive began"
            return 1
        if args.stolen:
            from testbed.nodes import pki
            from testbed.runs.plan import read_plan

            bus.use_identity(bus.Identity(pki.load_credentials(read_plan(args.run_dir), "cav", args.stolen)))
        a = Attacker(plan, plain_too=False)
        phases.append(("stolen" if args.stolen else "plain", a))
        a.connect()
        report["flood_t_ns"] = time.time_ns()
        # the flood first, then the hijack and the injection. The other order, with the cloud crashed
        # as the drive begins (tests/nodes/shared_run.py), got no reply at all to the flood's queries
        # on the CAV's own probe key (3 of 3 shared runs on a loaded host; not with the cloud alive, not
        # flooding first, not reproduced in one process; the cause is not known)
        a.flood()
        if not args.flood_only:
            a.hijack_and_listen()
            a.inject()
        time.sleep(2.0)  # the hijacker stays up a while; what was heard is counted
    finally:
        for name, a in phases:
            report[name] = a.report
        args.report.write_text(json.dumps(report, indent=1), encoding="utf-8")
        for _, a in phases:
            a.close()
    return 0


if __name__ == "__main__":
    sys.exit(hostile_main())


# ----------------------------------------------------------------------------- the test


def test_a_hostile_process_changes_nothing_in_a_run(default_like_run) -> None:
    """The hostile process beside the shared default-like run (tests/nodes/shared_run.py: its cloud
    crashes as the drive begins, which the KPIs below do not depend on)."""
    import pandas as pd

    from testbed.runs.plan import read_plan
    from testbed.runs.tables import read_table

    result, run_dir = default_like_run.result, default_like_run.run_dir
    assert default_like_run.hostile_returncode == 0, default_like_run.hostile_output
    report = default_like_run.hostile_report

    # 1. without credentials: no endpoint takes it, so nothing it sent or offered arrived
    none = report["none"]
    assert none["connect"] and all(v.startswith("refused") for v in none["connect"].values()), none["connect"]
    assert none["hijack_queries"] == 0 and none["cp_heard"] == 0 and not none["probe"] and not none["agents"]

    # 2. a CAV's stolen credentials: it connects, may query, may not publish nor serve the RSU's keys
    stolen = report["stolen"]
    assert stolen["connect"]["rsu.direct"] == "ok", stolen["connect"]
    assert stolen["hijack_queries"] == 0
    probes_ok = [p for p in stolen["probe"] if ": ok " in p]
    probes_refused = [p for p in stolen["probe"] if "refused (" in p]
    # 7 asks on its own CAV's key on each session that reaches the RSU: one probe at most ran, every
    # other one was refused
    assert len(probes_ok) <= 1 and len(probes_refused) >= 6, stolen["probe"]
    assert len(probes_ok) + len(probes_refused) == len(stolen["probe"])
    # asks in other names, on their keys, never reach the RSU's probe code (the access control)
    assert not [p for p in stolen["probe_other"] if ": ok " in p or "refused (" in p], stolen["probe_other"]
    refused = read_table(run_dir, "rsu_refused")
    assert refused[refused["service"] == "probe"]["refused"].sum() == len(probes_refused)

    # 3. the run: completed, the KPIs of the undisturbed default-like run (tests/nodes/test_run.py)
    assert result.status == "completed", result.error
    cav = result.summary["cavs"][CAV]
    assert cav["sent_in_range"] >= 40 and 0.8 <= cav["pdr"] <= 1.0
    assert 5.5 < cav["latency_ms"]["p50"] < 12.0
    (dl,) = result.summary["downloads"]
    assert dl["ok"] and dl["name"] == RIGHT_AGENT, dl
    # every CP message the CAV took is one the RSU sent (no phantom wall of 30 cars)
    tx, rx = read_table(run_dir, "cp_tx"), read_table(run_dir, "cp_rx")
    assert len(rx) > 0 and set(zip(rx["seq"], rx["send_ns"])) <= set(zip(tx["seq"], tx["send_ns"]))
    assert (rx["objects"] < 30).all()
    # the links followed the CAV's real pose, never the fake one 14 km away: out of range at the first
    # pose, in, out again (the old bus: 60 fake poses, 32 flaps)
    state = read_table(run_dir, "link_state")
    wifi = state[(state["link"] == f"{CAV}.wifi") & (state["why"] == "range")]
    assert len(wifi) <= 3 and (wifi["distance_m"] < 1000.0).all(), wifi
    # the RSU's CP loop was not starved by the flood (the old code: p99 199 ms): its frames from the
    # flood on were sent within half a frame period of the world's stamp
    flooded = tx[tx["send_ns"] >= report["flood_t_ns"]]
    assert len(flooded) >= 20 and float(pd.Series(flooded["world_to_send_ms"]).quantile(0.99)) < 50.0

    # 4. nothing left: node processes, ports (test_run.assert_nothing_left, right after the run), the run's
    # secrets folder
    assert default_like_run.left_behind is None, default_like_run.left_behind
    plan = read_plan(run_dir)
    assert plan.secrets_dir and not Path(plan.secrets_dir).exists()
