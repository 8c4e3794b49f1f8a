"""A run's nodes across hosts: each host a network namespace with a zenoh router, the routers on a backbone.

The scenario's ``hosts`` (host name -> the nodes on it; a node not named is on the first host) places
the nodes of an ``--isolation netns`` run (``testbed.nodes.isolation``) on a few namespace "hosts" of
this machine, so that the path a run over several real machines takes is the one that runs:

* each host is a namespace ``host-<name>``: a bridge (``br0``) that is the host's LAN, to which each of
  its nodes' namespaces is wired (veth, ``h0``) with an address of the host's /24 (``lan``), and a
  zenoh **router** (a process of this module, ``python -m testbed.nodes.hosts``) listening there;
* the hosts' namespaces are wired to one bridge in the namespace ``backbone`` (``bb0``, an address of
  ``BACKBONE_SPACE`` each), as a site LAN would join the machines; each router connects to the routers
  of the hosts before it, so they form one zenoh routing domain over the backbone;
* the world bus crosses the routers: a node connects to its host's router at ``ROUTER_ADDR`` (the same
  address on every host, as ``tcp/localhost:7447`` is a machine's own zenoh router), at the port its
  world listens on; the router of the world's host connects to the world's peer. A world's truth
  published on host a reaches an RSU on host b through router a, the backbone and router b;
* the V2I flows do not: each CAV radio is still the TUN pair of ``isolation`` between the CAV's
  namespace and its RSU's (or the cloud's), through the link model. The link sits at the CAV's side,
  as a real radio does; nothing of CP or a download goes over the backbone or a router, which the
  run's counters show (``tests/nodes/test_isolation.py``);
* the direct mirror (the unemulated reference path) is routed over IP: a host namespace forwards
  between its LAN and the backbone, and a node routes ``HARNESS_SPACE`` to its host's router address.

The closed bus (``security.bus: closed``, the default) holds across the hosts: each router has a bus
identity of its own (``router.<host>``, ``pki``), its key and password handed over on an inherited
socket as a node's are (``pki.hand_over``; never a file), and its certificate names the router address,
its LAN and backbone addresses. The backbone and the nodes' world sessions are ``tls/`` with mutual TLS
plus usrpwd, as every TCP endpoint of the run. Each router enforces every world's access control on
whoever attaches to it (``bus.access_control``, role ``router``): a node gets exactly the grants the
world's peer gives it on one host, at whichever router it attaches, and only the other routers and the
router's own worlds are trusted with everything (what they forward was checked at the router where it
entered). ``tests/security/test_hosts_closed_bus.py`` attacks router b with none and with a CAV's
credentials.

The addresses (the hosts' LANs, the router address, the backbone) are planned in
``testbed.nodes.netns_plan``, with the rest of a namespace run's; this module starts the routers on them.

Clocks: every namespace of one machine shares CLOCK_REALTIME and CLOCK_MONOTONIC, so the run's
per-message timestamps compare as they are; run.json says so (``hosts.clock.shared``). A run over real
machines could not assume that, so each router of a host but the first measures its clock's offset to
the first host's router the way NTP does, over the backbone: ``PROBES`` queries of the first router's
clock, each stamped when sent (t0) and when its answer came (t3); the answer carries the far clock
(t1). The sample with the least round trip gives offset = t1 - (t0 + t3) / 2, uncertain by half that
round trip (the far clock was read somewhere within it). Here the offset is a measure of the method
(it must come out within its uncertainty of 0); docs/nodes.md says how latency is corrected with it.

Nothing outlives the run: the routers start in their host's namespace with a parent-death signal, read
their stdin and stop at its end; the namespaces are held only by the orchestrator's descriptors and
the processes in them (``testbed.net.shell.namespaces``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from testbed.errors import UserError
from testbed.nodes import bus, pki
from testbed.nodes.runtime import die_with_parent
from testbed.runs.plan import Plan, load_plan

__all__ = ["PROBES", "Routers", "clock_offset", "router_main"]

#: clock probes per router, and how long one waits for its answer
PROBES = 32
PROBE_TIMEOUT_S = 0.5
#: how long a router waits for the first router's first answer (the backbone session coming up)
CONNECT_TIMEOUT_S = 15.0


def clock_key(host: str) -> str:
    return f"ldt/hosts/{host}/clock"


# ----------------------------------------------------------------------------- the clock


def clock_offset(samples: list[tuple[int, int, int]]) -> dict:
    """NTP's estimate from (t0 sent, t1 far clock, t3 answered) samples, ns: the offset of the far clock
    from this one by the sample of least round trip, and its uncertainty (half that round trip: the far
    clock was read somewhere within it)."""
    if not samples:
        raise ValueError("no clock samples")
    t0, t1, t3 = min(samples, key=lambda s: s[2] - s[0])
    rtts = sorted(s[2] - s[0] for s in samples)
    return {"offset_ns": t1 - (t0 + t3) // 2, "uncertainty_ns": (t3 - t0 + 1) // 2, "samples": len(samples),
            "rtt_min_ns": t3 - t0, "rtt_p50_ns": rtts[len(rtts) // 2]}


def _probe(session, host: str, probes: int, clock=time.time_ns) -> list[tuple[int, int, int]]:
    samples = []
    deadline = time.monotonic() + CONNECT_TIMEOUT_S
    while len(samples) < probes and time.monotonic() < deadline:
        t0 = clock()
        far = None
        for reply in session.get(clock_key(host), timeout=PROBE_TIMEOUT_S):
            if reply.ok is not None:
                far = int(reply.ok.payload.to_bytes())
        t3 = clock()
        if far is None:
            time.sleep(0.05)  # the backbone session is not up yet
            continue
        samples.append((t0, far, t3))
    return samples


def router_main(argv: list[str] | None = None) -> int:
    """One host's router: ``python -m testbed.nodes.hosts PLAN HOST`` in the host's namespace. Says
    ``{"event": "ready", ...}`` on stdout (with the clock offset to the first host) once its router is
    open and, past the first host, the backbone answers; stops at the end of stdin or at SIGTERM."""

    argv = sys.argv[1:] if argv is None else argv
    plan_path, host = argv
    die_with_parent()
    # a closed bus: the router's own credentials (``router.<host>``), handed over on an inherited socket
    # as a node's are, the process sealed before it reads them (pki.take_node_secrets); nothing on a disk
    pki.take_node_secrets()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    plan = load_plan(plan_path)
    hp = plan.hosts[host]
    # mutual TLS and usrpwd to the other routers and to its nodes, and the access control of every world's
    # bus on whoever attaches here (bus.access_control, role router); None on an open bus
    bus.use_identity(bus.identity_for(plan, "router", host))
    import zenoh

    zenoh.init_log_from_env_or("warn")  # the router's own warnings (a session lost, a lease expired) to its stderr
    first = next(iter(plan.hosts))
    session = bus.router(list(hp.listen), connect=[*hp.connect, *hp.worlds])
    code = 0
    try:
        queryable = session.declare_queryable(clock_key(host), lambda q: q.reply(q.key_expr, str(time.time_ns())))
        clock: dict = {"to": first, "offset_ns": 0, "uncertainty_ns": 0, "samples": 0, "self": True}
        if host != first:
            samples = _probe(session, first, PROBES)
            if not samples:
                print(json.dumps({"event": "error", "error": f"router {host}: no answer from router {first} over "
                                  f"the backbone within {CONNECT_TIMEOUT_S:.0f} s"}), flush=True)
                code = 1
                return code
            clock = {"to": first, **clock_offset(samples)}
        print(json.dumps({"event": "ready", "host": host, "clock": clock}), flush=True)

        def watch_stdin() -> None:
            for line in sys.stdin:
                if line.strip() == "stop":
                    break
            stop.set()

        threading.Thread(target=watch_stdin, daemon=True).start()
        stop.wait()
        queryable.undeclare()
    finally:
        closing = bus.start_closing([session], "router-close")
        bus.still_closing(closing, time.monotonic() + 2.0)
    # a zenoh thread still closing when the interpreter finalizes aborts it ("exception not rethrown"):
    # the router's work is done, its state is nobody's
    sys.stdout.flush()
    os._exit(code)


# ----------------------------------------------------------------------------- the orchestrator's side


@dataclass
class Routers:
    """The routers of a run's hosts, one process each in its host's namespace (``start``, ``stop``)."""

    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    clocks: dict[str, dict] = field(default_factory=dict)

    @classmethod
    def start(cls, plan: Plan, plan_path: Path, ns, logs: Path, timeout_s: float = 30.0,
              secrets=None) -> Routers:  # noqa: ANN001 - a pki.MemorySecrets
        """Every host's router started and ready (its backbone up, its clock probed); on a failure what was
        started stops and the error names the host. ``secrets`` (a closed bus): the run's, of which each
        router is handed its own identity's (``pki.identity_secrets``) on an inherited socket."""
        out = cls()
        logs.mkdir(parents=True, exist_ok=True)
        try:
            for h, hp in plan.hosts.items():
                argv, fd = ns.enter_argv(hp.namespace, [sys.executable, "-m", "testbed.nodes.hosts",
                                                        str(plan_path), h])
                env = dict(os.environ, LDT_ORCHESTRATOR_PID=str(os.getpid()))
                env.pop(pki.SECRETS_FD_ENV, None)
                fds = [fd]
                mine = None
                if secrets is not None and plan.bus.mode == "closed":
                    mine = pki.hand_over(secrets.bundle(pki.identity_secrets(pki.identity_name("router", h))))
                    fds.append(mine)
                    env[pki.SECRETS_FD_ENV] = str(mine)
                try:
                    with open(logs / f"router-{h}.stderr", "wb") as err:
                        out.procs[h] = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                                        stderr=err, pass_fds=tuple(fds), text=True,
                                                        start_new_session=True, env=env)
                finally:
                    if mine is not None:  # the router has its copy (or none was started): ours goes
                        os.close(mine)
            deadline = time.monotonic() + timeout_s
            for h, proc in out.procs.items():
                ev = _first_event(proc, deadline)
                if ev.get("event") != "ready":
                    tail = (logs / f"router-{h}.stderr").read_text(errors="replace").strip().splitlines()[-4:]
                    raise UserError(f"router of host {h}: {ev.get('error') or 'not ready'}"
                                    + (f": {' / '.join(tail)}" if tail else ""))
                out.clocks[h] = ev["clock"]
        except BaseException:
            out.stop()
            raise
        return out

    def stop(self, grace_s: float = 3.0) -> None:
        for proc in self.procs.values():
            try:
                if proc.poll() is None and proc.stdin is not None:
                    proc.stdin.write("stop\n")
                    proc.stdin.close()
            except (BrokenPipeError, OSError, ValueError):
                pass
        deadline = time.monotonic() + grace_s
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.procs.clear()

    def meta(self, plan: Plan) -> dict:
        """run.json's ``hosts``: each host's nodes, LAN, router and backbone addresses, and the clocks."""
        return {"hosts": {h: {"nodes": list(hp.nodes), "namespace": hp.namespace, "lan": hp.lan,
                              "router": hp.router_addr, "backbone": hp.backbone_addr}
                          for h, hp in plan.hosts.items()},
                "clock": {"shared": True,
                          "why": "every namespace of one machine reads the same CLOCK_REALTIME and CLOCK_MONOTONIC: "
                                 "timestamps of nodes on different hosts compare as they are",
                          "offsets": dict(self.clocks)}}


def _first_event(proc: subprocess.Popen, deadline: float) -> dict:
    """The router's first JSON line on stdout, or an error event (it exited, or the deadline passed)."""
    box: list[dict] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            try:
                box.append(json.loads(line))
                return
            except ValueError:
                continue

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(timeout=max(0.0, deadline - time.monotonic()))
    if box:
        return box[0]
    if proc.poll() is not None:
        return {"event": "error", "error": f"exited (code {proc.returncode})"}
    return {"event": "error", "error": "not ready in time"}


if __name__ == "__main__":
    sys.exit(router_main())
