"""``cp.encoding: ros2`` on the closed bus: the RSU's rmw_zenoh key and ROS 2 liveliness tokens reach
its CAVs, and a CAV's credentials still cannot put CP or declare tokens there.

Staged as ``ldt run`` stages it (``make_plan`` and ``bus.stage_bus``), the RSU's listening session
opened in this process with the RSU's identity, as ``tests/security/test_closed_bus.py`` does. The
same attack on ``security.bus: open`` goes through, so the refusal can fail.
"""

from __future__ import annotations

import threading

import pytest

from testbed.nodes import bus
from testbed.nodes import cp_message as cpm
from testbed.nodes.orchestrator import make_plan, plan_ports
from testbed.runs.scenario import parse_scenario
from tests.nodes.staged_bus import StagedBus
from tests.waiting import wait_until

RSU = "rsu-1"
DEADLINE_S = 10.0


def test_the_access_control_adds_the_ros2_keys_only_for_the_ros2_encoding(tmp_path):
    def rules(encoding: str) -> set[str]:
        scn = parse_scenario({"name": "acl", "seed": 1, "duration_s": 5.0, "rsus": [{"id": RSU, "intersection": 1}],
                              "cavs": [{"id": "cav-1", "rsu": RSU}], "cp": {"encoding": encoding}}, source="t.yaml")
        plan = make_plan(scn, tmp_path / encoding)
        try:
            acl = bus.access_control(plan, "rsu", RSU)
        finally:
            bus.release_ports(plan_ports(plan))
        return {k for r in acl["rules"] for k in r["key_exprs"]}

    ros2_keys = {bus.K.cp_ros2(RSU), cpm.ros2_tokens_key()}
    assert ros2_keys <= rules("ros2")
    assert not ros2_keys & rules("compact") and not ros2_keys & rules("cpm")
    assert rules("ros2") - rules("compact") == ros2_keys


@pytest.mark.parametrize("mode", ["closed", "open"])
def test_a_cav_sees_ros2_cp_and_tokens_but_cannot_put_cp_or_tokens_there(tmp_path, monkeypatch, mode):
    sb = StagedBus(tmp_path, monkeypatch, "ros2-bus", ["cav-1", "cav-2"], mode, cp={"encoding": "ros2"})
    plan, sessions, open_as = sb.plan, sb.sessions, sb.open_as
    r = plan.rsus[RSU]
    key = bus.K.cp_ros2(RSU)
    lock = threading.Lock()
    rsu_got: list[bytes] = []
    tokens_seen: list[str] = []

    try:
        rsu = open_as(("rsu", RSU), lambda: bus.peer([r.cp_listen]))
        names = cpm.ros2_tokens(RSU, str(rsu.zid()))
        for n in names:
            sessions.append(rsu.liveliness().declare_token(n))
        rsu.declare_subscriber(key, lambda s: rsu_got.append(s.payload.to_bytes()))
        rsu.liveliness().declare_subscriber(cpm.ros2_tokens_key(), lambda s: tokens_seen.append(str(s.key_expr)))
        pub = bus.datagram_publisher(rsu, key)
        cav = open_as(("cav", "cav-1"), lambda: bus.client_via(r.cp_listen, timeout_ms=1500))
        got: list[bytes] = []
        cav.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
        # the CAV (a ROS 2 tool with its credentials) receives CP on the rmw key and sees the tokens
        wait_until(lambda: pub.put(b"genuine") or b"genuine" in got, DEADLINE_S, "genuine ros2 CP", poll_s=0.02)
        lv = [str(rep.ok.key_expr) for rep in cav.liveliness().get(cpm.ros2_tokens_key(), timeout=2.0) if rep.ok]
        assert set(names) <= set(lv)
        # the attack: another CAV's credentials put CP on the rmw key and declare a publisher token
        hostile = open_as(("cav", "cav-2"), lambda: bus.client_via(r.cp_listen, timeout_ms=1500))
        fake_token = cpm.ros2_tokens(RSU, "abcdef0123456789")[1]
        sessions.append(hostile.liveliness().declare_token(fake_token))
        hpub = hostile.declare_publisher(key)

        def round_() -> None:
            hpub.put(b"forged")
            pub.put(b"marker")

        if mode == "closed":
            for _ in range(20):
                got.clear()
                wait_until(lambda: round_() or b"marker" in got, DEADLINE_S, "the marker", poll_s=0.02)
            with lock:
                assert b"forged" not in rsu_got + got
            assert fake_token not in tokens_seen
        else:
            wait_until(lambda: round_() or b"forged" in rsu_got, DEADLINE_S, "forged CP on the open bus", poll_s=0.02)
            wait_until(lambda: fake_token in tokens_seen, DEADLINE_S, "the forged token on the open bus")
    finally:
        sb.close()
