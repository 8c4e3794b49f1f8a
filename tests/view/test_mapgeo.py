"""The view's map: lanes and junctions read from a SUMO network."""

from __future__ import annotations

import pytest

from testbed.errors import UserError
from testbed.view.mapgeo import parse_network, read_network

NET = """<net>
  <edge id=":C_0" function="internal"><lane id=":C_0_0" index="0" width="3.5" shape="0,0 1,1 2,1"/></edge>
  <edge id=":C_w0" function="walkingarea"><lane id=":C_w0_0" index="0" width="2" shape="0,0 1,0"/></edge>
  <edge id=":C_c0" function="crossing"><lane id=":C_c0_0" index="0" width="4" shape="0,0 0,1"/></edge>
  <edge id="in" from="W" to="C">
    <lane id="in_0" index="0" allow="pedestrian" width="2.00" shape="-50,-4 -8,-4"/>
    <lane id="in_1" index="1" width="3.20" shape="-50.00,-1.60 -8.00,-1.60"/>
    <lane id="in_2" index="2" width="3.20" shape="-50,0"/>
  </edge>
  <junction id="C" type="priority" shape="-8,-8 8,-8 8,8 -8,8"/>
  <junction id="W" type="dead_end" shape=""/>
  <junction id=":C_0_0" type="internal" shape="0,0 1,0 1,1"/>
</net>"""


def test_lanes_and_junctions_with_their_kinds() -> None:
    geo = parse_network(NET)
    assert [(lane.id, lane.kind, lane.width_m) for lane in geo.lanes] == [
        (":C_0_0", "internal", 3.5), ("in_0", "walk", 2.0), ("in_1", "road", 3.2)]  # one-point lane left out
    assert geo.lanes[2].points == ((-50.0, -1.6), (-8.0, -1.6))
    assert geo.junctions == (((-8.0, -8.0), (8.0, -8.0), (8.0, 8.0), (-8.0, 8.0)),)


def test_a_broken_network_is_named(tmp_path) -> None:
    with pytest.raises(UserError, match="x.net.xml: not a SUMO network"):
        parse_network("<net><edge>", "x.net.xml")
    with pytest.raises(UserError, match="lane 'a'"):
        parse_network('<net><edge id="e"><lane id="a" shape="0,0 x,1"/></edge></net>')
    with pytest.raises(UserError, match="cannot read the SUMO network"):
        read_network(tmp_path / "missing.net.xml")


def test_a_shipped_twin_network_has_roads_and_a_junction() -> None:
    pytest.importorskip("sumolib")
    from testbed.twin.world import intersection_geometry

    try:
        net_path, _, _ = intersection_geometry(1)
    except UserError as exc:  # no netconvert on this host
        pytest.skip(str(exc))
    geo = read_network(net_path)
    assert sum(lane.kind == "road" for lane in geo.lanes) >= 4 and geo.junctions
