"""MCAP recordings: the recorder's file, its checks, and ``ldt twin record --mcap``'s frames."""

from __future__ import annotations

import numpy as np
import pytest

from testbed.errors import UserError
from testbed.messages import ego
from testbed.messages.recording import McapRecorder, check_output, read_counts


def test_the_file_appears_complete_or_not_at_all(tmp_path) -> None:
    path = tmp_path / "a.mcap"
    rec = McapRecorder(path, epoch_ns=10**18)
    for k in range(4):
        rec.write("/ldt/cav_1/mode", ego.MODE, k * 0.1, ego.encode_mode("local"))
    assert not path.exists() and (tmp_path / "a.mcap.part").exists()
    rec.close()
    rec.close()  # twice is harmless
    assert path.exists() and not (tmp_path / "a.mcap.part").exists()
    assert read_counts(path) == {"/ldt/cav_1/mode": 4} == dict(rec.counts)
    with pytest.raises(ValueError, match="closed"):
        rec.write("/x", ego.MODE, 0.0, ego.encode_mode("local"))


def test_log_times_are_the_epoch_plus_the_run_clock(tmp_path) -> None:
    from mcap.reader import make_reader

    path = tmp_path / "t.mcap"
    with McapRecorder(path, epoch_ns=5_000_000_000, metadata={"scenario": "s"}) as rec:
        rec.write("/ldt/cav_1/odometry", ego.ODOMETRY, 1.25, ego.encode_odometry(1.25, "cav-1", 0, 0, 0, 0))
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        ((schema, channel, msg),) = list(reader.iter_messages())
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert msg.log_time == 6_250_000_000 and channel.message_encoding == "cdr"
    assert schema.encoding == "ros2msg" and schema.name == ego.ODOMETRY
    assert meta == {"ldt": {"scenario": "s"}}


def test_an_output_is_checked_before_anything_runs(tmp_path) -> None:
    assert check_output(tmp_path / "new.mcap") == (tmp_path / "new.mcap").resolve()
    (tmp_path / "old.mcap").write_bytes(b"")
    for bad, why in ((tmp_path / "old.mcap", "exists"), (tmp_path / "no" / "x.mcap", "does not exist"),
                     (tmp_path / "x.bag", "end in .mcap")):
        with pytest.raises(UserError, match=why):
            check_output(bad)


def test_twin_records_truth_and_perceived_objects_per_frame_in_the_map_frame(tmp_path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from testbed.twin.frame import GroundTruthFrame, PerceivedFrame
    from testbed.twin.record import _McapLog

    path = tmp_path / "twin.mcap"
    log = _McapLog(path, "rsu-1", (100.0, 200.0), "1")
    for k in range(3):
        gt = GroundTruthFrame(t=60.0 + k / 10, frame=k, sumo_id=["veh0", "ped0"], category=np.array([0, 5], np.int8),
                              length=np.array([4.5, 0.5]), width=np.array([1.8, 0.5]), x=np.array([1.0, 2.0]),
                              y=np.array([3.0, 4.0]), yaw=np.zeros(2), v=np.ones(2), v_lon=np.ones(2),
                              v_lat=np.zeros(2))
        pf = PerceivedFrame(t=gt.t, frame=k, rsu_id="rsu-1", track_id=np.array([7]), category=np.array([0], np.int8),
                            length=np.array([4.4]), width=np.array([1.7]), x=np.array([1.1]), y=np.array([3.1]),
                            yaw=np.zeros(1), v=np.ones(1), v_lon=np.ones(1), v_lat=np.zeros(1))
        log.add(gt, pf)
    log.close()
    assert read_counts(path) == {"/ldt/rsu_1/truth": 3, "/ldt/rsu_1/objects": 3}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        msgs = [(c.topic, reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages()]
    truth = [m for topic, m in msgs if topic == "/ldt/rsu_1/truth"]
    seen = [m for topic, m in msgs if topic == "/ldt/rsu_1/objects"]
    p = truth[0].objects[1].kinematics.pose_with_covariance.pose.position
    assert (p.x, p.y) == (102.0, 204.0) and truth[0].objects[1].classification[0].label == 7
    assert bytes(seen[2].objects[0].object_id.uuid[:4]) == (7).to_bytes(4, "little")
    assert seen[2].header.stamp.sec == 60 and seen[2].header.stamp.nanosec == 200_000_000
