"""``ros2_pub.Ros2Topics``: rmw_zenoh's tokens and attachment, and no encoding while nobody listens."""

from __future__ import annotations

import zenoh

from testbed.messages import ego, rmw_zenoh
from testbed.nodes import bus
from tests.waiting import wait_until


def test_a_topic_is_encoded_and_put_only_while_a_subscriber_matches() -> None:
    port = bus.free_port()
    ep = bus.endpoint("tcp", port)
    sessions: list[zenoh.Session] = []
    try:
        world = bus.peer([ep])
        sessions.append(world)
        cav = bus.client_via(ep)
        sessions.append(cav)
        from testbed.nodes.ros2_pub import Ros2Topics

        topics = Ros2Topics(cav, "cav-1", ego.CAV_TOPICS)
        made: list[int] = []

        def make() -> bytes:
            made.append(1)
            return ego.encode_mode("local")

        assert topics.put("mode", make) is False and made == []  # nobody listens: nothing built
        watcher = bus.client_via(ep)
        sessions.append(watcher)
        got: list[tuple[bytes, bytes]] = []
        watcher.declare_subscriber(ego.keyexpr("mode", "cav-1"),
                                   lambda s: got.append((s.payload.to_bytes(), s.attachment.to_bytes())))
        tokens = [str(r.ok.key_expr) for r in watcher.liveliness().get(ego.tokens_key("cav-1"), timeout=2.0) if r.ok]
        assert set(tokens) == set(ego.tokens("cav-1", ego.CAV_TOPICS, str(cav.zid()))[0])
        wait_until(lambda: topics.put("mode", make) and bool(got), 10.0, "the mode on the rmw key", poll_s=0.05)
        payload, att = got[0]
        assert ego.decode_mode(payload) == "local"
        a = rmw_zenoh.decode_attachment(att)
        assert a.gid == topics.gids["mode"] and a.sequence_number >= 1 and a.source_timestamp_ns > 0
        assert topics.sent["mode"] == len(made) >= 1
        topics.undeclare()
    finally:
        for s in reversed(sessions):
            s.close()


def test_the_worlds_truth_topic_is_the_frame_in_the_map_frame() -> None:
    import numpy as np

    from testbed.nodes.ros2_pub import truth_cdr
    from testbed.twin.frame import GroundTruthFrame

    gt = GroundTruthFrame(t=61.0, frame=610, sumo_id=["veh0", "ped3"], category=np.array([2, 5], np.int8),
                          length=np.array([9.0, 0.5]), width=np.array([2.5, 0.5]), x=np.array([5.0, -3.0]),
                          y=np.array([1.0, 2.0]), yaw=np.array([0.5, -1.0]), v=np.ones(2), v_lon=np.array([3.0, 1.0]),
                          v_lat=np.zeros(2))
    d = ego.decode_objects(truth_cdr(gt, 1.0, (100.0, -50.0)))
    assert d["t"] == 1.0 and d["x"] == [105.0, 97.0] and d["y"] == [-49.0, -48.0]
    assert d["label"] == [3, 7]  # bus, pedestrian (Autoware's codes)
    assert d["uuid"] == [ego.object_uuid("veh0").tobytes().hex(), ego.object_uuid("ped3").tobytes().hex()]
    assert d["height"] == [3.2, 1.75] and d["yaw"] == [0.5, -1.0]
