"""The CAVs' ROS 2 topics and the bus tap on the closed bus: each CAV puts its own topics only,
the tap only listens.

Staged as ``ldt run`` stages it (``make_plan``, ``bus.stage_bus``); the world's listening session is
opened in this process with the world's identity, as ``test_cp_encoding_bus.py`` opens the RSU's.
The same attacks on ``security.bus: open`` go through, so each refusal can fail.
"""

from __future__ import annotations

import pytest

from testbed.messages import ego
from testbed.nodes import bus, pki
from testbed.nodes.orchestrator import make_plan, plan_ports
from testbed.runs.scenario import parse_scenario
from tests.nodes.staged_bus import StagedBus
from tests.waiting import wait_until

RSU = "rsu-1"
DEADLINE_S = 10.0


def test_the_access_control_gives_the_tap_subscriptions_only(tmp_path):
    scn = parse_scenario({"name": "acl", "seed": 1, "duration_s": 5.0, "rsus": [{"id": RSU, "intersection": 1}],
                          "cavs": [{"id": "cav-1", "rsu": RSU}, {"id": "cav-2", "rsu": RSU}]}, source="t.yaml")
    plan = make_plan(scn, tmp_path / "run")
    try:
        for role, node in (("world", f"world-{RSU}"), ("rsu", RSU)):
            acl = bus.access_control(plan, role, node)
            ids = {s["id"] for s in acl["subjects"] if pki.identity_name("tap", "tap") in
                   s.get("usernames", []) + s.get("cert_common_names", [])}
            rules = {r["id"]: r for r in acl["rules"]}
            granted = {(f, m) for p in acl["policies"] if set(p["subjects"]) & ids for rid in p["rules"]
                       for f in rules[rid]["flows"] for m in rules[rid]["messages"]}
            # what the tap may send there: subscriptions and liveliness watches, never a put or a reply
            assert {m for f, m in granted if f == "ingress"} <= {"declare_subscriber",
                                                                "declare_liveliness_subscriber", "liveliness_query"}
        assert ("tap", "tap") in pki.node_identities(plan)
    finally:
        bus.release_ports(plan_ports(plan))


@pytest.mark.parametrize("mode", ["closed", "open"])
def test_a_cav_cannot_put_another_cavs_odometry_and_the_tap_cannot_put(tmp_path, monkeypatch, mode):
    sb = StagedBus(tmp_path, monkeypatch, "ego-bus", ["cav-1", "cav-2"], mode)
    plan, sessions, open_as = sb.plan, sb.sessions, sb.open_as
    r = plan.rsus[RSU]
    odom1 = ego.keyexpr("odometry", "cav-1")

    try:
        world = open_as(("world", f"world-{RSU}"), lambda: bus.peer([r.world_listen]))
        world_got: list[bytes] = []
        sessions.append(world.declare_subscriber(bus.K.truth(RSU), lambda s: world_got.append(s.payload.to_bytes())))
        truth = world.declare_publisher(bus.K.truth(RSU))
        tap = open_as(("tap", "tap"), lambda: bus.client_via(r.world_connect, timeout_ms=1500))
        got: list[bytes] = []
        truth_at_tap: list[bytes] = []
        tokens: list[str] = []
        sessions.append(tap.declare_subscriber(odom1, lambda s: got.append(s.payload.to_bytes())))
        sessions.append(tap.declare_subscriber(bus.K.truth(RSU), lambda s: truth_at_tap.append(s.payload.to_bytes())))
        sessions.append(tap.liveliness().declare_subscriber(ego.tokens_key("cav-1"),
                                                            lambda s: tokens.append(str(s.key_expr))))
        cav1 = open_as(("cav", "cav-1"), lambda: bus.client_via(r.world_connect, timeout_ms=1500))
        cav2 = open_as(("cav", "cav-2"), lambda: bus.client_via(r.world_connect, timeout_ms=1500))
        own = cav1.declare_publisher(odom1)
        own_token = ego.tokens("cav-1", ego.CAV_TOPICS, str(cav1.zid()))[0][1]
        sessions.append(cav1.liveliness().declare_token(own_token))
        wait_until(lambda: own_token in tokens, DEADLINE_S, "cav-1's own publisher token")
        forged = cav2.declare_publisher(odom1)
        # the genuine CAV reaches the tap, and so does the world's truth
        wait_until(lambda: own.put(b"genuine") or b"genuine" in got, DEADLINE_S, "cav-1's odometry", poll_s=0.02)
        wait_until(lambda: truth.put(b"truth") or b"truth" in truth_at_tap, DEADLINE_S, "truth", poll_s=0.02)
        # the attacks: cav-2 puts cav-1's odometry and declares a token in cav-1's name; the tap puts truth
        fake_token = ego.tokens("cav-1", ego.CAV_TOPICS, "abcdef0123456789")[0][1]
        sessions.append(cav2.liveliness().declare_token(fake_token))

        def round_() -> None:
            forged.put(b"forged")
            tap.put(bus.K.truth(RSU), b"tap-put")
            own.put(b"marker")

        if mode == "closed":
            for _ in range(20):
                got.clear()
                wait_until(lambda: round_() or b"marker" in got, DEADLINE_S, "the marker", poll_s=0.02)
                assert b"forged" not in got
            assert b"tap-put" not in world_got
            assert fake_token not in tokens
        else:
            wait_until(lambda: round_() or b"forged" in got, DEADLINE_S, "forged odometry on the open bus", poll_s=0.02)
            wait_until(lambda: b"tap-put" in world_got, DEADLINE_S, "the tap's put on the open bus")
            wait_until(lambda: fake_token in tokens, DEADLINE_S, "the forged token on the open bus")
    finally:
        sb.close()
