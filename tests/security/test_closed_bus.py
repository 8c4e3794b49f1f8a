"""The closed bus: a run's endpoints take only its own nodes, each only in its role.

The run is staged as ``ldt run`` stages it (``make_plan`` and ``bus.stage_bus`` on a temporary run
folder: its ports, certificates, passwords and access control) and its listening sessions are
opened in this process, each with its node's identity, as the nodes open them: the world peer, the
RSU peer (CP on ``udp/``, agents and direct on ``tls/``) and the cloud router the RSU is connected
to. No SUMO, no relays: a hostile process reaches the nodes' own endpoints directly.

Every test runs twice: on the closed bus, and on ``security.bus: open``, today's plain transport,
where the same attack goes through (how the old code accepted it), so each assertion can fail.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import zenoh

from testbed.nodes import bus, pki
from testbed.nodes.orchestrator import make_plan, plan_ports
from testbed.runs.scenario import parse_scenario
from tests.nodes.staged_bus import open_in_name_of
from tests.security.collect import collector, sessions_without_credentials
from tests.waiting import wait_until

DEADLINE_S = 10.0
RSU = "rsu-1"


def _scenario(mode: str):
    return parse_scenario({
        "name": "closed-bus", "seed": 5, "duration_s": 10.0, "warmup_s": 1.0,
        "rsus": [{"id": RSU, "intersection": 1, "density": "low"}],
        "cavs": [{"id": "cav-1", "rsu": RSU}, {"id": "cav-2", "rsu": RSU}],
        "download": {"transport": "quic"},  # the RSU listens on udp/...?rel=1 too
        "security": {"bus": mode}}, source="test.yaml")


class Run:
    """A staged run's listening sessions, opened as its nodes open them."""

    def __init__(self, tmp_path: Path, mode: str) -> None:
        self.mode = mode
        self.secrets = pki.RunSecrets.create("test-closed-bus")
        plan = make_plan(_scenario(mode), tmp_path / "run")
        self.plan = bus.stage_bus(plan, self.secrets, valid_s=600.0)
        self.rsu_plan = self.plan.rsus[RSU]
        self.sessions: list[zenoh.Session] = []
        self.lock = threading.Lock()
        self.rsu_got: list[bytes] = []  # what the RSU's own subscriber on its CP key received
        self.cloud = self.open(("cloud", "cloud"), lambda: bus.router([self.plan.cloud_listen]))
        self.world = self.open(("world", f"world-{RSU}"), lambda: bus.peer([self.rsu_plan.world_listen]))
        r = self.rsu_plan
        self.rsu = self.open(("rsu", RSU), lambda: bus.peer([r.cp_listen, r.agents_listen, r.direct_listen,
                                                             r.quic_listen], connect=[self.plan.cloud_listen]))
        self.rsu.declare_queryable(bus.K.agents(RSU) + "/**", lambda q: q.reply(q.key_expr, b"genuine"))
        self.rsu.declare_subscriber(bus.K.cp(RSU), self._on_rsu_cp)
        self.cp_pub = bus.datagram_publisher(self.rsu, bus.K.cp(RSU))
        self.poses_pub = self.world.declare_publisher(bus.K.cavs(RSU))
        self.truth_pub = self.world.declare_publisher(bus.K.truth(RSU))
        # the RSU has reached the cloud: a CAV's query over the cloud finds the RSU's queryable
        cav = self.client(("cav", "cav-1"), self.plan.cloud_listen)
        wait_until(lambda: self.replies(cav, "select"), DEADLINE_S, "the RSU's agents to be reachable via the cloud")

    def _on_rsu_cp(self, sample) -> None:
        with self.lock:
            self.rsu_got.append(sample.payload.to_bytes())

    def open(self, who: tuple[str, str] | None, opener):
        s = open_in_name_of(self.plan, who, opener)
        self.sessions.append(s)
        return s

    def client(self, who: tuple[str, str] | None, endpoint: str) -> zenoh.Session:
        return self.open(who, lambda: bus.client_via(endpoint, timeout_ms=1500))

    def replies(self, session: zenoh.Session, what: str, cav: str = "cav-1") -> list[bytes]:
        """The answers to a query on CAV ``cav``'s agents key (``bus.K.agents_for``)."""
        return [r.ok.payload.to_bytes() for r in session.get(f"{bus.K.agents_for(RSU, cav)}/{what}", timeout=2.0,
                                                              consolidation=zenoh.ConsolidationMode.NONE) if r.ok]

    def close(self) -> None:
        for s in reversed(self.sessions):
            s.close()
        self.secrets.remove()
        bus.release_ports(plan_ports(self.plan))


@pytest.fixture(params=["closed", "open"])
def run(request, tmp_path, monkeypatch):
    monkeypatch.setenv(pki.SECRETS_BASE_ENV, str(tmp_path / "secrets"))
    r = Run(tmp_path, request.param)
    yield r
    r.close()


def test_without_credentials_no_endpoint_takes_a_session(run, tmp_path):
    """On the old, open bus an anonymous client opened a session on each of these endpoints, then
    published, subscribed and queried as it liked (issue 17: 60 fake poses made links flap 32 times)."""
    p, r = run.plan, run.rsu_plan
    endpoints = {"rsu cp (udp)": r.cp_listen, "rsu agents": r.agents_listen, "rsu direct": r.direct_listen,
                 "rsu quic (udp rel=1)": r.quic_listen, "world": r.world_listen, "cloud": p.cloud_listen}
    # credentials of another run (its own CA, its own passwords), for the same names
    opened = sessions_without_credentials(endpoints, tmp_path, run.sessions)
    if run.mode == "closed":
        assert opened == {}
        return
    # the open bus: an anonymous session on every endpoint, and what it puts on CP reaches the RSU
    assert {what for what, how in opened if how == "none"} == set(endpoints)
    anon = opened[("rsu cp (udp)", "none")]
    pub = anon.declare_publisher(bus.K.cp(RSU))
    wait_until(lambda: pub.put(b"anonymous") or b"anonymous" in run.rsu_got, DEADLINE_S, "anonymous CP to arrive",
               poll_s=0.02)


def test_a_cav_subscribes_and_queries_but_cannot_publish_cp_or_poses(run):
    """With a CAV's own credentials: CP, poses and truth come in; its own CP, poses and truth get
    nowhere. The old bus delivered all three (issue 17: fake poses, forged CP)."""
    r = run.rsu_plan
    cav1 = run.client(("cav", "cav-1"), r.cp_listen)
    on_cp, cp_got = collector()
    cav1.declare_subscriber(bus.K.cp(RSU), on_cp)
    links = run.client(("links", "links"), r.world_listen)
    on_poses, poses_got = collector()
    links.declare_subscriber(bus.K.cavs(RSU), on_poses)
    rsu_side = run.client(("rsu", RSU), r.world_listen)
    on_truth, truth_got = collector()
    rsu_side.declare_subscriber(bus.K.truth(RSU), on_truth)
    hostile_udp = run.client(("cav", "cav-2"), r.cp_listen)
    hostile_tls = run.client(("cav", "cav-2"), r.agents_listen)
    hostile_world = run.client(("cav", "cav-2"), r.world_listen)
    # the CAV's own subscriptions work: genuine CP, poses and truth arrive
    wait_until(lambda: run.cp_pub.put(b"genuine cp") or b"genuine cp" in cp_got(), DEADLINE_S, "genuine CP",
               poll_s=0.02)
    on_h, hostile_cp = collector()
    hostile_world.declare_subscriber(bus.K.cavs(RSU), on_h)
    wait_until(lambda: run.poses_pub.put(b"genuine poses") or b"genuine poses" in poses_got()
               and b"genuine poses" in hostile_cp(), DEADLINE_S, "genuine poses at links and at the CAV", poll_s=0.02)
    wait_until(lambda: run.truth_pub.put(b"genuine truth") or b"genuine truth" in truth_got(), DEADLINE_S,
               "genuine truth at the RSU", poll_s=0.02)
    forged = [(hostile_udp, bus.K.cp(RSU), b"forged cp udp"), (hostile_tls, bus.K.cp(RSU), b"forged cp tls"),
              (hostile_world, bus.K.cavs(RSU), b"fake poses"), (hostile_world, bus.K.truth(RSU), b"fake truth")]
    pubs = [(s.declare_publisher(k), data) for s, k, data in forged]

    def round_() -> None:
        for pub, data in pubs:
            pub.put(data)
        run.cp_pub.put(b"marker")
        run.poses_pub.put(b"marker")
        run.truth_pub.put(b"marker")

    def seen() -> set[bytes]:
        return set(cp_got() + poses_got() + truth_got() + run.rsu_got)

    if run.mode == "closed":
        # the forged ones go first, each round; a marker sent after them arrives, they never do
        for _ in range(20):
            wait_until(lambda: round_() or {b"marker"} <= set(cp_got()) & set(poses_got()) & set(truth_got()),
                       DEADLINE_S, "the markers", poll_s=0.02)
        assert not seen() & {data for _, _, data in forged}
    else:
        wait_until(lambda: round_() or {data for _, _, data in forged} <= seen(), DEADLINE_S,
                   "every forged message to arrive on the open bus", poll_s=0.02, detail=seen)


def test_a_cav_cannot_answer_agent_queries(run):
    """The agent-hijack race's root: on the old bus a CAV's queryable on the RSU's agents key got
    every CAV's queries, at the RSU and via the cloud, and its answer could win (issue 17)."""
    r, p = run.rsu_plan, run.plan
    hijacker = [run.client(("cav", "cav-2"), r.agents_listen), run.client(("cav", "cav-2"), p.cloud_listen)]
    for s in hijacker:
        s.declare_queryable(bus.K.agents(RSU) + "/**", lambda q: q.reply(q.key_expr, b"hijack"))
        # a query after the declaration, on the same session: the declaration has been handled by then
        wait_until(lambda s=s: b"genuine" in run.replies(s, "select", cav="cav-2"), DEADLINE_S,
                   "the hijacker's own query")
    victims = [run.client(("cav", "cav-1"), ep) for ep in (r.agents_listen, r.quic_listen, p.cloud_listen)]
    for v in victims:
        if run.mode == "closed":
            got = [x for _ in range(5) for x in run.replies(v, "select")]
            assert got == [b"genuine"] * 5  # the CAV can query, and only the RSU answers
        else:
            wait_until(lambda v=v: b"hijack" in run.replies(v, "select"), DEADLINE_S,
                       "the hijacker's answer on the open bus")


@pytest.mark.parametrize("stop", [RuntimeError("a bug mid-run"), KeyboardInterrupt(), "failed"],
                         ids=["bug", "ctrl-c", "failed"])
def test_private_keys_never_touch_a_file_system_and_each_node_gets_only_its_own(stop, tmp_path, monkeypatch):
    """``ldt run``'s staging keeps every private key and password in memory: the plan names no secrets
    folder, no file anywhere (the run folder, ``/dev/shm``, ``$XDG_RUNTIME_DIR``, the temp folder) holds
    a private key, and each node is handed its own secrets on a socket, none of another node's. Before,
    they were files in a 0700 folder, which any process of the same user could read. The run ends by a
    bug's exception, by Ctrl-C, by a node that failed: the secrets go with it."""
    from testbed.nodes import orchestrator
    from testbed.runs.plan import load_plan

    monkeypatch.delenv(pki.SECRETS_BASE_ENV, raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "xdg"))
    (tmp_path / "xdg").mkdir(mode=0o700)
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    shm_before = set(Path("/dev/shm").iterdir()) if Path("/dev/shm").is_dir() else set()
    seen: dict = {}

    def start_child(role, node_id, plan_path, run_dir, events, extra=(), netns=None, secrets=None):
        plan = load_plan(plan_path)
        fd = pki.hand_over(secrets)  # what the node reads from its socket
        monkeypatch.setenv(pki.SECRETS_FD_ENV, str(fd))
        monkeypatch.setattr(pki, "_NODE", None)
        got = pki.take_node_secrets()
        places = [run_dir, tmp_path / "xdg", tmp_path / "tmp"]  # /dev/shm: its new entries, below
        seen.update(secrets_dir=plan.secrets_dir, names=got.names(), role=(role, node_id),
                    key=pki.credentials(got, Path(plan.bus.certs), pki.identity_name(role, node_id)).key_pem,
                    files_with_keys=[p for place in places if place.is_dir() for p in place.rglob("*")
                                     if p.is_file() and not p.is_symlink() and _holds_private_key(p)])
        if stop == "failed":
            raise orchestrator.RunFailed(f"{node_id} exited (code 1) before it was ready")
        raise stop

    monkeypatch.setattr(orchestrator, "_start_child", start_child)
    scn = _scenario("closed")
    if isinstance(stop, RuntimeError):
        with pytest.raises(RuntimeError):
            orchestrator.run_scenario(scn, tmp_path / "run", progress=False)
    else:
        result = orchestrator.run_scenario(scn, tmp_path / "run", progress=False)
        assert result.status == ("interrupted" if isinstance(stop, KeyboardInterrupt) else "failed")
    role, node_id = seen["role"]  # the first node the orchestrator starts: a world
    me = pki.identity_name(role, node_id)
    assert seen["secrets_dir"] is None and seen["files_with_keys"] == []
    assert seen["names"] == sorted(pki.identity_secrets(me)) and b"PRIVATE KEY" in seen["key"]
    shm_after = set(Path("/dev/shm").iterdir()) if Path("/dev/shm").is_dir() else set()
    assert [p for p in shm_after - shm_before if p.name.startswith("ldt-secrets")] == []


def _holds_private_key(p: Path) -> bool:
    try:
        return b"PRIVATE KEY" in p.read_bytes()
    except OSError:
        return False


def test_a_node_opens_sessions_only_where_its_role_connects(run):
    """A listener's password dictionary holds only the nodes its access control grants something,
    so a node's credentials open no session elsewhere (the links process's at the RSU or the cloud,
    the world's at the RSU), and a listener's dictionary gives away no other password. On the old
    bus every one of these opened."""
    r, p = run.rsu_plan, run.plan
    tries = [(("links", "links"), r.cp_listen), (("links", "links"), r.agents_listen),
             (("links", "links"), p.cloud_listen), (("world", f"world-{RSU}"), r.cp_listen),
             (("cloud", "cloud"), r.world_listen)]
    opened = []
    for who, ep in tries:
        try:
            run.open(who, lambda ep=ep: bus.client_via(ep, timeout_ms=300))
            opened.append((who, ep))
        except zenoh.ZError:
            pass
    assert opened == ([] if run.mode == "closed" else [(who, ep) for who, ep in tries])


class _Store:
    """The part of an ``AgentStore`` the RSU's agents code uses: each path answered by name."""

    def answer(self, path: str) -> bytes:
        return b"store:" + path.encode()


def test_a_cav_asks_only_in_its_own_name_so_a_thief_cannot_take_another_cavs_probe(run, tmp_path):
    """The RSU's own probe and agents code (``RsuNode.declare_services``: one queryable per CAV, on
    its keys) behind the run's RSU session. A thief with cav-2's credentials asks in cav-1's name:
    on the closed bus the access control drops it, and the thief can only use up cav-2's own slot,
    while cav-1 still probes. Before the per-CAV keys every CAV asked on one key, naming itself in
    ``cav=``, and the RSU's one probe slot went to whoever asked first; on the open bus here the same
    happens: the thief takes cav-1's slot and cav-1 is refused."""
    from tests.security.test_bounded_services import Limits, bare_rsu

    r = run.rsu_plan
    node = bare_rsu(tmp_path / "rsu", run.rsu, Limits(probe_max_s=0.3, probe_max_mbps=1.0), store=_Store(),
                    rsu=RSU, clients=("cav-1", "cav-2"), shared=run.mode != "closed")
    handles = node.declare_services(run.rsu)
    thief = run.client(("cav", "cav-2"), r.agents_listen)
    genuine = run.client(("cav", "cav-1"), r.agents_listen)

    def probe(session: zenoh.Session, cav: str, timeout: float = 2.0) -> list[str]:
        got = session.get(f"{bus.K.probe_start(RSU, cav)}?cav={cav};seconds=0.3;mbps=1", timeout=timeout)
        return ["ok" if x.ok is not None else x.err.payload.to_string() for x in got]

    def agents(session: zenoh.Session, cav: str, timeout: float = 2.0) -> list[bytes]:
        got = session.get(f"{bus.K.agents_for(RSU, cav)}/a/index", timeout=timeout,
                          consolidation=zenoh.ConsolidationMode.NONE)
        return [x.ok.payload.to_bytes() for x in got if x.ok is not None]

    try:
        wait_until(lambda: agents(thief, "cav-2"), DEADLINE_S, "the RSU's queryables to be reachable")
        stolen = probe(thief, "cav-1", timeout=0.5)  # in cav-1's name, before cav-1 asks
        scraped = agents(thief, "cav-1", timeout=0.5)
        if run.mode == "closed":
            assert "ok" not in stolen and scraped == []  # denied before it reached the RSU's code
            assert probe(thief, "cav-2") == ["ok"]  # its own slot ...
            assert [x.split(":")[0] for x in probe(thief, "cav-2")] == ["refused (per_client)"]  # ... only one
            assert probe(genuine, "cav-1") == ["ok"]  # cav-1's slot was never the thief's to take
            assert node.services.probe.drain() == [("cav-2", "per_client", 1)]
        else:
            assert stolen == ["ok"] and b"store:a/index" in scraped  # the thief asked as cav-1 ...
            refused = probe(genuine, "cav-1")
            assert len(refused) == 1 and refused[0].startswith("refused (")  # ... and took its slot
    finally:
        node._end_probes(time.monotonic() + 2.0)
        for h in handles:
            h.undeclare()
