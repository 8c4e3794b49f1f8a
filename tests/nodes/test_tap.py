"""The bus tap's decoding (``tap_node.Tap``) and its MCAP sink, fed bytes by hand: no run, no zenoh."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed.messages import ego
from testbed.nodes import cp_message as cpm
from testbed.nodes.orchestrator import make_plan, plan_ports
from testbed.nodes.rsu_logic import rsu_map_origin
from testbed.nodes.runtime import pack_arrays
from testbed.nodes.tap import ListSink, NullSink, TapSink
from testbed.nodes.tap_node import Tap, subscriptions
from testbed.nodes.world_node import truth_message
from testbed.runs.scenario import parse_scenario
from testbed.twin.frame import GroundTruthFrame
from tests.messages.frames import frame

RSU = "rsu-1"


class _Log:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def exception(self, fmt: str, *args: object) -> None:
        self.lines.append(fmt % args)


@pytest.fixture
def plan_of(tmp_path):
    made = []

    def make(encoding: str = "compact", faults: list | None = None):
        scn = parse_scenario({"name": "tap", "seed": 1, "duration_s": 10.0,
                              "rsus": [{"id": RSU, "intersection": 1}],
                              "cavs": [{"id": "cav-1", "rsu": RSU}], "cp": {"encoding": encoding},
                              "faults": faults or []}, source="t.yaml")
        plan = make_plan(scn, tmp_path / f"run-{len(made)}")
        made.append(plan)
        return plan

    yield make
    for plan in made:
        from testbed.nodes import bus

        bus.release_ports(plan_ports(plan))


def _truth(t_twin: float) -> GroundTruthFrame:
    n = 2
    return GroundTruthFrame(t=t_twin, frame=int(round(t_twin * 10)), sumo_id=["veh0", "cav-1"],
                            category=np.array([0, 5], np.int8), length=np.array([4.5, 0.5]),
                            width=np.array([1.8, 0.5]), x=np.array([5.0, -3.0]), y=np.array([1.0, 2.0]),
                            yaw=np.array([0.5, -1.0]), v=np.full(n, 3.0), v_lon=np.array([3.0, 1.0]),
                            v_lat=np.zeros(n))


def test_a_list_sink_and_the_null_sink_are_tap_sinks() -> None:
    assert isinstance(ListSink(), TapSink) and isinstance(NullSink(), TapSink)
    assert not isinstance(object(), TapSink)


def test_truth_becomes_map_frame_records_on_the_run_clock(plan_of) -> None:
    plan = plan_of()
    sink = ListSink()
    tap = Tap(plan, [sink], _Log())
    tap.on_truth(RSU, truth_message(_truth(61.5), run_t=1.5, wall_ns=0))
    ((_, t, rsu, objects),) = sink.of("truth")
    ox, oy = rsu_map_origin(1)
    assert (t, rsu, [o.id for o in objects]) == (1.5, RSU, ["veh0", "cav-1"])
    assert (objects[0].x, objects[0].y) == (5.0 + ox, 1.0 + oy)
    assert [o.label for o in objects] == [1, 7]  # car, pedestrian: Autoware's codes
    assert objects[1].height == 1.75 and objects[0].yaw == 0.5


@pytest.mark.parametrize("encoding", ["compact", "ros2", "cpm"])
def test_cp_of_every_encoding_decodes_to_the_same_map_positions(plan_of, encoding) -> None:
    plan = plan_of(encoding)
    sink = ListSink()
    tap = Tap(plan, [sink], _Log())
    tap.on_truth(RSU, truth_message(_truth(64.0), run_t=4.0, wall_ns=0))  # the twin runs 60 s ahead
    ox, oy = rsu_map_origin(1)
    msg = frame(5, origin_xy=(ox, oy))
    msg.x[:] = np.linspace(-50, 50, 5)  # within a CPM's reach
    msg.y[:] = np.linspace(-40, 40, 5)
    if encoding == "compact":
        payload, att = bytes(cpm.encode(msg)), None
    else:
        payload, att = cpm.encode_foreign(msg, encoding, bytes(16))
    tap.on_cp(RSU, payload, att, recv_ns=msg.send_time_ns + 5)
    ((_, t, rsu, objects, enc, meta),) = sink.of("cp")
    assert (rsu, enc, meta.seq, meta.nbytes) == (RSU, encoding, 7, len(payload))
    assert t == pytest.approx(4.2 - 60.0)
    assert [o.x for o in objects] == pytest.approx((msg.x + ox).tolist(), abs=0.02)
    assert [o.y for o in objects] == pytest.approx((msg.y + oy).tolist(), abs=0.02)
    assert objects[1].id == f"{RSU}:70001" or encoding == "cpm"


def test_ego_topics_give_pose_mode_control_and_download(plan_of) -> None:
    plan = plan_of()
    sink = ListSink()
    tap = Tap(plan, [sink], _Log())
    tap.on_ego("cav-1", "odometry", ego.encode_odometry(1.0, "cav-1", 10.0, 20.0, 0.5, 4.0))
    tap.on_ego("cav-1", "mode", ego.encode_mode("local"))
    tap.on_ego("cav-1", "odometry", ego.encode_odometry(1.1, "cav-1", 10.4, 20.0, 0.5, 4.0))
    tap.on_ego("cav-1", "control", ego.encode_control(1.1, 4.5, 0.25))
    tap.on_ego("cav-1", "agent_download", ego.encode_download(1.2, "loaded", "a", 9, 9))
    (e1, e2) = sink.of("ego")
    assert (e1[1], e1[2], e1[3].x, e1[4]) == (1.0, "cav-1", 10.0, "conventional")
    assert (e2[3].x, e2[4]) == (10.4, "local")
    ((_, _, _, cmd),) = sink.of("control")
    assert (cmd.speed, cmd.steering_angle, cmd.mode) == (4.5, 0.25, "local")
    ((_, t, _, state),) = sink.of("download")
    assert (t, state.state, state.bytes_total) == (1.2, "loaded", 9)


def test_bad_samples_are_counted_not_raised(plan_of) -> None:
    plan = plan_of()
    sink = ListSink()
    tap = Tap(plan, [sink], _Log())
    tap.on_cp(RSU, b"LDCP" + bytes(10), None, 0)
    tap.on_ego("cav-1", "odometry", b"\x00\x01\x00\x00")
    tap.on_truth(RSU, b"not a truth message")
    assert tap.rejected == {"cp:truncated": 1, "odometry:malformed": 1, "truth:JSONDecodeError": 1}
    assert sink.calls == []


def _cavs(t: float, x: float = 30.0, y: float = 40.0) -> bytes:
    return pack_arrays({"run_t": t, "cavs": {"cav-1": [x, y, 0.0, 5.0, True]}}, {})


def test_without_the_links_nodes_stream_link_states_follow_the_cav_and_the_time_faults(plan_of) -> None:
    """The fallback: no link state heard from the links node; the plan's time faults and the range rule."""
    plan = plan_of(faults=[{"kind": "outage", "at_s": 1.0, "duration_s": 1.0, "cav": "cav-1", "link": "wifi"}])
    sink = ListSink()
    tap = Tap(plan, [sink], _Log())
    for t in (0.5, 1.5, 2.5):
        tap.on_cavs(RSU, _cavs(t, 12.0, 16.0))  # 20 m from the RSU
    tap.on_cavs(RSU, _cavs(3.5))  # 50 m: out of the Wi-Fi's 30 m
    wifi = [c for c in sink.of("link") if c[2] == "cav-1.wifi"]
    assert [(c[1], c[3].up, c[3].in_range, c[3].outage, c[3].distance_m, c[3].cause) for c in wifi] == [
        (0.5, True, True, False, 20.0, "start"), (1.5, False, True, True, 20.0, "outage on"),
        (2.5, True, True, False, 20.0, "outage off"), (3.5, False, False, False, 50.0, "range")]
    assert {c[3].source for c in sink.of("link")} == {"plan"}
    mm = [c[3] for c in sink.of("link") if c[2] == "cav-1.mmwave"]  # no fault on it
    assert [(s.up, s.outage) for s in mm] == [(True, False)] * 3 + [(False, False)]
    # every link of the twin, once per frame; those that follow no CAV without a distance
    assert {c[2] for c in sink.of("link")} == {ln.name for ln in plan.links}
    assert all(c[3].distance_m is None for c in sink.of("link") if c[2] in ("cav-1.cellular", f"{RSU}.backhaul"))
    assert tap.summary()["link_sources"]["cav-1.wifi"] == {"plan": 4}


def test_the_links_nodes_stream_gives_the_link_states_a_byte_outage_included(plan_of) -> None:
    """An outage the links node fired after N bytes is in no time fault of the plan: heard on the bus, the
    tap's records show it, with its cause and the links node's time; the links it did not hear of fall back."""
    plan = plan_of(faults=[{"kind": "outage", "after_bytes": 120_000, "duration_s": 2.0, "cav": "cav-1",
                            "link": "mmwave+wifi"}])
    sink = ListSink()
    tap = Tap(plan, [sink], _Log())

    def heard(name: str, **state) -> None:
        tap.on_link_state(name, ego.encode_link(0.0, name, **state))

    heard("cav-1.wifi", up=True, distance_m=None, cause="start", link_time_ns=100)
    tap.on_cavs(RSU, _cavs(0.5))
    heard("cav-1.wifi", up=False, distance_m=None, in_range=True, outage=True, cause="outage on after 120044 B",
          link_time_ns=200)
    tap.on_cavs(RSU, _cavs(0.6))
    heard("cav-1.wifi", up=True, distance_m=None, cause="outage off", link_time_ns=300)
    tap.on_cavs(RSU, _cavs(0.7))
    wifi = [c for c in sink.of("link") if c[2] == "cav-1.wifi"]
    assert [(c[1], c[3].up, c[3].outage, c[3].cause, c[3].since_ns, c[3].source) for c in wifi] == [
        (0.5, True, False, "start", 100, "links"), (0.6, False, True, "outage on after 120044 B", 200, "links"),
        (0.7, True, False, "outage off", 300, "links")]
    assert all(c[3].distance_m == 50.0 for c in wifi)  # the frame's distance
    # mmWave: nothing heard of it; the plan has no time fault for it, so it shows no outage
    mm = [c[3] for c in sink.of("link") if c[2] == "cav-1.mmwave"]
    assert [s.source for s in mm] == ["plan"] * 3 and not any(s.outage for s in mm)
    sources = tap.summary()["link_sources"]
    assert sources["cav-1.wifi"] == {"links": 3} and sources["cav-1.mmwave"] == {"plan": 3}


def test_bad_or_stale_link_states_are_counted_and_change_nothing(plan_of) -> None:
    plan = plan_of()
    sink = ListSink()
    tap = Tap(plan, [sink], _Log())
    tap.on_link_state("cav-1.wifi", ego.encode_link(0.0, "cav-1.wifi", True, None, cause="start", link_time_ns=500))
    tap.on_link_state("cav-1.wifi", b"\x00\x01\x00\x00")  # not CDR of a LinkState
    tap.on_link_state("cav-1.wifi", ego.encode_link(0.0, "cav-1.mmwave", False, None, outage=True, link_time_ns=600))
    tap.on_link_state("cav-1.wifi", ego.encode_link(0.0, "cav-1.wifi", False, None, outage=True, link_time_ns=400))
    assert tap.rejected == {"link_state:malformed": 1, "link_state:wrong_link": 1, "link_state:stale": 1}
    tap.on_cavs(RSU, _cavs(0.5))
    (wifi,) = [c[3] for c in sink.of("link") if c[2] == "cav-1.wifi"]
    assert wifi.up and wifi.source == "links" and wifi.since_ns == 500


def test_a_failing_sink_is_dropped_and_the_others_go_on(plan_of) -> None:
    class Broken(NullSink):
        def truth(self, *a: object) -> None:
            raise RuntimeError("boom")

    plan = plan_of()
    good, log = ListSink(), _Log()
    tap = Tap(plan, [Broken(), good], log)
    for k in range(3):
        tap.on_truth(RSU, truth_message(_truth(60.0 + k / 10), run_t=k / 10, wall_ns=0))
    assert len(good.of("truth")) == 3 and tap.dropped_sinks == ["Broken"]
    assert len(log.lines) == 1 and "Broken" in log.lines[0]
    tap.close()
    assert good.closed


def test_the_tap_subscribes_to_every_source_of_the_run(plan_of) -> None:
    plan = plan_of("ros2")
    subs = subscriptions(plan)
    assert set(subs) == {f"world:{RSU}", f"rsu:{RSU}"}
    assert [k for k, _, _ in subs[f"rsu:{RSU}"]] == [cpm.ros2_keyexpr(RSU)]
    kinds = {kind for _, kind, _ in subs[f"world:{RSU}"]}
    assert kinds == {"truth", "cavs", "link_state", *ego.CAV_TOPICS}
    # each link's state, on its rmw_zenoh key, on the world of its RSU
    assert sorted((k, arg) for k, kind, arg in subs[f"world:{RSU}"] if kind == "link_state") == \
        sorted((ego.keyexpr("link", ln.name), ln.name) for ln in plan.links)


def test_the_mcap_sink_writes_what_mcap_and_a_plain_rosbags_read(plan_of, tmp_path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from testbed.messages.recording import McapRecorder, read_counts
    from testbed.nodes.tap_mcap import McapSink

    plan = plan_of()
    path = tmp_path / "run.mcap"
    sink, log = McapSink(McapRecorder(path, epoch_ns=1_000_000_000_000)), _Log()
    tap = Tap(plan, [sink], log)
    for k in range(3):
        tap.on_truth(RSU, truth_message(_truth(60.0 + k / 10), run_t=k / 10, wall_ns=0))
        tap.on_ego("cav-1", "odometry", ego.encode_odometry(k / 10, "cav-1", 10.0 + k, 20.0, 0.5, 4.0))
    cp = frame(4, origin_xy=rsu_map_origin(1))
    cp.t = 60.15
    tap.on_cp(RSU, bytes(cpm.encode(cp)), None, 0)
    tap.on_ego("cav-1", "agent_download", ego.encode_download(0.2, "failed", "a", 0, 0, "timeout"))
    tap.on_cavs(RSU, pack_arrays({"run_t": 0.2, "cavs": {"cav-1": [3.0, 4.0, 0.0, 5.0, True]}}, {}))
    assert not path.exists()  # written to .part until closed
    tap.close()
    assert log.lines == [] and tap.dropped_sinks == []
    counts = read_counts(path)
    assert counts == {"/ldt/rsu_1/truth": 3, "/ldt/cav_1/odometry": 3, "/ldt/cav_1/mode": 1,
                      "/ldt/rsu_1/objects": 1, "/ldt/cav_1/agent_download": 1,
                      **{ego.topic("link", ln.name): 1 for ln in plan.links}}
    assert sum(counts.values()) == sum(tap.records.values()) + 1  # + the mode message
    with open(path, "rb") as fh:
        decoded = {ch.topic: m for _, ch, _, m in make_reader(fh, decoder_factories=[DecoderFactory()])
                   .iter_decoded_messages()}
    assert decoded["/ldt/cav_1/odometry"].pose.pose.position.x == 12.0
    assert decoded["/ldt/cav_1/agent_download"].detail == "timeout"
    # a plain rosbags, with none of the testbed's types: the file's schemas are enough
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        got = {c.topic: c.msgcount for c in reader.connections}
        msgs = {c.topic: reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()}
    assert got == counts
    assert len(msgs["/ldt/rsu_1/objects"].objects) == 4
    assert msgs["/ldt/rsu_1/truth"].objects[0].shape.dimensions.x == 4.5
    assert math.isclose(msgs["/ldt/cav_1/odometry"].twist.twist.linear.x, 4.0)
