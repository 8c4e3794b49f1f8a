"""The Foxglove server sends scene updates to a test client (issue 24).

The view serves on a free loopback port; a plain WebSocket client (``tests/view/foxglove_client``)
speaks the SDK's protocol, subscribes, and decodes what arrives with protobuf from the advertised
schema, as the Foxglove app does. No run: the records are made by hand, the tables written by hand.
"""

from __future__ import annotations

import asyncio
import json
import math
import socket

import pytest

pytest.importorskip("foxglove")
pytest.importorskip("websockets")
pytest.importorskip("google.protobuf")

from testbed.errors import UserError  # noqa: E402
from testbed.nodes.tap import CpMeta, DownloadState, LinkState, ObjectRecord, Odometry  # noqa: E402
from testbed.view.foxglove_view import (  # noqa: E402
    FoxgloveView,
    RsuView,
    ViewLayout,
    cp_offset_m,
    parse_port,
)
from testbed.view.live_tables import LiveTables  # noqa: E402
from testbed.view.mapgeo import parse_network  # noqa: E402
from tests.view.foxglove_client import Client  # noqa: E402

NET = """<net>
  <edge id="in" from="W" to="C"><lane id="in_0" index="0" width="3.20" shape="-50.00,-1.60 -8.00,-1.60"/></edge>
  <edge id="out" from="C" to="E"><lane id="out_0" index="0" width="3.20" shape="8.00,-1.60 50.00,-1.60"/>
    <lane id="out_1" index="1" allow="pedestrian" width="2.00" shape="8.00,-4.00 50.00,-4.00"/></edge>
  <junction id="C" type="priority" shape="-8.00,-8.00 8.00,-8.00 8.00,8.00 -8.00,8.00"/>
</net>"""
RSU = "rsu-1"
CAV = "cav-1"
ORIGIN = (9.0, 9.0)


def _layout() -> ViewLayout:
    rsu = RsuView(RSU, ORIGIN, 50.0, parse_network(NET))
    return ViewLayout({RSU: rsu}, {CAV: RSU}, {f"{CAV}.wifi": CAV}, {f"{CAV}.wifi": RSU}, {f"{CAV}.wifi": 50.0})


def _obj(oid: str, x: float, y: float, yaw: float = 0.0) -> ObjectRecord:
    return ObjectRecord(oid, 1, x, y, yaw, 4.4, 1.8, 1.5, 5.0)


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _by_id(update) -> dict:
    return {e.id: e for e in update.entities}


async def _collect(client: Client, wanted: dict[str, int], timeout_s: float = 5.0) -> dict[str, list]:
    """Messages by topic until each topic of ``wanted`` has at least that many."""
    got: dict[str, list] = {}
    while any(len(got.get(t, [])) < n for t, n in wanted.items()):
        topic, _, msg = await client.next_message(timeout_s)
        got.setdefault(topic, []).append(msg)
    return got


NOW_NS = 1_766_300_000_123_456_789  # the injected wall clock


def test_the_server_sends_scene_updates_to_a_client_and_frees_its_port() -> None:
    view = FoxgloveView(_layout(), port=0, clock_ns=lambda: NOW_NS)
    port = view.port
    topics = ["/map", "/truth", "/cp", "/cavs", "/links", "/events", f"/rsu/{RSU}/cp"]

    async def scenario() -> dict[str, list]:
        client = await Client.connect(view.url)
        try:
            await client.wait_channels(topics)
            assert client.channels["/truth"]["schemaName"] == "foxglove.SceneUpdate"
            await client.subscribe(topics)
            assert await asyncio.to_thread(view.wait_subscribed, topics, 5.0)
            truth = [_obj("veh0", 1.0, 2.0, 0.5), _obj("veh1", -20.0, -1.6, math.pi)]
            view.truth(1.0, RSU, truth)
            view.cp(1.0, RSU, [_obj("rsu-1:3", 1.3, 2.4, 0.5), _obj("rsu-1:4", -20.0, -1.6)], "ros2",
                    CpMeta(seq=10, send_time_ns=1_000_000_000, recv_time_ns=1_002_500_000, nbytes=3456,
                           origin_x=ORIGIN[0], origin_y=ORIGIN[1]))
            view.ego(1.0, CAV, Odometry(-30.0, -1.6, 0.0, 8.0), "conventional")
            view.ego(1.1, CAV, Odometry(-29.2, -1.6, 0.0, 8.0), "local")
            view.download(1.1, CAV, DownloadState("loaded", "intersection-1-right", 2_490_000, 2_490_000))
            view.link(1.1, f"{CAV}.wifi", LinkState(up=False, in_range=True, outage=True, distance_m=40.1,
                                                    cause="outage on after 120000 B"))
            # the outage is over, but the CAV left the 50 m range
            view.link(1.2, f"{CAV}.wifi", LinkState(up=False, in_range=False, outage=False, distance_m=50.5,
                                                    cause="range"))
            return await _collect(client, {"/map": 1, "/truth": 1, "/cp": 1, "/cavs": 3, "/links": 2,
                                           "/events": 4, f"/rsu/{RSU}/cp": 1})
        finally:
            await client.close()

    try:
        got = asyncio.run(scenario())
    finally:
        view.close()

    # the map: the two road lanes as ribbons of their width, the sidewalk, the junction, the range circle
    (map_entity,) = got["/map"][-1].entities
    assert map_entity.id == f"map/{RSU}" and map_entity.frame_id == f"map-{RSU}"
    widths = sorted(round(line.thickness, 2) for line in map_entity.lines)
    assert widths == [0.1, 0.12, 2.0, 3.2, 3.2]
    assert [(p.x, p.y) for p in map_entity.lines[0].points] == [(-50.0, -1.6), (-8.0, -1.6)]

    # ground truth: one box per object, where the record put it, turned by its yaw
    truth = _by_id(got["/truth"][0])[f"truth/{RSU}"]
    assert truth.frame_id == f"map-{RSU}"
    # stamped now: Foxglove counts the 0.5 s lifetime from the stamp (an unstamped entity would be gone at once)
    assert (truth.timestamp.seconds, truth.timestamp.nanos) == divmod(NOW_NS, 10**9)
    assert (truth.lifetime.seconds, truth.lifetime.nanos) == (0, 500_000_000)
    assert [(c.pose.position.x, c.pose.position.y) for c in truth.cubes] == [(1.0, 2.0), (-20.0, -1.6)]
    assert truth.cubes[0].size.x == pytest.approx(4.4) and truth.cubes[0].size.y == pytest.approx(1.8)
    q = truth.cubes[0].pose.orientation
    assert 2 * math.atan2(q.z, q.w) == pytest.approx(0.5)

    # the RSU's CP: its objects, and the label with the offset to the frame's truth (0.5 m and 0 m)
    cp = _by_id(got["/cp"][0])
    assert [(c.pose.position.x, c.pose.position.y) for c in cp[f"cp/{RSU}"].cubes] == [(1.3, 2.4), (-20.0, -1.6)]
    label = cp[f"cp-label/{RSU}"].texts[0].text
    assert "CP #10" in label and "3456 B ros2" in label and "tap 2.5 ms" in label and "offset 0.25 m" in label
    message = got[f"/rsu/{RSU}/cp"][0]
    assert message["seq"] == 10 and message["offset_m"] == pytest.approx(0.25)

    # the CAV: coloured by who drives; the hand-over is an event
    first, second = (_by_id(u)[f"cav/{CAV}"] for u in got["/cavs"][:2])
    assert "planner" in first.texts[0].text and "local agent" in second.texts[0].text
    assert second.cubes[0].pose.position.x == pytest.approx(-29.2)
    assert second.cubes[0].color.g > 0.7 > first.cubes[0].color.g  # green: the agent drives
    events = [e.message for e in got["/events"]]
    assert any(f"{CAV}: planner -> local agent drives" in e for e in events), events
    assert any(f"{CAV}.wifi down (outage on after 120000 B) at 40.1 m" in e for e in events), events
    assert any(f"{CAV}.wifi out of range (range) at 50.5 m" in e for e in events), events
    assert any(f"{CAV}: download loaded intersection-1-right" in e for e in events), events
    assert "agent intersection-1-right: loaded 2.49/2.49 MB" in _by_id(got["/cavs"][2])[f"cav/{CAV}"].texts[0].text

    # the link: a red line from the RSU to the CAV in the outage, grey out of range
    down, away = (_by_id(u)[f"link/{CAV}.wifi"] for u in got["/links"][:2])
    assert [(p.x, p.y) for p in down.lines[0].points] == [ORIGIN, (-29.2, -1.6)]
    assert down.lines[0].color.r > 0.9 > down.lines[0].color.g and "DOWN 40.1 m" in down.texts[0].text
    assert "out of range 50.5 m" in away.texts[0].text and away.lines[0].color.r < 0.9

    assert not _port_open(port), "the view's port is still open after close()"


def _write(path, rows) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as fh:
        for row in rows:
            fh.write(json.dumps(row) + "\n")


def test_the_cavs_measurements_reach_the_client_per_second(tmp_path) -> None:
    """The per-second CP figures and the fused view, read from the run's tables as the nodes write them."""
    tables = tmp_path / "tables"
    _write(tables / "cp_tx" / f"{RSU}.jsonl",
           [{"seq": s, "frame": s, "run_t": s * 0.1, "send_ns": s, "bytes": 100, "objects": 1, "sent": True}
            for s in range(10)])
    _write(tables / "cp_rx" / "cavs.jsonl",
           [{"cav": CAV, "rsu": RSU, "seq": s, "latency_ms": 2.0 + s} for s in (0, 1, 2, 3, 4, 5, 9)])
    _write(tables / "cp_fused" / "cavs.jsonl",
           [{"cav": CAV, "rsu": RSU, "k": 5, "source": "cp", "x": 1.0, "y": -2.0},
            {"cav": CAV, "rsu": RSU, "k": 5, "source": "both", "x": 3.0, "y": 4.0},
            {"cav": CAV, "rsu": RSU, "k": 6, "source": "cp", "x": 1.1, "y": -2.0}])
    view = FoxgloveView(_layout(), port=0, tables=LiveTables(tmp_path, {CAV: RSU}))
    topics = [f"/kpi/{CAV}", "/fused"]

    async def scenario():
        client = await Client.connect(view.url)
        try:
            await client.wait_channels(topics)
            await client.subscribe(topics)
            assert await asyncio.to_thread(view.wait_subscribed, topics, 5.0)
            view.truth(4.0, RSU, [])  # second 0 is final 3 s after it ended
            return await _collect(client, {f"/kpi/{CAV}": 1, "/fused": 1})
        finally:
            await client.close()

    try:
        got = asyncio.run(scenario())
    finally:
        view.close()
    kpi = got[f"/kpi/{CAV}"][0]
    assert (kpi["second"], kpi["sent"], kpi["received"]) == (0, 10, 7)
    assert kpi["delivery"] == pytest.approx(0.7)
    assert kpi["latency_p50_ms"] == pytest.approx(5.0) and kpi["latency_max_ms"] == pytest.approx(11.0)
    fused = _by_id(got["/fused"][0])[f"fused/{CAV}"]
    # step 5 (complete once step 6 arrived), moved from the RSU's frame to the map by the RSU's position
    assert [(s.pose.position.x, s.pose.position.y) for s in fused.spheres] == [(10.0, 7.0), (12.0, 13.0)]


def test_a_taken_port_is_named() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        with pytest.raises(UserError, match=f"--view {taken}: cannot serve"):
            FoxgloveView(_layout(), port=taken)


def test_the_port_is_checked() -> None:
    assert parse_port("9000") == 9000 and parse_port(None) == 8765
    for bad in ("80", "70000", "x"):
        with pytest.raises(UserError, match="--view"):
            parse_port(bad)


def test_the_cp_offset_is_the_mean_distance_to_the_nearest_truth() -> None:
    truth = [_obj("a", 0.0, 0.0), _obj("b", 10.0, 0.0)]
    assert cp_offset_m([_obj("x", 0.0, 3.0), _obj("y", 10.0, 1.0)], truth) == pytest.approx(2.0)
    assert cp_offset_m([], truth) is None and cp_offset_m([_obj("x", 0, 0)], []) is None


def test_the_tap_builds_the_view_of_a_planned_run_and_feeds_it(tmp_path) -> None:
    """``sink_for_run`` (the tap's factory) lays out the plan's twins, CAVs and links; the tap's own decoding
    (``tap_node.Tap``, fed the bytes a world and a CAV put on the bus) then reaches a client as scenes."""
    pytest.importorskip("zenoh")
    pytest.importorskip("sumolib")
    import numpy as np

    from testbed.messages import ego
    from testbed.nodes import bus
    from testbed.nodes.orchestrator import make_plan, plan_ports
    from testbed.nodes.rsu_logic import rsu_map_origin
    from testbed.nodes.runtime import pack_arrays
    from testbed.nodes.tap import SINK_FACTORIES, TapSink
    from testbed.nodes.tap_node import Tap
    from testbed.nodes.world_node import truth_message
    from testbed.runs.scenario import parse_scenario
    from testbed.twin.frame import GroundTruthFrame
    from testbed.view.foxglove_view import sink_for_run

    assert SINK_FACTORIES["view"] == "testbed.view.foxglove_view:sink_for_run"
    scn = parse_scenario({"name": "view", "seed": 1, "duration_s": 10.0, "rsus": [{"id": RSU, "intersection": 1}],
                          "cavs": [{"id": CAV, "rsu": RSU}],
                          "faults": [{"kind": "outage", "at_s": 1.0, "duration_s": 1.0, "cav": CAV, "link": "wifi"}]},
                         source="t.yaml")
    plan = make_plan(scn, tmp_path / "run")
    port = bus.free_port()
    try:
        view = sink_for_run(str(port), plan)
    finally:
        bus.release_ports(plan_ports(plan))
    ox, oy = rsu_map_origin(1)
    topics = ["/truth", "/cavs", "/links"]

    class _Log:
        def exception(self, fmt: str, *args: object) -> None:
            raise AssertionError(fmt % args)

    async def scenario():
        client = await Client.connect(view.url)
        try:
            await client.wait_channels(topics)
            await client.subscribe(topics)
            assert await asyncio.to_thread(view.wait_subscribed, topics, 5.0)
            tap = Tap(plan, [view], _Log())
            gt = GroundTruthFrame(t=61.5, frame=615, sumo_id=["veh0"], category=np.array([0], np.int8),
                                  length=np.array([4.5]), width=np.array([1.8]), x=np.array([5.0]),
                                  y=np.array([1.0]), yaw=np.array([0.5]), v=np.array([3.0]), v_lon=np.array([3.0]),
                                  v_lat=np.zeros(1))
            tap.on_truth(RSU, truth_message(gt, run_t=1.5, wall_ns=0))
            tap.on_ego(CAV, "mode", ego.encode_mode("local"))
            tap.on_ego(CAV, "odometry", ego.encode_odometry(1.5, CAV, ox - 12.0, oy + 16.0, 0.0, 4.0))
            tap.on_cavs(RSU, pack_arrays({"run_t": 1.5, "cavs": {CAV: [-12.0, 16.0, 0.0, 4.0, True]}}, {}))
            return await _collect(client, {"/truth": 1, "/cavs": 1, "/links": 4})
        finally:
            await client.close()

    try:
        assert isinstance(view, TapSink) and view.port == port
        layout = view.layout
        assert dict(layout.cav_rsu) == {CAV: RSU} and layout.rsus[RSU].origin == (ox, oy)
        assert sum(lane.kind == "road" for lane in layout.rsus[RSU].geometry.lanes) >= 4
        assert layout.link_cav[f"{CAV}.wifi"] == CAV and layout.link_rsu[f"{CAV}.wifi"] == RSU
        assert view.tables is not None and view.tables.cp.cav_rsu == {CAV: RSU}
        got = asyncio.run(scenario())
    finally:
        view.close()
    (cube,) = _by_id(got["/truth"][0])[f"truth/{RSU}"].cubes
    assert (cube.pose.position.x, cube.pose.position.y) == (5.0 + ox, 1.0 + oy)  # the RSU's frame on the map
    cav = _by_id(got["/cavs"][0])[f"cav/{CAV}"]
    assert "local agent" in cav.texts[0].text and cav.cubes[0].pose.position.y == pytest.approx(oy + 16.0)
    links = {e.id: e for u in got["/links"] for e in u.entities}
    assert "DOWN 20.0 m" in links[f"link/{CAV}.wifi"].texts[0].text  # the outage fault holds it at 1.5 s
    assert "up 20.0 m" in links[f"link/{CAV}.mmwave"].texts[0].text  # inside its 30 m
    # the links that follow no CAV: a label at their RSU, no distance
    assert links[f"link/{CAV}.cellular"].texts[0].text == f"{CAV}.cellular up"
    assert links[f"link/{RSU}.backhaul"].texts[0].text == f"{RSU}.backhaul up"
    assert not _port_open(port)


def test_views_leave_no_thread_behind() -> None:
    """The SDK runs every server on one runtime of its own (its threads start with the first server and
    end at the interpreter's exit, ``foxglove``'s atexit): a view that closes leaves no thread of its own."""
    import os

    def threads() -> set[str]:
        return set(os.listdir("/proc/self/task"))

    FoxgloveView(ViewLayout({}, {}), port=0).close()
    baseline = threads()
    for _ in range(3):
        view = FoxgloveView(_layout(), port=0)
        view.truth(0.0, RSU, [_obj("veh0", 0.0, 0.0)])
        view.close()
        assert view.port_freed and not _port_open(view.port)
    assert threads() <= baseline, "a closed view left a thread running"


def test_a_client_that_joins_late_gets_the_map() -> None:
    """The map goes out when it changes hands, not only at the start: a client subscribing mid-run has it
    with the next record (long before the 10 s re-send)."""
    view = FoxgloveView(_layout(), port=0)
    view.truth(0.0, RSU, [])  # the map's first send, to nobody

    async def scenario():
        client = await Client.connect(view.url)
        try:
            await client.wait_channels(["/map", "/tf"])
            await client.subscribe(["/map", "/tf"])
            assert await asyncio.to_thread(view.wait_subscribed, ["/map", "/tf"], 5.0)
            view.truth(0.1, RSU, [])
            return await _collect(client, {"/map": 1, "/tf": 1})
        finally:
            await client.close()

    try:
        got = asyncio.run(scenario())
    finally:
        view.close()
    assert [e.id for e in got["/map"][0].entities] == [f"map/{RSU}"]
    (tf,) = got["/tf"][0].transforms
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", f"map-{RSU}")
