"""Ego and world ROS 2 messages: round trips through rosbags, topics and keys, bad bytes refused."""

from __future__ import annotations

import math

import pytest

from testbed.messages import MessageDecodeError, ego, rmw_zenoh


def test_odometry_round_trips_field_by_field_through_rosbags() -> None:
    buf = ego.encode_odometry(12.3, "cav-1", 100.5, -20.25, 1.2, 7.5, yaw_rate=0.1)
    m = ego.typestore().deserialize_cdr(buf, ego.ODOMETRY)
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (12, 300_000_000, "map")
    assert m.child_frame_id == "cav-1/base_link"
    assert (m.pose.pose.position.x, m.pose.pose.position.y) == (100.5, -20.25)
    assert m.pose.pose.orientation.z == pytest.approx(math.sin(0.6))
    assert m.pose.pose.orientation.w == pytest.approx(math.cos(0.6))
    assert (m.twist.twist.linear.x, m.twist.twist.angular.z) == (7.5, 0.1)
    assert ego.decode_odometry(buf) == pytest.approx({"t": 12.3, "x": 100.5, "y": -20.25, "yaw": 1.2, "v": 7.5,
                                                      "yaw_rate": 0.1})


def test_control_is_autowares_message_with_speed_and_steering() -> None:
    buf = ego.encode_control(3.0, 4.25, -0.125)
    m = ego.typestore().deserialize_cdr(buf, ego.CONTROL)
    assert m.longitudinal.velocity == 4.25 and m.lateral.steering_tire_angle == -0.125
    assert not m.longitudinal.is_defined_acceleration and m.stamp.sec == 3
    assert ego.decode_control(buf) == {"t": 3.0, "speed": 4.25, "steering_angle": -0.125}


def test_download_mode_and_link_round_trip() -> None:
    d = ego.decode_download(ego.encode_download(5.5, "failed", "intersection-1-right", 10, 2_490_000, "timeout"))
    assert d == {"t": 5.5, "state": "failed", "agent": "intersection-1-right", "bytes_done": 10,
                 "bytes_total": 2_490_000, "detail": "timeout"}
    m = ego.typestore().deserialize_cdr(ego.encode_download(1.0, "loaded"), ego.DOWNLOAD)
    assert m.state == 2  # the .msg's STATE_LOADED
    assert ego.decode_mode(ego.encode_mode("local")) == "local"
    assert ego.decode_link(ego.encode_link(2.0, "wifi-cav-1", False, 35.5, in_range=True, outage=True,
                                           cause="outage on after 120000 B", link_time_ns=17)) == {
        "t": 2.0, "link": "wifi-cav-1", "up": False, "in_range": True, "outage": True, "distance_m": 35.5,
        "cause": "outage on after 120000 B", "link_time_ns": 17}
    d = ego.decode_link(ego.encode_link(2.0, "x", True, None))
    assert d["distance_m"] is None and d["link_time_ns"] is None and d["outage"] is False
    assert ego.decode_link(ego.encode_link(2.0, "x", False, 80.0, in_range=False))["outage"] is False
    with pytest.raises(ValueError, match="download state"):
        ego.encode_download(1.0, "half-done")


def test_objects_keep_positions_labels_and_ids() -> None:
    buf = ego.encode_objects(1.0, ["veh0", 7], [1, 7], [10.0, 20.0], [30.0, 40.0], [0.0, 1.0], [4.5, 0.5],
                             [1.8, 0.5], [1.5, 1.7], [3.0, 1.0], existence_probability=[1.0, 0.9])
    d = ego.decode_objects(buf)
    assert d["uuid"] == [ego.object_uuid("veh0").tobytes().hex(), "07" + "00" * 15]
    assert d["label"] == [1, 7] and d["x"] == [10.0, 20.0] and d["y"] == [30.0, 40.0]
    assert d["yaw"] == pytest.approx([0.0, 1.0]) and d["length"] == [4.5, 0.5]
    assert d["existence_probability"] == pytest.approx([1.0, 0.9])
    m = ego.typestore().deserialize_cdr(buf, ego.TRUTH)
    assert m.objects[0].kinematics.pose_with_covariance.pose.position.z == 0.75  # the box's centre


def test_topics_and_keys_follow_rmw_zenoh() -> None:
    assert ego.topic("odometry", "cav-1") == "/ldt/cav_1/odometry"
    assert ego.topic("truth", "rsu-1") == "/ldt/rsu_1/truth"
    assert ego.topic("link", "wifi-cav-1") == "/ldt/links/wifi_cav_1/state"
    # std_msgs/String's hash as rmw_zenoh's docs/design.md gives it
    assert ego.type_hash(ego.MODE) == "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    key = ego.keyexpr("odometry", "cav-1")
    assert key.startswith("0/ldt/cav_1/odometry/nav_msgs::msg::dds_::Odometry_/RIHS01_")
    names, gids = ego.tokens("cav-1", ego.CAV_TOPICS, "1a2b")
    assert names[0] == "@ros2_lv/0/1a2b/0/0/NN/%/%/ldt_cav_1"
    assert names[1].startswith("@ros2_lv/0/1a2b/0/1/MP/%/%/ldt_cav_1/%ldt%cav_1%odometry/nav_msgs::msg::dds_::")
    assert gids["odometry"] == rmw_zenoh.entity_gid(names[1]) and len(set(gids.values())) == 4


def test_a_cavs_token_key_admits_its_own_tokens_only() -> None:
    import zenoh

    mine = zenoh.KeyExpr(ego.tokens_key("cav-1"))
    own, _ = ego.tokens("cav-1", ego.CAV_TOPICS, "1a2b")
    other, _ = ego.tokens("cav-2", ego.CAV_TOPICS, "1a2b")
    assert all(mine.includes(zenoh.KeyExpr(n)) for n in own)
    assert not any(mine.includes(zenoh.KeyExpr(n)) for n in other)


@pytest.mark.parametrize("decode,buf", [
    (ego.decode_odometry, ego.encode_odometry(1.0, "c", 1.0, 2.0, 0.0, 1.0)[:-9]),
    (ego.decode_control, b"\x00\x01\x00\x00garbage"),
    (ego.decode_objects, ego.encode_objects(1.0, ["a"], [1], [1.0], [1.0], [0.0], [1.0], [1.0], [1.0], [0.0])[:50]),
    (ego.decode_download, b""),
], ids=["odometry-truncated", "control-garbage", "objects-truncated", "download-empty"])
def test_truncated_or_foreign_bytes_are_refused_as_malformed(decode, buf) -> None:  # noqa: ANN001
    with pytest.raises(MessageDecodeError) as err:
        decode(buf)
    assert err.value.reason == "malformed"


def test_a_non_finite_odometry_is_absurd() -> None:
    with pytest.raises(MessageDecodeError) as err:
        ego.decode_odometry(ego.encode_odometry(1.0, "c", math.nan, 2.0, 0.0, 1.0))
    assert err.value.reason == "absurd"


def test_every_schema_text_parses_with_mcap_ros2_support() -> None:
    from mcap_ros2._dynamic import generate_dynamic

    for kind in ego.TOPICS:
        ros_type = ego.type_of(kind)
        assert ros_type in generate_dynamic(ros_type, ego.msgdef(ros_type))


def test_a_link_state_that_contradicts_itself_is_refused() -> None:
    """``up`` is "in range and not in an outage": a message that says otherwise, or a negative distance
    or time, is not a state the links node makes."""
    from testbed.messages import MessageDecodeError

    T = ego.typestore().types

    def raw(**changes) -> bytes:
        fields = dict(header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0),
                                                      frame_id="map"),
                      link="cav-1.wifi", up=True, in_range=True, outage=False, distance_m=3.0, cause="range",
                      link_time_ns=5)
        fields.update(changes)
        return bytes(ego.typestore().serialize_cdr(T[ego.LINK](**fields), ego.LINK))

    assert ego.decode_link(raw())["up"] is True
    for bad in ({"outage": True}, {"in_range": False}, {"up": False}, {"distance_m": -1.0},
                {"distance_m": float("inf")}, {"link_time_ns": -3}):
        with pytest.raises(MessageDecodeError) as err:
            ego.decode_link(raw(**bad))
        assert err.value.reason == "absurd", bad
    with pytest.raises(MessageDecodeError):
        ego.decode_link(raw()[:-6])
