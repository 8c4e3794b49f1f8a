"""``ldt run``: start the links and every node of a scenario, watch them, stop them all, keep the results.

Start: every node process is started at once and loads its code (seconds of imports each:
zenoh, SUMO, torch, pandas) beside the others, then waits for ``start`` on stdin
(``testbed.nodes.runtime.START_GATE_ENV``). Each is told ``start`` once the nodes it connects to
are ready (``START_STAGES``): the world processes (SUMO; they fast-forward the warm-up) and the
cloud (the control plane's router) at once; the links process (every relay, following the CAVs'
poses on the world bus) once the worlds are ready; the RSUs (world bus, backhaul relay to the
cloud) once the links and the cloud are; the CAV processes (their radios' relays to the RSUs; the
first CAV probes its Wi-Fi link's capacity here, before the drive) once the RSUs are. A node that
exits before it is ready fails the run, whichever stage is waited on (``run.json``'s ``startup``:
when each node loaded, was told ``start`` and was ready). Then ``go``: the worlds step in real
time for ``duration_s``. Faults of the scenario fire at their times. When the worlds are done,
the nodes are stopped in reverse order (``stop`` on stdin, then SIGTERM, then SIGKILL after a
grace period), tables killed nodes left behind are converted, and the summary is computed and
printed.

On Ctrl-C, SIGTERM or a child that died without being told to, the same stop
runs: every child is stopped, everything measured so far is kept, the run
folder says how the run ended (``run.json``: ``status``). Children also die
with the orchestrator (``PR_SET_PDEATHSIG``), so even a SIGKILL of ``ldt
run`` leaves no node behind.

The run folder::

    RUN/run.json            scenario (with the values the run used: scenario_as_run), versions, seeds,
                            host, orchestrator pid, start-up times, status, summary
    RUN/plan.json           what every node was told (ports, endpoints, seeds, each link's resolved
                            profile with its sha256: testbed.runs.plan)
    RUN/logs/<node>.log     each process's log (and .stderr)
    RUN/links/<link>.parquet  per-packet log of every link; counters.json
    RUN/tables/<table>/<node>.parquet  measurements (cp_rx, cp_tx, downloads, ...)
    RUN/store/<rsu>/        the bundles each RSU served, signed
    RUN/keys/cp/            the CP root's and each RSU's certificate (testbed.nodes.cp_auth; each RSU's
                            signing key reaches it over a socket, never a file: testbed.nodes.pki)
    RUN/keys/operator.pub   the key the CAVs trusted (a run folder never holds a private key:
                            one made for the run lives in memory only)
    RUN/keys/bus/           on a closed bus: the run CA's and every node's certificate (public);
                            their private keys and passwords live in this process's memory
                            (testbed.nodes.pki.MemorySecrets) and each node's own in that node's
                            (handed over on an inherited socket, the node non-dumpable): none is
                            ever written to a file system

Anything that goes wrong once the run folder exists (bad input found while staging, a stop
request at any moment, a second one during the stop, a crashed node, a full disk) ends in
``run.json`` with the status and one line of error; a stop request before it exists leaves
nothing. The cloud is the control plane only: when it dies the run goes on (``notes``,
``nodes_lost`` in run.json). An RSU that re-executes itself after a freeze keeps its pid, so
its handle, signals and faults hold; it says so (``restart``, then ``ready`` again), and
run.json records each one (``restarts``: when, the freeze, when it was ready again; ``notes``).
The plan's ports are reserved host-wide (``bus.reserve_ports``) and given back at the end.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import errno
import json
import os
import platform
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from testbed.bundles.signing import load_private_key, load_public_key
from testbed.bundles.tuf_repo import Expiry, TufKeys, publish_store
from testbed.config import find_data, json_default
from testbed.errors import UserError
from testbed.interrupts import StopSignals
from testbed.net.realtime import load_config as load_realtime
from testbed.nodes import bus, cp_auth, isolation, pki
from testbed.nodes.faults import FaultAction, FaultSchedule
from testbed.nodes.hosts import Routers
from testbed.nodes.runtime import START_GATE_ENV
from testbed.runs.plan import (
    BusPlan,
    CavPlan,
    CpPlan,
    DownloadPlan,
    DrivePlan,
    FaultPlan,
    LimitsPlan,
    LinkPlan,
    Plan,
    RsuPlan,
    resolve_link_profile,
    twin_plan,
)
from testbed.runs.scenario import LINK_ROLES, Scenario
from testbed.runs.tables import TABLES_DIR, finalize

__all__ = ["make_plan", "run_scenario", "RunResult"]

#: the most a node may take from its ``start`` to its ``ready`` (s); its loading before the
#: ``start`` overlaps the earlier stages and is not counted
READY_TIMEOUT_S = {"world": 180.0, "links": 30.0, "cloud": 30.0, "rsu": 60.0, "cav": 60.0, "tap": 60.0}
#: the links process's ready timeout grows by this per link: with 100 CAVs (301 links) on 2 cores its
#: relays were up ~50 s after it loaded, past the 30 s
LINKS_READY_S_PER_LINK = 0.25
#: how long the stop waits for SIGKILLed nodes to be reaped, all together (``_stop_children``)
KILLED_REAP_S = 60.0
#: which roles are told ``start`` together, in order: a stage starts once every node of the
#: previous ones is ready (what each stage connects to: the module's docstring)
START_STAGES: tuple[tuple[str, ...], ...] = (("world", "cloud"), ("links",), ("rsu",), ("cav", "tap"))
STOP_GRACE_S = 8.0


class RunFailed(UserError):
    exit_code = 1


# ----------------------------------------------------------------------------- the plan


def _port(endpoint: str) -> int:
    """The port of ``tcp/127.0.0.1:N`` or ``udp/127.0.0.1:N?rel=1``."""
    return int(endpoint.split("?")[0].rsplit(":", 1)[1])


def make_plan(scn: Scenario, run_dir: Path, pcap: bool = False, live_world: int | None = None) -> Plan:
    """Everything the nodes need, with fresh loopback ports and each link's resolved profile
    (written to RUN/plan.json; ``testbed.runs.plan`` says what each field means). ``pcap``: every link
    also writes a pcap of what it carried (``Plan.links_pcap``). ``live_world``: the first world's port
    for a user's TraCI client (``Plan.live_world_port``)."""
    tcp, udp = bus.free_port, bus.free_udp_port
    ep = bus.endpoint
    stream = "tls" if scn.bus == "closed" else "tcp"  # zenoh's TCP endpoints: TLS on a closed bus
    cloud_port = tcp()
    profiles = {role: resolve_link_profile(scn.links.of(role)) for role in LINK_ROLES}
    rsus: dict[str, RsuPlan] = {}
    cavs: dict[str, CavPlan] = {}
    links: list[LinkPlan] = []
    quic = scn.download.transport == "quic"

    def link(name: str, role: str, seed: int, udp_pairs=(), tcp_pairs=(), follow_cav: str | None = None) -> None:
        links.append(LinkPlan(name=name, role=role, profile=profiles[role], seed=seed,
                              udp=tuple(tuple(p) for p in udp_pairs), tcp=tuple(tuple(p) for p in tcp_pairs),
                              follow_cav=follow_cav))

    for i, r in enumerate(scn.rsus):
        world_port, cp_port, agents_port, direct_port, backhaul = tcp(), udp(), tcp(), tcp(), tcp()
        quic_port = udp() if quic else None
        world_seed = r.world_seed if r.world_seed is not None else scn.seed * 1000 + i
        replay: dict = {}
        if r.traffic == "replay":  # the log is resolved and checked here, before any node starts
            from testbed.twin.replay import ReplayWorld, ensure_replay_log

            log = str(Path(r.traffic_log).expanduser().resolve()) if r.traffic_log else \
                str(ensure_replay_log(r.intersection, world_seed))
            with ReplayWorld(r.intersection, log) as rw:
                replay = {"traffic_log": log, "traffic_log_sha256": rw.sha256}
        rsus[r.id] = RsuPlan(
            id=r.id, numeric_id=i + 1, intersection=r.intersection, density=r.density,
            seed=world_seed, world_listen=ep(stream, world_port),
            world_connect=ep(stream, world_port), cp_listen=ep("udp", cp_port),
            agents_listen=ep(stream, agents_port), direct_listen=ep(stream, direct_port),
            quic_listen=ep("udp", quic_port, reliable_udp=True) if quic else None,
            backhaul_connect=ep(stream, backhaul), store=str(run_dir / "store" / r.id),
            agents_source=r.agents, traffic=r.traffic, **replay,
            twin=twin_plan(r.twin) if r.twin is not None else None)  # a folder of one's own: what it holds
        link(f"{r.id}.backhaul", "backhaul", scn.seed * 7919 + i,
             tcp_pairs=[(f"127.0.0.1:{backhaul}", f"127.0.0.1:{cloud_port}")])
    from testbed.rl.env import range_centre

    # the local range's centre per RSU, the one rule the world's pass follows too (world_node)
    centres = {rid: range_centre(r.intersection, scn.drive.range_reference) for rid, r in rsus.items()}
    first_of: set[str] = set()
    for j, c in enumerate(scn.cavs):
        rsu = rsus[c.rsu]
        wifi_udp, wifi_tcp, mm, cell = udp(), tcp(), (udp() if quic else tcp()), tcp()
        rsu_cp, rsu_agents = _port(rsu.cp_listen), _port(rsu.agents_listen)
        first = c.rsu not in first_of
        first_of.add(c.rsu)
        cavs[c.id] = CavPlan(
            id=c.id, rsu=c.rsu, intersection=rsu.intersection, direction=c.direction,
            approach=c.approach, depart_s=c.depart_s, start_before_m=c.start_before_m,
            speed_kmh=c.speed_kmh, time_of_day=c.time_of_day, weather=c.weather, drive=c.drive,
            agent=c.agent, agent_intersection=c.agent_intersection, episode=c.episode, stopped_car_m=c.stopped_car_m,
            start_before_range_m=c.start_before_range_m, seed=scn.seed * 100_003 + j,
            wifi_connect=ep("udp", wifi_udp), wifi_tcp_connect=ep(stream, wifi_tcp),
            mmwave_connect=ep("udp", mm, reliable_udp=True) if quic else ep(stream, mm),
            cellular_connect=ep(stream, cell), probe=first and j == 0,
            direct_connect=rsu.direct_listen if (first and scn.cp.direct_mirror) else None,
            range_centre=centres[c.rsu])
        base = scn.seed * 104_729 + 10 * j
        link(f"{c.id}.wifi", "wifi", base + 1, follow_cav=c.id,
             udp_pairs=[(f"127.0.0.1:{wifi_udp}", f"127.0.0.1:{rsu_cp}")],
             tcp_pairs=[(f"127.0.0.1:{wifi_tcp}", f"127.0.0.1:{rsu_agents}")])
        if quic:
            link(f"{c.id}.mmwave", "mmwave", base + 2, follow_cav=c.id,
                 udp_pairs=[(f"127.0.0.1:{mm}", f"127.0.0.1:{_port(rsu.quic_listen)}")])
        else:
            link(f"{c.id}.mmwave", "mmwave", base + 2, follow_cav=c.id,
                 tcp_pairs=[(f"127.0.0.1:{mm}", f"127.0.0.1:{rsu_agents}")])
        link(f"{c.id}.cellular", "cellular", base + 3,
             tcp_pairs=[(f"127.0.0.1:{cell}", f"127.0.0.1:{cloud_port}")])
    ids = list(cavs)
    groups = [tuple(ids[k:k + scn.cavs_per_process]) for k in range(0, len(ids), scn.cavs_per_process)]
    return Plan(
        run_dir=str(run_dir), scenario=scn.name, seed=scn.seed, duration_s=scn.duration_s, warmup_s=scn.warmup_s,
        cloud_listen=ep(stream, cloud_port), trust=str(run_dir / "keys" / "operator.pub"),
        cp=CpPlan(**dataclasses.asdict(scn.cp)),
        download=DownloadPlan(**{**dataclasses.asdict(scn.download), "prefer": tuple(scn.download.prefer)}),
        drive=DrivePlan(**dataclasses.asdict(scn.drive)),
        rsus=rsus, cavs=cavs, links=tuple(links),
        cav_processes={f"cavs-{n + 1}" if scn.cavs_per_process > 1 else g[0]: g for n, g in enumerate(groups)},
        faults=tuple(FaultPlan(**dataclasses.asdict(f)) for f in scn.faults),
        bus=BusPlan(mode=scn.bus),
        links_realtime=load_realtime(scn.links.realtime), limits=LimitsPlan(**dataclasses.asdict(scn.limits)),
        links_pcap=pcap, live_world_port=live_world)


def _resolve_agents_dir(path: str) -> Path:
    # as given (from the current folder), then $LDT_HOME, then the shipped agents; not found: every place named
    return find_data(path, "agents folder", folder=True)


def _bundles_of(rsu: RsuPlan) -> list[Path]:
    src = _resolve_agents_dir(rsu.agents_source)
    return sorted(p for p in src.iterdir() if (p / "manifest.json").is_file())


def check_inputs(scn: Scenario, plan: Plan) -> None:
    """What ``stage_store`` needs, checked before the run folder is made: each refusal is one line
    naming the scenario key (a missing key file was a traceback)."""
    if scn.operator_key:
        priv = Path(scn.operator_key)
        if not priv.is_file():
            raise UserError(f"{scn.source}: security.operator_key: {priv} does not exist")
        load_private_key(priv)  # a file that is no key: its own one-line error
        if not priv.with_suffix(".pub").is_file():
            raise UserError(f"{scn.source}: security.operator_key: {priv}: its public key "
                            f"{priv.with_suffix('.pub')} does not exist")
    if scn.trust_key:
        if not Path(scn.trust_key).is_file():
            raise UserError(f"{scn.source}: security.trust_key: {scn.trust_key} does not exist")
        load_public_key(scn.trust_key)
    served = {rid: [b.name for b in _bundles_of(rsu)] for rid, rsu in plan.rsus.items()}
    for i, cav in enumerate(scn.cavs):
        if cav.agent not in ("auto", "none") and cav.agent not in served[cav.rsu]:
            raise UserError(f"{scn.source}: cavs[{i}].agent: {cav.agent!r} is not a bundle {cav.rsu} serves "
                            f"(it has: {', '.join(served[cav.rsu]) or 'none'})")


def stage_store(plan: Plan, scn: Scenario, run_dir: Path) -> tuple[Plan, dict[str, list[str]]]:
    """Copy each RSU's bundles into the run folder and publish their TUF metadata (``RUN/store/<rsu>/tuf/``).

    The operator key signs every role (``testbed.bundles.tuf_repo``). A run folder never holds a
    private key: the signers live in memory for the staging only; without
    ``security.operator_key`` the operator key is made in memory too and only its public half is
    written (``keys/operator.pub``); a run killed at any moment leaves no key behind. The CAVs
    start from ``keys/root.json`` (``plan.trust_root``) and pin ``plan.trust``. Returns the plan
    and the bundles staged per RSU."""
    keys = run_dir / "keys"
    keys.mkdir(parents=True, exist_ok=True)
    if scn.operator_key:
        priv_path = Path(scn.operator_key)
        key = load_private_key(priv_path)
        shutil.copyfile(priv_path.with_suffix(".pub"), keys / "operator.pub")
    else:
        key = Ed25519PrivateKey.generate()
        (keys / "operator.pub").write_bytes(key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    signers = TufKeys.generate(key)
    expiry = Expiry(timestamp_s=plan.download.timestamp_expiry_s, snapshot_s=plan.download.timestamp_expiry_s,
                    targets_s=plan.download.targets_expiry_s)
    now = _dt.datetime.now(_dt.UTC)  # one signing time: every store's root is the same bytes
    staged: dict[str, list[str]] = {}
    root = b""
    for rid, rsu in plan.rsus.items():
        dst = Path(rsu.store)
        dst.mkdir(parents=True, exist_ok=True)
        staged[rid] = []
        for bundle in _bundles_of(rsu):
            target = dst / bundle.name
            shutil.copytree(bundle, target, dirs_exist_ok=True)
            sig = target / "manifest.sig"  # TUF vouches for the image; an old detached signature is dropped
            if sig.exists():
                sig.unlink()
            staged[rid].append(bundle.name)
        # numbered by the staging time (s): with a kept operator key, a CAV state folder that outlives
        # runs sees versions go forward from run to run (testbed.bundles.tuf_repo)
        files = publish_store(dst, signers, chunk_size=plan.download.chunk_kib * 1024, expiry=expiry, now=now,
                              version=max(1, int(now.timestamp())))
        root = files["root.json"]
    (keys / "root.json").write_bytes(root)
    plan = dataclasses.replace(plan, trust_root=str(keys / "root.json"))
    if scn.trust_key:  # the CAVs trust another key than the one that signed (a refusal test)
        shutil.copyfile(scn.trust_key, keys / "trusted.pub")
        plan = dataclasses.replace(plan, trust=str(keys / "trusted.pub"))
    return plan, staged


#: the scenario's top-level values a caller may change on the parsed scenario (``ldt run --duration``,
#: an experiment's names and seeds): run.json's ``scenario`` says the ones the run used
RUN_KEYS = ("name", "seed", "duration_s", "warmup_s", "cavs_per_process", "isolation")


def scenario_as_run(scn: Scenario) -> tuple[dict, dict]:
    """run.json's ``scenario`` and ``scenario_overrides``: the mapping as given, with each of
    ``RUN_KEYS`` the run used otherwise than the mapping says (or than its default, where the
    mapping leaves it out) put in; the overrides name each, ``{"scenario": given, "run": used}``.
    Without it, ``--duration 40`` on a 25 s scenario left run.json saying 25."""
    defaults = {f.name: f.default for f in dataclasses.fields(Scenario)}
    data, overrides = dict(scn.raw), {}
    for key in RUN_KEYS:
        given, used = data.get(key, defaults[key]), getattr(scn, key)
        if given != used:
            overrides[key] = {"scenario": None if given is dataclasses.MISSING else given, "run": used}
            data[key] = used
    return data, overrides


def plan_ports(plan: Plan) -> list[int]:
    """Every loopback port the plan reserved (``bus.reserve_ports``): given back when the run ends."""
    return sorted({int(m) for m in re.findall(r"127\.0\.0\.1:(\d+)", plan.to_json())})


# ----------------------------------------------------------------------------- children


@dataclass
class Child:
    id: str
    role: str
    proc: subprocess.Popen
    events: queue.Queue[dict]
    ready: threading.Event = field(default_factory=threading.Event)
    done: threading.Event = field(default_factory=threading.Event)
    #: monotonic times: the process started, its code loaded (``loaded``), ``start`` told, ``ready``
    started_t: float = field(default_factory=time.monotonic)
    loaded_t: float | None = None
    start_t: float | None = None
    ready_t: float | None = None
    last: dict = field(default_factory=dict)
    expected_exit: bool = False
    killed_by_fault: bool = False


def node_argv(role: str, node_id: str, plan_path: Path, extra: list[str] = ()) -> list[str]:
    """The command line of one node process (``ldt node``; the tests put their stand-in nodes here)."""
    return [sys.executable, "-m", "testbed.cli", "node", role, "--plan", str(plan_path), "--id", node_id, *extra]


def _start_child(role: str, node_id: str, plan_path: Path, run_dir: Path, events: queue.Queue,
                 extra: list[str] = (), netns: isolation.NetnsRun | None = None,
                 secrets: bytes | None = None) -> Child:
    """``netns``: the node starts in its own network namespace (``--isolation netns``). ``secrets``:
    the node's own secrets (``pki.MemorySecrets.bundle``), handed over on an inherited socket
    (``pki.hand_over``; its number in ``pki.SECRETS_FD_ENV``), never a path, argv or the environment."""
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    stderr = open(logs / f"{node_id}.stderr", "wb")
    argv = node_argv(role, node_id, plan_path, list(extra))
    pass_fds: tuple[int, ...] = ()
    netns_env: dict[str, str] = {}
    if netns is not None:
        argv, pass_fds, netns_env = netns.argv(node_id, argv)
    # LDT_ORCHESTRATOR_PID: a node whose parent is already gone when it arms PR_SET_PDEATHSIG stops
    # START_GATE_ENV: the node loads its code, then waits for ``start`` (testbed.nodes.runtime)
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", LDT_ORCHESTRATOR_PID=str(os.getpid()),
               **{START_GATE_ENV: "1"}, **netns_env)
    env.pop(pki.SECRETS_FD_ENV, None)
    secrets_fd = None
    if secrets is not None:
        secrets_fd = pki.hand_over(secrets)
        pass_fds = (*pass_fds, secrets_fd)
        env[pki.SECRETS_FD_ENV] = str(secrets_fd)
    proc = None
    try:
        proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=stderr, env=env,
                                start_new_session=True, text=True, bufsize=1, pass_fds=pass_fds)
        child = Child(node_id, role, proc, events)
    except BaseException:
        # a stop (Ctrl-C, SIGTERM) landing here would leave a node the caller never heard of: its own
        # session, so no group signal reaches it, alive until its parent-death signal fires
        if proc is not None:
            proc.kill()
            proc.wait()
        raise
    finally:
        stderr.close()
        if secrets_fd is not None:  # the child has its copy (or none was started): ours goes
            os.close(secrets_fd)

    def reader() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            child.last = ev
            if ev.get("event") == "loaded":
                child.loaded_t = time.monotonic()
            elif ev.get("event") == "ready":
                if child.ready_t is None:
                    child.ready_t = time.monotonic()
                child.ready.set()
            elif ev.get("event") == "done":
                child.done.set()
            events.put(ev)
        events.put({"event": "exit", "node": node_id})

    threading.Thread(target=reader, daemon=True, name=f"read-{node_id}").start()
    return child


def _tell(child: Child, line: str) -> None:
    try:
        assert child.proc.stdin is not None
        child.proc.stdin.write(line + "\n")
        child.proc.stdin.flush()
    except (BrokenPipeError, OSError, ValueError):
        pass


def _log_tail(run_dir: Path, node_id: str, lines: int = 8) -> str:
    out = []
    for suffix in (".stderr", ".log"):
        p = run_dir / "logs" / f"{node_id}{suffix}"
        if p.is_file():
            text = p.read_text(encoding="utf-8", errors="replace").strip().splitlines()
            out.extend(text[-lines:])
    return "\n    ".join(out[-lines:])


def ready_timeout_s(role: str, plan: Plan) -> float:
    """How long a node of ``role`` may take from its start to ``ready``: the links process's time grows
    with its links (each a relay and, under netns, a TUN pair)."""
    extra = LINKS_READY_S_PER_LINK * len(plan.links) if role == "links" else 0.0
    return READY_TIMEOUT_S[role] + extra


def _stop_children(children: list[Child], grace_s: float = STOP_GRACE_S,
                   reap_s: float = KILLED_REAP_S) -> list[str]:
    """Stop in reverse start order: ``stop`` on stdin, SIGTERM, then SIGKILL; reap all.

    A killed process can take long to go: its kernel tears down what it held (a links process of
    100 CAVs, 302 TUN pairs, took longer than 5 s). Waiting on it never raises: the run's own
    cleanup (routers, namespaces, secrets, run.json with the real error) must follow whatever
    happens here. Returns the ids still not reaped ``reap_s`` after their SIGKILL."""
    for child in reversed(children):
        if child.proc.poll() is None:
            child.expected_exit = True
            try:
                child.proc.send_signal(signal.SIGCONT)  # a stalled node must hear the stop
            except OSError:
                pass
            _tell(child, "stop")
    deadline = time.monotonic() + grace_s / 2
    for child in reversed(children):
        try:
            child.proc.wait(timeout=max(0.05, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s / 2
    killed: list[Child] = []
    for child in reversed(children):
        try:
            child.proc.wait(timeout=max(0.05, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.proc.kill()
            killed.append(child)
    deadline = time.monotonic() + reap_s
    unreaped = []
    for child in killed:
        try:
            child.proc.wait(timeout=max(0.05, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            unreaped.append(child.id)
    for child in children:
        for stream in (child.proc.stdin, child.proc.stdout):
            try:
                stream and stream.close()
            except OSError:
                pass
    return unreaped


# ----------------------------------------------------------------------------- the run


@dataclass
class RunResult:
    run_dir: Path
    status: str
    summary: dict
    error: str = ""


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("ldt-testbed", "eclipse-zenoh", "eclipse-sumo", "torch", "numpy", "cryptography"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def default_run_dir(scn: Scenario) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{scn.name}-{stamp}"


def _write_json_file(path: Path, data: dict) -> None:
    """``path`` whole or not at all (written aside, renamed over it); on a full disk, where the aside
    copy cannot be made, rewritten in place (the old file's space is the new one's)."""
    text = json.dumps(data, indent=1, default=json_default)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.errno != errno.ENOSPC or not path.is_file():
            raise
        with open(path, "r+", encoding="utf-8") as fh:
            fh.truncate(0)
            fh.write(text)


def _os_error_line(exc: OSError, what: str) -> str:
    """One line for a failed file operation: what, the file, the system's words (no traceback)."""
    where = f" {exc.filename}" if exc.filename else ""
    hint = " (the disk is full)" if exc.errno == errno.ENOSPC else ""
    return f"{what}:{where}: {exc.strerror or exc}{hint}"


def _check_out(run_dir: Path) -> None:
    """``--out`` problems as one line, before anything is made."""
    if run_dir.exists() and not run_dir.is_dir():
        raise UserError(f"run folder {run_dir} is a file, not a folder; give another --out")
    if run_dir.is_dir() and any(run_dir.iterdir()):
        raise UserError(f"run folder {run_dir} exists and is not empty; give another --out")
    parent = next((p for p in (run_dir, *run_dir.parents) if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise UserError(f"run folder {run_dir}: {parent} is a file, not a folder; give another --out")


def _finalize_tables(run_dir: Path) -> str:
    """Convert the JSON lines killed nodes left; '' or one line saying what could not be written.

    On a full disk the JSON lines stay (``testbed.runs.reader`` reads them): a Parquet file beside
    its JSON lines is one whose writing was cut (the lines are removed only once it is whole), so
    it goes and the rows are read once, from the lines."""

    err = ""
    try:
        finalize(run_dir)
    except OSError as exc:
        err = _os_error_line(exc, "the tables could not be converted to Parquet") + \
            f"; the measured rows stay readable in {run_dir / TABLES_DIR}/*/*.jsonl"
    for jsonl in (run_dir / TABLES_DIR).glob("*/*.jsonl"):
        jsonl.with_suffix(".parquet").unlink(missing_ok=True)
    return err


def run_scenario(scn: Scenario, run_dir: Path | None = None, progress: bool = True,
                 echo=print, cancel: threading.Event | None = None, pcap: bool = False,
                 live_world: int | None = None, tap: Sequence[tuple[str, str]] = ()) -> RunResult:
    """Run ``scn`` in real time. ``cancel``: set from another thread, it stops the run as Ctrl-C
    would (status ``interrupted``): how the experiment stops runs it drives from threads. ``pcap``:
    each link writes ``RUN/links/<link>.pcap`` too (``ldt run --pcap``). ``live_world``: the worlds take
    a user's TraCI client from that port on (``ldt run --live-world``). ``tap``: the bus tap's sinks,
    (kind, arg) pairs of ``testbed.nodes.tap.SINK_FACTORIES`` (``ldt run --mcap FILE``: ``("mcap", FILE)``):
    with any, the read-only tap node runs beside the others (``_start_tap``).

    Whatever happens once the run folder exists (bad input found while staging, a stop request,
    a crashed node, a full disk), ``run.json`` ends with the run's status and the nodes are
    stopped; a stop request during that final sequence is kept for its end (``StopSignals``
    ``once``), then raised as KeyboardInterrupt unless the run already ended ``interrupted``."""
    from testbed.nodes.summary import summarize

    def check_cancel() -> None:
        if cancel is not None and cancel.is_set():
            raise KeyboardInterrupt

    run_dir = Path(run_dir or default_run_dir(scn)).resolve()
    _check_out(run_dir)
    if scn.hosts and scn.isolation != "netns":
        raise UserError("the scenario's hosts are network namespaces: they need --isolation netns, not "
                        f"{scn.isolation}")
    if scn.hosts and tap:
        raise UserError("--mcap/--view with namespace hosts: the bus tap is not placed on a host yet; "
                        "record a run on one host")
    if scn.isolation == "netns":  # before anything is made: one line where root or /dev/net/tun is missing
        why = isolation.missing_privileges()
        if why:
            raise UserError(why)
        if live_world is not None:
            raise UserError("--live-world with --isolation netns: the world's TraCI port would be inside its "
                            "namespace, out of your client's reach; use the socket relays")
        if any(kind == "view" for kind, _ in tap):
            raise UserError("--view with --isolation netns: the view's server would listen inside the tap's "
                            "namespace, out of your browser's reach; use --mcap, or the socket relays")
    plan = make_plan(scn, run_dir, pcap=pcap, live_world=live_world)
    ports = plan_ports(plan)
    if scn.isolation == "netns":
        try:
            plan = isolation.isolate_plan(plan, tap=bool(tap), hosts=scn.hosts)
        except BaseException:
            bus.release_ports(ports)
            raise
    try:
        check_inputs(scn, plan)
    except BaseException:
        bus.release_ports(ports)
        raise
    created = not run_dir.exists()
    events: queue.Queue = queue.Queue()
    children: list[Child] = []
    status, error = "failed", ""
    go_ns = None
    faults: FaultSchedule | None = None  # the time faults, once the drive has begun
    meta: dict | None = None
    user_error: UserError | None = None
    lost: list[dict] = []  # nodes the run goes on without (the cloud): logged and counted
    stop_signals = StopSignals(signal.SIGINT, signal.SIGTERM, once=True).install()
    display = _Display(progress, echo, scn.duration_s)
    secrets: pki.MemorySecrets | None = None
    secrets_folder: pki.RunSecrets | None = None
    netns_run: isolation.NetnsRun | None = None
    routers = None  # the namespace hosts' zenoh routers (testbed.nodes.hosts)
    try:
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise UserError(f"run folder {run_dir}: a part of its path is a file; give another --out") from None
        except OSError as exc:
            raise UserError(_os_error_line(exc, f"run folder {run_dir} cannot be made") + "; give another --out") \
                from None
        scenario, overrides = scenario_as_run(scn)
        meta = {
            "scenario": scenario, "scenario_overrides": overrides, "scenario_source": scn.source,
            "seed": scn.seed, "versions": _versions(),
            "host": {"hostname": socket.gethostname(), "platform": platform.platform(), "cpus": os.cpu_count()},
            "started": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"), "agents_served": {},
            "status": "running",
            # who runs it, where: a reader that finds "running" can tell that this process died (kill -9)
            "orchestrator_pid": os.getpid(), "orchestrator_host": socket.gethostname(),
            # which traffic each RSU's world runs: reactive SUMO, or a replayed log (and its sha256)
            "traffic": {rid: {"traffic": r.traffic, "world_seed": r.seed, "log": r.traffic_log,
                              "log_sha256": r.traffic_log_sha256} for rid, r in plan.rsus.items()},
            # which isolation made the run: socket relays, or a network namespace per node
            "isolation": {"mode": plan.isolation},
        }
        _write_json_file(run_dir / "run.json", meta)
        # the bus's private keys and passwords: in this process's memory only; each node gets its own
        # over a socket when it starts (pki.hand_over), and they are forgotten when the run ends
        secrets = pki.MemorySecrets(run_dir.name)
        plan = bus.stage_bus(plan, secrets, valid_s=scn.warmup_s + scn.duration_s + 3600.0)
        # CP signed per message: a CP root, each RSU's certificate (public) and key (to the secrets)
        plan = cp_auth.stage_plan(plan, secrets, time.time(), valid_s=scn.warmup_s + scn.duration_s + 3600.0)
        if os.environ.get(pki.SECRETS_BASE_ENV):  # tests that play a node of the run from outside
            secrets_folder = pki.RunSecrets.create(run_dir.name)
            for name in secrets.names():
                secrets_folder.write(name, secrets.read(name))
            plan = dataclasses.replace(plan, secrets_dir=str(secrets_folder.dir))
        plan, staged = stage_store(plan, scn, run_dir)
        meta["agents_served"] = staged
        plan_path = plan.write(run_dir)  # written after staging: it may name another trusted key
        _write_json_file(run_dir / "run.json", meta)

        if plan.isolation == "netns":  # every namespace, the harness and the links' TUN devices
            netns_run = isolation.NetnsRun.make(plan)
            meta["isolation"] = netns_run.meta()
            _write_json_file(run_dir / "run.json", meta)
            if plan.hosts:  # each host's router, up and on the backbone, its clock probed, before any node
                routers = Routers.start(plan, plan_path, netns_run.ns, run_dir / "logs", secrets=secrets)
                meta["hosts"] = routers.meta(plan)
                _write_json_file(run_dir / "run.json", meta)

        def start(role: str, node_id: str, extra: list[str] = ()) -> Child:
            # the node's own secrets only: its bus key, password and dictionary (an RSU: its CP key too)
            mine = pki.identity_secrets(pki.identity_name(role, node_id))
            mine += [cp_auth.key_name(node_id)] if role == "rsu" else []
            child = _start_child(role, node_id, plan_path, run_dir, events, list(extra), netns=netns_run,
                                 secrets=secrets.bundle(mine))
            children.append(child)
            return child

        def wait_ready(group: list[Child]) -> None:
            """Every node of ``group`` ready; any node started that exits first fails the run (one
            still loading, of a later stage, too)."""
            for child in group:
                timeout_s = ready_timeout_s(child.role, plan)
                deadline = time.monotonic() + timeout_s
                while not child.ready.is_set():
                    for c in children:
                        if not c.ready.is_set() and c.proc.poll() is not None:
                            raise RunFailed(f"{c.id} exited (code {c.proc.returncode}) before it was ready:\n"
                                            f"    {_log_tail(run_dir, c.id)}")
                    if time.monotonic() > deadline:
                        raise RunFailed(f"{child.id} was not ready within {timeout_s:.0f} s; "
                                        f"its log: {run_dir / 'logs' / (child.id + '.log')}")
                    _drain(events, display)
                    check_cancel()
                    time.sleep(0.05)
                display.ready(child.id)

        display.note(f"run folder {run_dir}")
        t_spawn = time.monotonic()
        _start_tap(start, tap)
        worlds = [start("world", f"world-{rid}") for rid in plan.rsus]
        links = start("links", "links")
        if netns_run is not None:
            netns_run.handed_over()  # the TUN devices live as long as the links process
        start("cloud", "cloud")
        for rid in plan.rsus:
            start("rsu", rid)
        for pid, ids in plan.cav_processes.items():
            start("cav", pid, ["--cavs", ",".join(ids)])
        display.start_up(sum(1 for c in children if any(c.role in stage for stage in START_STAGES)))
        for stage in START_STAGES:
            group = [c for c in children if c.role in stage]
            for child in group:
                child.start_t = time.monotonic()
                _tell(child, "start")
            wait_ready(group)
        by_id = {c.id: c for c in children}
        cav_process_of = {cav: pid for pid, ids in plan.cav_processes.items() for cav in ids}
        for w in worlds:
            _tell(w, "go")
        go_ns = time.time_ns()
        t_go = time.monotonic()
        meta["startup"] = startup_times(children, t_spawn, t_go)
        display.start()
        faults = FaultSchedule(scn.faults, by="time")  # the links process fires the byte faults itself

        def fire(a: FaultAction, now: float) -> None:
            """One action of the schedule: a signal to a node's process, or an outage told to the links."""
            if a.kind in ("outage_on", "outage_off"):
                on = a.kind == "outage_on"
                _tell(links, f"outage {a.link} {'on' if on else 'off'}")
                display.fired.append({"t_ns": time.time_ns(), "kind": "outage", "link": a.link, "on": on})
                if on:
                    display.note(f"fault at {now:.1f} s: {a.link} outage")
                return
            target = by_id.get(a.node or "") or by_id.get(cav_process_of.get(a.node or "", ""))
            if target is None or target.proc.poll() is not None:
                return
            if a.kind == "kill":
                target.killed_by_fault = True
                target.proc.kill()
                display.fired.append({"t_ns": time.time_ns(), "kind": "kill", "node": target.id})
                display.note(f"fault at {now:.1f} s: killed {target.id}")
            else:  # a stall: the process frozen (SIGSTOP), as a CPU hog or a hung node would be, then SIGCONT
                stop = a.kind == "stop"
                target.proc.send_signal(signal.SIGSTOP if stop else signal.SIGCONT)
                display.fired.append({"t_ns": time.time_ns(), "kind": "stall", "node": target.id, "on": stop})
                if stop:
                    display.note(f"fault at {now:.1f} s: stalled {target.id}")

        while not all(w.done.is_set() for w in worlds):
            now = time.monotonic() - t_go
            for action in faults.poll(now):
                fire(action, now)
            for child in children:
                if child.proc.poll() is None or child.expected_exit or child.killed_by_fault:
                    continue
                if child.role == "cloud":  # the control plane: RSUs and CAVs carry on with what they have
                    child.expected_exit = True
                    lost.append({"node": child.id, "code": child.proc.returncode, "t_ns": time.time_ns(),
                                 "run_t": round(now, 3)})
                    display.note(f"{child.id} died (code {child.proc.returncode}) at {now:.1f} s; the nodes carry "
                                 "on without it")
                    continue
                raise RunFailed(f"{child.id} died (code {child.proc.returncode}) during the run:\n"
                                f"    {_log_tail(run_dir, child.id)}")
            _drain(events, display)
            display.update(now)
            check_cancel()
            time.sleep(0.05)
        if netns_run is not None:  # the devices' own counters and the routes, before the stop
            meta["isolation"]["at_end_of_drive"] = {"t_ns": time.time_ns(), "namespaces": netns_run.snapshot()}
        status = "completed"
    except KeyboardInterrupt:
        status, error = "interrupted", "interrupted (Ctrl-C or SIGTERM)"
        display.note("interrupted: stopping every node")
    except RunFailed as exc:
        status, error = "failed", str(exc)
        display.note(f"failed: {exc}")
    except UserError as exc:  # bad input found once the folder existed: the run failed, the line is the error
        status, error, user_error = "failed", str(exc), exc
    except OSError as exc:  # a full disk, a folder made read-only under the run
        status, error = "failed", _os_error_line(exc, "the run folder could not be written")
        display.note(f"failed: {error}")
    finally:
        stop_signals.defer()  # the stop, the tables and the summary run to their end
        display.stop(finished=status == "completed")
        if faults is not None:  # a stalled node resumes and an outage ends before the stop is told
            for action in faults.undo(time.monotonic() - t_go):
                fire(action, time.monotonic() - t_go)
        unreaped = _stop_children(children)
        if routers is not None:  # the nodes are gone: their hosts' routers go
            routers.stop()
        if netns_run is not None:  # every node is gone: the namespaces go with these descriptors
            netns_run.close()
        if secrets is not None:  # every node is gone: no private key is needed any more
            secrets.remove()
        if secrets_folder is not None:
            secrets_folder.remove()
        _drain(events, display)  # the last events (a restart's ready) before run.json is written
        if meta is None:  # stopped before run.json: leave nothing
            if created:
                shutil.rmtree(run_dir, ignore_errors=True)
        else:
            table_error = _finalize_tables(run_dir)
            if table_error and status != "failed":
                status, error = "failed", table_error
            elif table_error:
                error = f"{error}; {table_error}"
            summary: dict = {}
            try:
                summary = summarize(run_dir)
            except Exception as exc:  # noqa: BLE001 - a summary bug must not lose the run folder
                summary = {"error": f"summary failed: {exc!r}"}
            forced = [c.id for c in children if c.proc.returncode in (-9, -15) and not c.killed_by_fault
                      and c.id not in {x["node"] for x in lost}]
            if forced:
                display.note(f"warning: {', '.join(forced)} had to be killed at the stop; their last second of "
                             "measurements may be missing")
            notes = [f"{x['node']} died (code {x['code']}) at {x['run_t']:.1f} s of the drive; the nodes carried "
                     "on without it" for x in lost]
            notes += [restart_note(r) for r in display.restarts]
            notes += [f"{node} was killed at the stop and still not gone {KILLED_REAP_S:.0f} s later (its exit code "
                      "is unknown)" for node in unreaped]
            meta.update(status=status, error=error, summary=summary, forced_stop=forced, notes=notes,
                        nodes_lost=lost, restarts=display.restarts,
                        ended=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                        exit_codes={c.id: c.proc.returncode for c in children},
                        killed_by_fault=[c.id for c in children if c.killed_by_fault], faults_fired=display.fired,
                        go_ns=go_ns)
            try:
                _write_json_file(run_dir / "run.json", meta)
            except OSError as exc:
                status = "failed"
                error = (f"{error}; " if error else "") + _os_error_line(exc, "run.json could not be written")
        bus.release_ports(ports)
        stop_signals.restore()
    if meta is None and user_error is None and status == "interrupted":
        raise KeyboardInterrupt  # before the run folder existed: nothing to report, exit 130
    if user_error is not None:
        raise user_error
    if stop_signals.received and status != "interrupted":
        raise KeyboardInterrupt  # asked to stop while the run was ending: the run is recorded, then the stop
    return RunResult(run_dir, status, summary if meta is not None else {}, error)


def _start_tap(start: Callable[..., Child], tap: Sequence[tuple[str, str]]) -> Child | None:
    """The bus tap (``tap_node``) with its sinks, if the run asks for any. Spawned first, so that it
    is the last told to stop (``_stop_children`` goes in reverse) and hears the others' last
    messages; told to start with the CAVs (``START_STAGES``), once the worlds and RSUs it connects
    to are ready, so it listens before the drive begins."""
    from testbed.nodes.tap import sink_args

    return start("tap", "tap", sink_args(tap)) if tap else None


def startup_times(children: list[Child], t0: float, t_go: float) -> dict:
    """``run.json``'s ``startup``: per node, seconds from the first process's start to its code
    loaded, its ``start`` and its ``ready``, and to the ``go`` (what docs/nodes.md's start-up
    figures are read from)."""
    def s(t: float | None) -> float | None:
        return None if t is None else round(t - t0, 3)

    return {"go_s": s(t_go), "nodes": {c.id: {"spawned_s": s(c.started_t), "loaded_s": s(c.loaded_t),
                                                "start_s": s(c.start_t), "ready_s": s(c.ready_t)}
                                         for c in children}}


def restart_note(r: dict) -> str:
    """The ``notes`` line of one re-execution (a ``restarts`` entry of run.json)."""
    head = (f"{r['node']} re-executed itself after a {r['gap_s']:.1f} s freeze (restart {r['restarts']}, "
            f"CP numbering went on after seq {r['seq']})")
    if r.get("ready_ns") is None:
        return head + "; it was never ready again"
    return head + f"; ready again {(r['ready_ns'] - r['t_ns']) / 1e9:.2f} s later"


def _drain(events: queue.Queue, display: _Display) -> None:
    while True:
        try:
            ev = events.get_nowait()
        except queue.Empty:
            return
        display.event(ev)


class _Display:
    """Live progress of the start-up and the drive (``testbed.progress``): a bar on a terminal, on
    stderr; elsewhere a line on stderr every 10 s with the nodes ready, then the seconds driven, and
    the time left. The nodes load at once and are released in stages, so the start-up's estimate (at
    the rate nodes got ready so far) is rough; the drive's is the seconds left. The notes (nodes
    ready, passes, faults) go above the bar, or through ``echo`` as plain lines."""

    def __init__(self, enabled: bool, echo, duration_s: float) -> None:
        self.enabled = enabled
        self.echo = echo
        self.duration = duration_s
        self.progress = None
        self.task = None
        self.status = ""
        self.fired: list[dict] = []  # faults as they happened (wall clock), for run.json
        self.restarts: list[dict] = []  # nodes that re-executed themselves (an RSU after a freeze), for run.json

    def note(self, text: str) -> None:
        if not self.enabled:
            return
        if self.progress is not None and self.progress.tty:
            self.progress.note(text)
        else:
            self.echo(text)

    def start_up(self, nodes: int) -> None:
        """The start-up's display: ``nodes`` to get ready."""
        if not self.enabled:
            return
        from testbed.progress import JobProgress

        self.progress = JobProgress("start-up", total=nodes, unit="nodes ready")
        self.progress.start()

    def ready(self, node_id: str) -> None:
        if self.progress is not None:
            self.progress.advance(1)
        self.note(f"{node_id} ready")

    def start(self) -> None:
        """The drive's display, in place of the start-up's."""
        if not self.enabled:
            return
        from testbed.progress import JobProgress

        if self.progress is not None:
            self.progress.close(finished=True)
        self.progress = JobProgress("drive", total=self.duration, unit="s")
        self.progress.start()

    def event(self, ev: dict) -> None:
        kind = ev.get("event")
        if kind == "fault":
            self.fired.append({"t_ns": int(ev["t"] * 1e9), "kind": "outage", "link": ev.get("link"),
                               "on": ev.get("outage"), "after_bytes": ev.get("after_bytes")})
            self.note(f"fault: {ev.get('link')} outage {'on' if ev.get('outage') else 'off'}")
        elif kind == "restart":
            self.restarts.append({"node": ev.get("node"), "t_ns": int(ev["t"] * 1e9), "gap_s": ev.get("gap_s"),
                                  "restarts": ev.get("restarts"), "seq": ev.get("seq"), "ready_ns": None})
            self.note(f"{ev.get('node')}: frozen for {ev.get('gap_s', 0):.1f} s; re-executing itself")
        elif kind == "ready" and ev.get("restarts"):  # a re-executed node is up again
            for r in reversed(self.restarts):
                if r["node"] == ev.get("node") and r["ready_ns"] is None:
                    r["ready_ns"] = int(ev["t"] * 1e9)
                    break
        elif kind == "tick":
            self.status = f"objects {ev.get('objects')} · deadline misses {ev.get('misses')}"
        elif kind == "pass":
            self.note(f"{ev.get('cav')}: pass over ({ev.get('ended_by')}), {ev.get('travel_time_s', 0):.1f} s in the "
                      f"local range, {ev.get('local_steps')} steps on the local agent, "
                      f"collisions {ev.get('collisions')}")
        elif kind == "download":
            ok = "loaded" if ev.get("ok") else f"refused ({ev.get('reason')})"
            ms = ev.get("ms")
            self.note(f"{ev.get('cav')}: agent {ok}" + (f" in {ms:.1f} ms" if isinstance(ms, (int, float)) else ""))

    def update(self, now: float) -> None:
        if self.progress is not None:
            self.progress.update(min(now, self.duration), step=self.status)

    def stop(self, finished: bool = True) -> None:
        """The last line: the whole drive when the run completed, else where it stopped."""
        if self.progress is not None:
            if finished:
                self.progress.update(self.progress.total)
            self.progress.close(finished=finished)
            self.progress = None
