"""The closed bus across namespace hosts: each host's zenoh router holds every world's access control.

A run over hosts (the scenario's ``hosts``, ``testbed.nodes.hosts``) is staged as ``ldt run`` stages it
(``make_plan``, ``isolation.isolate_plan``, ``bus.stage_bus``: certificates, passwords, access control),
and its world bus is opened in this process with the staged identities, on loopback instead of the
namespaces (no root needed): the world's peer, router a (the world's host) connected to it, router b
connected to router a, as the hosts' routers connect over the backbone. Nodes attach to a router as
they attach to their own host's.

The attack: a process attaches to the router of the *other* host (b; the victim nodes are on a) with no
credentials, or with a CAV's own, and tries to publish CP, fake poses and fake truth. Every test runs on
the closed bus and on ``security.bus: open``, where the same attack gets through, so each assertion can
fail.
"""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import pytest
import zenoh

from testbed.nodes import bus, hosts, isolation, pki
from testbed.nodes.orchestrator import make_plan, plan_ports
from testbed.runs.plan import ROUTER_ADDR
from testbed.runs.scenario import parse_scenario
from tests.nodes.staged_bus import open_in_name_of
from tests.security.collect import collector, sessions_without_credentials
from tests.waiting import wait_until

DEADLINE_S = 10.0
RSU = "rsu-1"


def _plan(tmp_path: Path, mode: str, secrets):
    scn = parse_scenario({
        "name": "hosts-closed-bus", "seed": 5, "duration_s": 10.0, "warmup_s": 1.0,
        "rsus": [{"id": RSU, "intersection": 1, "density": "low"}],
        "cavs": [{"id": "cav-1", "rsu": RSU}, {"id": "cav-2", "rsu": RSU}],
        "hosts": {"a": [], "b": ["cav-2"]}, "security": {"bus": mode}}, source="test.yaml")
    plan = make_plan(scn, tmp_path / "run")
    bus.release_ports(plan_ports(plan))  # the namespaces' ports are not taken here: loopback ones below
    plan = isolation.isolate_plan(plan, hosts=scn.hosts)
    return bus.stage_bus(plan, secrets, valid_s=600.0)


class Bus:
    """The staged run's world bus over two routers, on loopback."""

    def __init__(self, tmp_path: Path, mode: str) -> None:
        self.mode = mode
        self.secrets = pki.RunSecrets.create("test-hosts-closed-bus")
        self.plan = _plan(tmp_path, mode, self.secrets)
        self.ports = bus.reserve_ports(3)
        proto = "tls" if mode == "closed" else "tcp"
        self.world_ep, self.a_ep, self.b_ep = (f"{proto}/127.0.0.1:{p}" for p in self.ports)
        self.sessions: list[zenoh.Session] = []
        self.world = self.open(("world", f"world-{RSU}"), lambda: bus.peer([self.world_ep]))
        self.router_a = self.open(("router", "a"), lambda: bus.router([self.a_ep], connect=[self.world_ep]))
        self.router_b = self.open(("router", "b"), lambda: bus.router([self.b_ep], connect=[self.a_ep]))
        self.lock = threading.Lock()
        self.world_got: list[bytes] = []  # what the world's own subscribers received
        # what a world subscribes to (its CAVs' control, world_node), and more: CP, poses, truth, a link state
        for key in (*(f"ldt/world/{RSU}/control/{c}" for c in ("cav-1", "cav-2")), bus.K.cp(RSU), bus.K.cavs(RSU),
                    bus.K.truth(RSU), bus.K.link_state("cav-1.wifi")):
            self.world.declare_subscriber(key, self._on_world)
        self.poses = self.world.declare_publisher(bus.K.cavs(RSU))
        self.truth = self.world.declare_publisher(bus.K.truth(RSU))

    def _on_world(self, sample) -> None:
        with self.lock:
            self.world_got.append(sample.payload.to_bytes())

    def got_at_world(self) -> list[bytes]:
        with self.lock:
            return list(self.world_got)

    def open(self, who: tuple[str, str] | None, opener):
        s = open_in_name_of(self.plan, who, opener)
        self.sessions.append(s)
        return s

    def client(self, who: tuple[str, str] | None, endpoint: str, timeout_ms: int = 3000) -> zenoh.Session:
        return self.open(who, lambda: bus.client_via(endpoint, timeout_ms=timeout_ms))

    def close(self) -> None:
        for s in reversed(self.sessions):
            s.close()
        self.secrets.remove()
        bus.release_ports(self.ports)


@pytest.fixture(params=["closed", "open"])
def world_bus(request, tmp_path, monkeypatch):
    monkeypatch.setenv(pki.SECRETS_BASE_ENV, str(tmp_path / "secrets"))
    b = Bus(tmp_path, request.param)
    yield b
    b.close()


def test_without_credentials_neither_hosts_router_takes_a_session(world_bus, tmp_path):
    """No credentials, or another run's for the same name: both routers refuse in the handshake (TLS,
    usrpwd). On the open bus an anonymous client attaches to either."""
    opened = list(sessions_without_credentials({world_bus.a_ep: world_bus.a_ep, world_bus.b_ep: world_bus.b_ep},
                                               tmp_path, world_bus.sessions))
    if world_bus.mode == "closed":
        assert opened == []
    else:
        assert {ep for ep, how in opened if how == "none"} == {world_bus.a_ep, world_bus.b_ep}


@pytest.mark.parametrize("as_", ["client", "peer", "router"])
def test_a_cav_at_the_other_hosts_router_cannot_publish_cp_poses_or_truth(world_bus, as_):
    """cav-1 lives on host a; its credentials, used at host b's router, subscribe as cav-1's do (truth and
    poses arrive over both routers) and put cav-1's own control to the world, but its CP, poses and truth
    reach nobody: not the links node nor the RSU (on router a), not cav-2 (on router b), not the world.
    The same when the hostile session is a peer or a router (a router joins the routers' link state, and
    still every message it sends is checked against cav-1's grants where it enters). On the open bus all
    three arrive everywhere."""
    wb = world_bus
    links = wb.client(("links", "links"), wb.a_ep)
    on_poses, poses_at_links = collector()
    links.declare_subscriber(bus.K.cavs(RSU), on_poses)
    rsu = wb.client(("rsu", RSU), wb.a_ep)
    on_truth, truth_at_rsu = collector()
    rsu.declare_subscriber(bus.K.truth(RSU), on_truth)
    cav2 = wb.client(("cav", "cav-2"), wb.b_ep)
    on_cav2, at_cav2 = collector()
    cav2.declare_subscriber(bus.K.truth(RSU), on_cav2)
    cav2.declare_subscriber(bus.K.cavs(RSU), on_cav2)
    if as_ == "client":
        hostile = wb.client(("cav", "cav-1"), wb.b_ep)
    else:
        opener = bus.peer if as_ == "peer" else bus.router
        hostile = wb.open(("cav", "cav-1"), lambda: opener([], connect=[wb.b_ep]))
    on_h, at_hostile = collector()
    hostile.declare_subscriber(bus.K.cavs(RSU), on_h)
    # the genuine world bus works across the routers: poses and truth from the world on host a reach the
    # links node and the RSU on router a, and cav-2 and the hostile (as cav-1) on router b
    wait_until(lambda: wb.poses.put(b"genuine poses") or wb.truth.put(b"genuine truth")
               or ({b"genuine poses"} <= set(poses_at_links()) and {b"genuine truth"} <= set(truth_at_rsu())
                   and {b"genuine poses", b"genuine truth"} <= set(at_cav2()) and b"genuine poses" in at_hostile()),
               DEADLINE_S, "genuine poses and truth over both routers", poll_s=0.02)
    control = hostile.declare_publisher(f"ldt/world/{RSU}/control/cav-1")  # cav-1's own: allowed
    forged = [(bus.K.cp(RSU), b"forged cp"), (bus.K.cavs(RSU), b"fake poses"), (bus.K.truth(RSU), b"fake truth")]
    pubs = [(hostile.declare_publisher(k), data) for k, data in forged]

    def round_() -> None:
        for pub, data in pubs:
            pub.put(data)
        control.put(b"control marker")
        wb.poses.put(b"marker")
        wb.truth.put(b"marker")

    def seen() -> set[bytes]:
        return set(poses_at_links() + truth_at_rsu() + at_cav2() + wb.got_at_world())

    if wb.mode == "closed":
        # the forged ones go first, each round; the markers sent after them arrive (the hostile's own
        # control at the world, over router b and router a), the forged ones never do
        for _ in range(20):
            wait_until(lambda: round_() or (b"control marker" in wb.got_at_world() and b"marker" in poses_at_links()
                                            and b"marker" in truth_at_rsu() and b"marker" in at_cav2()),
                       DEADLINE_S, "the markers", poll_s=0.02)
        assert not seen() & {data for _, data in forged}
    else:
        wait_until(lambda: round_() or {data for _, data in forged} <= seen(), DEADLINE_S,
                   "every forged message to arrive on the open bus", poll_s=0.02, detail=seen)


def test_the_links_credentials_put_only_link_states_and_a_cav_asks_only_for_its_own_control(world_bus):
    """At router b, the links node's credentials cannot fake poses or truth (only its link states go
    through), and cav-2's credentials cannot subscribe to cav-1's control (only the world does). On the
    open bus both get through."""
    wb = world_bus
    link_state = bus.K.link_state("cav-1.wifi")
    links = wb.client(("links", "links"), wb.b_ep)
    thief = wb.client(("cav", "cav-2"), wb.b_ep)
    on_t, at_thief = collector()
    thief.declare_subscriber(f"ldt/world/{RSU}/control/cav-1", on_t)
    cav1 = wb.client(("cav", "cav-1"), wb.a_ep)
    control = cav1.declare_publisher(f"ldt/world/{RSU}/control/cav-1")
    state = links.declare_publisher(link_state)
    fakes = [(links.declare_publisher(bus.K.cavs(RSU)), b"fake poses"),
             (links.declare_publisher(bus.K.truth(RSU)), b"fake truth")]

    def round_() -> None:
        for pub, data in fakes:
            pub.put(data)
        state.put(b"state")
        control.put(b"control")

    if wb.mode == "closed":
        for _ in range(10):
            wait_until(lambda: round_() or {b"state", b"control"} <= set(wb.got_at_world()), DEADLINE_S,
                       "the link state and cav-1's control at the world", poll_s=0.02)
        assert not {b"fake poses", b"fake truth"} & set(wb.got_at_world()) and at_thief() == []
    else:
        wait_until(lambda: round_() or ({b"fake poses", b"fake truth"} <= set(wb.got_at_world())
                                        and b"control" in at_thief()), DEADLINE_S,
                   "the fakes and the stolen control on the open bus", poll_s=0.02)


def test_a_later_hosts_router_probes_the_first_ones_clock_on_the_closed_bus(world_bus):
    """The routers' own traffic (the NTP-style clock probe over the backbone) passes their access control."""
    wb = world_bus
    q = wb.router_a.declare_queryable(hosts.clock_key("a"), lambda q: q.reply(q.key_expr, "1"))
    try:
        assert len(hosts._probe(wb.router_b, "a", 4)) == 4
    finally:
        q.undeclare()


# ----------------------------------------------------------------------------- pure: what is staged


def test_routers_get_identities_of_their_own_and_certificates_naming_their_addresses(tmp_path, monkeypatch):
    """``router.<host>`` for each host, in ``pki.ROLES``; its certificate names the router address its
    nodes reach, its LAN and backbone addresses, which no node's certificate names; the backbone is
    ``tls/``; each router's dictionary admits the other routers and the nodes of the world bus, never
    the cloud (which has no world session); the world's admits its own host's router."""
    from cryptography import x509

    monkeypatch.setenv(pki.SECRETS_BASE_ENV, str(tmp_path / "secrets"))
    with pki.RunSecrets.create("test-hosts-pki") as secrets:
        plan = _plan(tmp_path, "closed", secrets)
        assert "router" in pki.ROLES
        assert {("router", "a"), ("router", "b")} <= set(pki.node_identities(plan))
        certs = Path(plan.bus.certs)

        def sans(name: str) -> set[str]:
            cert = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
            assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == name
            ext = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            return {str(a) for a in ext.get_values_for_type(x509.IPAddress)}

        for h, hp in plan.hosts.items():
            mine = {ROUTER_ADDR, hp.router_addr, hp.backbone_addr}
            assert mine <= sans(f"router.{h}")
            assert not mine & sans("cav.cav-1") and not mine & sans(f"world.world-{RSU}")
            assert all(ep.startswith("tls/") for ep in (*hp.listen, *hp.connect, *hp.worlds))
        users = {h: {line.split(":")[0] for line in secrets.read(f"users.router.{h}.txt").decode().splitlines()}
                 for h in plan.hosts}
        for h, other in (("a", "b"), ("b", "a")):
            assert {f"router.{other}", f"rsu.{RSU}", "links.links", "cav.cav-1", "cav.cav-2"} <= users[h]
            assert "cloud.cloud" not in users[h] and f"router.{h}" not in users[h]
        world = {line.split(":")[0] for line in secrets.read(f"users.world.world-{RSU}.txt").decode().splitlines()}
        assert "router.a" in world and "router.b" not in world
        with pytest.raises(ValueError, match="not a host"):
            bus.access_control(plan, "router", "c")


def test_a_routers_acl_is_every_worlds_per_node_grants_and_trust_only_for_routers_and_its_worlds(tmp_path):
    """The router's rules for a node are exactly those the world's peer has for it (one host or several:
    same rules), default deny; the only grants on ``**`` are for the other routers and the world behind
    this router."""
    secrets = pki.MemorySecrets("t")
    plan = _plan(tmp_path, "closed", secrets)

    def grants(acl: dict) -> dict[str, set]:
        rules = {r["id"]: r for r in acl["rules"]}
        subjects = {s["id"]: (s.get("usernames") or s.get("cert_common_names"))[0] for s in acl["subjects"]}
        out: dict[str, set] = {}
        for pol in acl["policies"]:
            who = {subjects[s] for s in pol["subjects"]}
            assert len(who) == 1  # one node: by its user name and by its certificate's CN
            mine = out.setdefault(who.pop(), set())
            for rid in pol["rules"]:
                r = rules[rid]
                mine.update((f, m, k) for f in r["flows"] for m in r["messages"] for k in r["key_exprs"])
        return out

    world = grants(bus.access_control(plan, "world", f"world-{RSU}"))
    a = grants(bus.access_control(plan, "router", "a"))
    b = grants(bus.access_control(plan, "router", "b"))
    for acl in (bus.access_control(plan, "router", "a"), bus.access_control(plan, "router", "b")):
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
    nodes = {who for who in world if not who.startswith("router.")}
    assert nodes == {f"rsu.{RSU}", "links.links", "cav.cav-1", "cav.cav-2", "tap.tap"}
    for who in nodes:
        assert a[who] == b[who] == world[who]
        assert not any(k == "**" for _, _, k in world[who])
        assert ("ingress", "put", bus.K.cavs(RSU)) not in world[who]  # only the world publishes poses
    assert {("ingress", "put", "**"), ("egress", "put", "**")} <= a["router.b"] & b["router.a"] & world["router.a"]
    assert f"world.world-{RSU}" in a and f"world.world-{RSU}" not in b  # the world is on host a
    assert set(a) - nodes == {"router.b", f"world.world-{RSU}"} and set(b) - nodes == {"router.a"}
    # on one host nothing changes: no router among the world's subjects
    one = dataclasses.replace(plan, hosts={})
    assert set(grants(bus.access_control(one, "world", f"world-{RSU}"))) == nodes
