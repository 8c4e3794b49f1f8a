"""The links node's link states on the bus (``testbed.nodes.link_states``) and who may put them.

First without zenoh: the states a links node makes (its table rows, as before, and the messages it puts
while someone listens, a new listener getting the current state once). Then on the closed bus, staged as
``ldt run`` stages it (as ``test_tap_bus.py`` does): the links node's identity puts a link state that the
tap receives, a CAV's identity cannot put one, nor declare the links node's ROS 2 token; on
``security.bus: open`` the same forgery goes through, so the refusal can fail.
"""

from __future__ import annotations

import pytest

from testbed.messages import ego, rmw_zenoh
from testbed.nodes import bus, pki
from testbed.nodes.link_states import MATCH_POLL_S, LinkStates
from testbed.nodes.orchestrator import make_plan, plan_ports
from testbed.runs.scenario import parse_scenario
from tests.nodes.staged_bus import StagedBus
from tests.waiting import wait_until

RSU = "rsu-1"
DEADLINE_S = 10.0


class _Table:
    def __init__(self) -> None:
        self.rows: list[dict] = []

    def add(self, **row) -> None:
        self.rows.append(row)


class _Publisher:
    def __init__(self, key: str) -> None:
        self.key = key
        self.matching = False
        self.puts: list[tuple[bytes, bytes]] = []

    @property
    def matching_status(self):
        return type("Status", (), {"matching": self.matching})()

    def put(self, payload: bytes, attachment: bytes) -> None:
        self.puts.append((payload, attachment))

    def undeclare(self) -> None:
        pass


class _Session:
    """What LinkStates uses of a zenoh session."""

    def __init__(self) -> None:
        self.pubs: dict[str, _Publisher] = {}
        self.tokens: list[str] = []

    def zid(self) -> str:
        return "1a2b3c"

    def liveliness(self):
        session = self

        class _L:
            def declare_token(self, name: str) -> _Publisher:
                session.tokens.append(name)
                return _Publisher(name)
        return _L()

    def declare_publisher(self, key: str) -> _Publisher:
        self.pubs[key] = _Publisher(key)
        return self.pubs[key]


def test_the_links_states_are_rows_and_messages_a_new_listener_gets_the_current_one() -> None:
    clock = iter(range(1_000, 10_000, 100))
    table, session = _Table(), _Session()
    states = LinkStates(table, ["cav-1.wifi", "cav-1.mmwave"], {"cav-1.wifi": session, "cav-1.mmwave": None},
                        clock_ns=lambda: next(clock))
    wifi = session.pubs[ego.keyexpr("link", "cav-1.wifi")]
    assert session.tokens[0].endswith("/ldt_cav_1_wifi") and len(session.tokens) == 2  # node + publisher
    states.start()
    states.note_frame(2.0, 5_000_000_000)
    assert states.set_range("cav-1.wifi", False, 55.0, 5_100_000_000)
    assert not states.set_range("cav-1.wifi", False, 56.0, 5_200_000_000)  # no change: no row
    assert wifi.puts == []  # nobody listens: nothing is encoded
    wifi.matching = True  # the tap subscribes
    states.poll(now=lambda: 100.0)
    (payload, att), = wifi.puts
    d = ego.decode_link(payload)
    assert (d["up"], d["in_range"], d["cause"], d["link_time_ns"], d["distance_m"]) == \
        (False, False, "range", 5_100_000_000, 56.0)
    assert d["t"] == pytest.approx(2.1)  # the run clock, from the world's frame
    a = rmw_zenoh.decode_attachment(att)
    assert a.sequence_number == 1 and a.gid == ego.tokens("cav-1.wifi", ["link"], "1a2b3c")[1]["link"]
    states.poll(now=lambda: 100.0 + 2 * MATCH_POLL_S)  # the same listener: not again
    states.set_outage("cav-1.wifi", True, "outage on after 120044 B")
    states.set_outage("cav-1.mmwave", True)
    assert len(wifi.puts) == 2
    d = ego.decode_link(wifi.puts[-1][0])
    assert (d["outage"], d["in_range"], d["up"], d["cause"]) == (True, False, False, "outage on after 120044 B")
    # the table as the links node wrote it before the bus had it
    assert [(r["link"], r["in_range"], r["up"], r["distance_m"], r["why"]) for r in table.rows] == [
        ("cav-1.wifi", True, True, None, "start"), ("cav-1.mmwave", True, True, None, "start"),
        ("cav-1.wifi", False, False, 55.0, "range"), ("cav-1.wifi", False, False, None, "outage on"),
        ("cav-1.mmwave", True, False, None, "outage on")]
    assert table.rows[2]["t_ns"] == 5_100_000_000
    assert states.sent == {"cav-1.wifi": 2, "cav-1.mmwave": 0}


def test_the_access_control_lets_only_the_links_node_put_link_states(tmp_path) -> None:
    scn = parse_scenario({"name": "acl", "seed": 1, "duration_s": 5.0, "rsus": [{"id": RSU, "intersection": 1}],
                          "cavs": [{"id": "cav-1", "rsu": RSU}]}, source="t.yaml")
    plan = make_plan(scn, tmp_path / "run")
    try:
        acl = bus.access_control(plan, "world", f"world-{RSU}")
        rules = {r["id"]: r for r in acl["rules"]}
        subject = {s["id"]: (s.get("usernames") or s.get("cert_common_names"))[0] for s in acl["subjects"]}
        keys = {bus.K.link_state(ln.name) for ln in plan.links}
        putters = {subject[sid] for p in acl["policies"] for rid in p["rules"] for sid in p["subjects"]
                   if "ingress" in rules[rid]["flows"] and "put" in rules[rid]["messages"]
                   and keys & set(rules[rid]["key_exprs"])}
        assert putters == {pki.identity_name("links", "links")}
        granted = {k for p in acl["policies"] for rid in p["rules"] for sid in p["subjects"]
                   if subject[sid] == pki.identity_name("tap", "tap") and "declare_subscriber" in rules[rid]["messages"]
                   for k in rules[rid]["key_exprs"]}
        assert keys <= granted
    finally:
        bus.release_ports(plan_ports(plan))


@pytest.mark.parametrize("mode", ["closed", "open"])
def test_a_cav_cannot_put_a_link_state_the_links_node_can(tmp_path, monkeypatch, mode):
    sb = StagedBus(tmp_path, monkeypatch, "link-bus", ["cav-1"], mode)
    plan, sessions, open_as = sb.plan, sb.sessions, sb.open_as
    r = plan.rsus[RSU]
    key = bus.K.link_state("cav-1.wifi")

    try:
        open_as(("world", f"world-{RSU}"), lambda: bus.peer([r.world_listen]))
        tap = open_as(("tap", "tap"), lambda: bus.client_via(r.world_connect, timeout_ms=1500))
        got: list[bytes] = []
        tokens: list[str] = []
        sessions.append(tap.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes())))
        sessions.append(tap.liveliness().declare_subscriber(ego.tokens_key("cav-1.wifi"),
                                                            lambda s: tokens.append(str(s.key_expr))))
        links = open_as(("links", "links"), lambda: bus.client_via(r.world_connect, timeout_ms=1500))
        cav = open_as(("cav", "cav-1"), lambda: bus.client_via(r.world_connect, timeout_ms=1500))
        genuine = ego.encode_link(1.0, "cav-1.wifi", True, None, cause="start", link_time_ns=1)
        forged = ego.encode_link(1.0, "cav-1.wifi", False, None, outage=True, cause="forged", link_time_ns=2)
        own = links.declare_publisher(key)
        wait_until(lambda: own.put(genuine) or genuine in got, DEADLINE_S, "the links node's state", poll_s=0.02)
        fake_token = ego.tokens("cav-1.wifi", ["link"], "abcdef0123456789")[0][1]
        sessions.append(cav.liveliness().declare_token(fake_token))
        pub = cav.declare_publisher(key)
        if mode == "closed":
            for _ in range(10):
                got.clear()
                wait_until(lambda: pub.put(forged) or own.put(genuine) or genuine in got, DEADLINE_S,
                           "the genuine state", poll_s=0.02)
                assert forged not in got
            assert fake_token not in tokens
        else:
            wait_until(lambda: pub.put(forged) or forged in got, DEADLINE_S, "the forged state on the open bus",
                       poll_s=0.02)
            wait_until(lambda: fake_token in tokens, DEADLINE_S, "the forged token on the open bus")
    finally:
        sb.close()
