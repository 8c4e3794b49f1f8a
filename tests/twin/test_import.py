"""``ldt twin import``: a small real-looking junction, written here as OpenStreetMap XML (four arms, a zebra
crossing a few metres out on the south arm, one traffic signal, an arm split where its speed limit
changes), is imported; its movements, signal and crosswalk are discovered; and it is recorded
(``twin record --twin DIR``). Also: a SUMO network imports, the traffic side comes from the map, and
bad input is refused before netconvert runs. ``write_osm_junction`` is what the end-to-end test reuses.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from testbed.cli import main
from testbed.errors import ProfileError, UserError
from testbed.twin.importer import decide_traffic_side, import_map, map_traffic_side

LAT0, LON0 = 35.6812, 139.7671  # somewhere in Tokyo: a left-hand junction


def _ll(dx: float, dy: float) -> tuple[float, float]:
    return LAT0 + dy / 111320.0, LON0 + dx / (111320.0 * math.cos(math.radians(LAT0)))


def write_osm_junction(path: Path, driving_side: str | None = "left", country: str | None = None,
                       stop_line_signals: bool = False) -> Path:
    """A four-arm signalised junction as OSM XML: arms of 120 m, the signal on the junction node (or, as
    OSM often maps it, on each arm's stop line 12 m out), a zebra crossing node 8 m out on the south
    arm, sidewalks on every road, and the east road split 60 m out where its speed limit goes from 30
    to 50 km/h."""
    nodes = {1: (0, 0), 2: (0, -120), 3: (120, 0), 4: (0, 120), 5: (-120, 0), 6: (0, -8), 7: (0, -60),
             8: (60, 0), 9: (0, 60), 10: (-60, 0), 21: (0, -12), 22: (12, 0), 23: (0, 12), 24: (-12, 0)}
    signal = {"highway": "traffic_signals"}
    node_tags = {6: {"highway": "crossing", "crossing": "zebra"}}
    node_tags.update({n: signal for n in (21, 22, 23, 24)} if stop_line_signals else {1: signal})
    ways = {101: ([2, 7, 21, 6, 1], "Minami-dori", "secondary", "40"),
            102: ([1, 22, 8], "Higashi-dori", "residential", "30"),
            105: ([8, 3], "Higashi-dori", "residential", "50"), 103: ([1, 23, 9, 4], "Kita-dori", "secondary", "40"),
            104: ([5, 10, 24, 1], "Nishi-dori", "residential", "30")}
    out = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="ldt-testbed tests">']
    for n, (x, y) in nodes.items():
        lat, lon = _ll(x, y)
        tags = "".join(f'<tag k="{k}" v="{v}"/>' for k, v in node_tags.get(n, {}).items())
        out.append(f'  <node id="{n}" version="1" lat="{lat:.7f}" lon="{lon:.7f}">{tags}</node>')
    for w, (refs, name, highway, maxspeed) in ways.items():
        tags = {"highway": highway, "name": name, "maxspeed": maxspeed, "sidewalk": "both"}
        if driving_side:
            tags["driving_side"] = driving_side
        out.append(f'  <way id="{w}" version="1">' + "".join(f'<nd ref="{r}"/>' for r in refs)
                   + "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items()) + "</way>")
    if country:
        out.append(f'  <relation id="900" version="1"><tag k="ISO3166-1" v="{country}"/>'
                   f'<tag k="type" v="boundary"/></relation>')
    out.append("</osm>")
    path.write_text("\n".join(out) + "\n", encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("import")
    osm = write_osm_junction(base / "junction.osm")
    counts = base / "counts.yaml"
    counts.write_text(yaml.safe_dump({"counts": {"S2C-right": {"car": 300, "truck": 20, "bicycle": 60},
                                                 "N2C-straight": {"car": 200}},
                                      "pedestrians_per_h": 90, "source": "a test's counts"}), encoding="utf-8")
    folder = base / "my-junction"
    assert main(["twin", "import", str(osm), "--out", str(folder), "--range", "40", "--rsu-height", "6",
                 "--counts", str(counts)]) == 0
    return folder


def test_the_import_discovers_movements_signal_crosswalk_and_speed_limits(imported: Path) -> None:
    d = yaml.safe_load((imported / "discovered.yaml").read_text(encoding="utf-8"))
    assert d["map"]["junction"] == "1" and d["candidates"][0]["id"] == "1"
    assert [a["edge"] for a in d["approaches"]] == ["E2C", "N2C", "S2C", "W2C"]
    keys = {m["key"]: m["exit"] for m in d["movements"]}
    assert len(keys) == 12
    # compass geometry: from the south, right is east and left is west, whichever side one drives on
    assert keys["S2C-right"] == "C2E" and keys["S2C-left"] == "C2W" and keys["S2C-straight"] == "C2N"
    assert {m["name"] for m in d["movements"]} >= {"S2C-right-C2E", "W2C-right-C2S"}
    (signal,) = d["signals"]
    assert signal["controls_centre"] and signal["phases"] >= 2
    # the map's crossing 8 m out on the south arm is the junction's crossing of that arm
    (crosswalk,) = d["crosswalks"]
    assert sorted(crosswalk["crosses"]) == ["C2S", "S2C"] and crosswalk["signalled"]
    assert d["speed_limits_mps"]["S2C"] == pytest.approx(40 / 3.6, abs=0.01)
    assert d["speed_limits_mps"]["E2C"] == pytest.approx(30 / 3.6, abs=0.01)
    assert d["traffic_side"]["side"] == "left" and "driving_side" in d["traffic_side"]["from"]
    assert (imported / "sources" / "junction.osm").is_file()


def test_the_twin_profile_validates_with_the_rsu_and_an_arm_split_by_its_speed_limit(imported: Path) -> None:
    from testbed.twin.traffic import load_twin_profile, read_layout
    from testbed.twin.world import profile_network

    profile = load_twin_profile(imported)
    assert profile.name == "my-junction" and profile.traffic_side == "left"
    assert profile.rsu.sensor_range_m == 40.0 and profile.perception.occlusion.sensor_height_m == 6.0
    layout = read_layout(profile_network(profile))
    from testbed.twin.network import junction_centre

    # the junction centre is the origin, as in the shipped twins
    assert np.allclose(junction_centre(profile_network(profile)), (0.0, 0.0), atol=0.01)
    # the east road changes its speed limit 60 m out: two edges, and a route runs along both
    assert layout.upstream["E2C"] == ["E2C.1"] and layout.downstream["C2E"] == ["C2E.1"]
    assert layout.route_edges("S2C", "C2E") == ["S2C", "C2E", "C2E.1"]


def test_counts_give_that_many_vehicles_per_movement_and_class(imported: Path, tmp_path: Path) -> None:
    from testbed.twin.traffic import generate_demand, load_twin_profile, read_layout
    from testbed.twin.world import profile_network

    profile = load_twin_profile(imported)
    assert profile.traffic.counts is not None and profile.traffic.counts.source == "a test's counts"
    layout = read_layout(profile_network(profile))
    d = generate_demand(profile.traffic, layout, "middle", seed=3, out_dir=tmp_path, end_s=3600.0)
    hours = (3600.0 + profile.traffic.warmup_s) / 3600.0
    by_route = {}
    for vid, route in d.route_of.items():
        by_route[route] = by_route.get(route, 0) + (vid.startswith("veh."))
    # Poisson counts: within 5 sd of the mean (sd = sqrt(mean)); no other movement is driven
    for route, rate in ((("S2C", "C2E"), 320), (("N2C", "C2S"), 200)):
        mean = rate * hours
        assert abs(by_route[route] - mean) < 5 * math.sqrt(mean), (route, by_route[route], mean)
    assert set(by_route) == {("S2C", "C2E"), ("N2C", "C2S")}
    assert abs(d.cyclists - 60 * hours) < 5 * math.sqrt(60 * hours)
    assert abs(d.pedestrians - 90 * hours) < 5 * math.sqrt(90 * hours)
    again = generate_demand(profile.traffic, layout, "middle", seed=3, out_dir=tmp_path / "b", end_s=3600.0)
    assert again.path.read_bytes() == d.path.read_bytes()
    # the east approach starts where the arm does
    assert 'edges="S2C C2E C2E.1"' in d.path.read_text(encoding="utf-8")


def test_twin_record_with_twin_dir_records_a_log_that_loads_against_its_twin(imported: Path, tmp_path: Path,
                                                                               capsys) -> None:
    from testbed.twin.schema import load_log_with_metadata

    log = tmp_path / "mine.parquet"
    assert main(["twin", "record", "--twin", str(imported), "--minutes", "1", "--density", "middle",
                 "--seed", "1", "--out", str(log), "--json"]) == 0
    df, meta = load_log_with_metadata(log)
    assert meta["intersection"] == "my-junction" and meta["rsu_id"] == "rsu-my-junction"
    assert meta["twin"] == str(imported.resolve())
    assert {"car", "bicycle"} <= set(df["category"]) and df["track_id"].nunique() > 5
    capsys.readouterr()
    # no --twin: the log's metadata names its twin folder, and the log fits that twin's lanes
    assert main(["twin", "load", str(log), "--json"]) == 0
    fit = json.loads(capsys.readouterr().out)["fit"]
    assert fit["twin"] == "my-junction" and fit["mean_lane_distance_m"] < 1.0


def test_a_sumo_network_imports_with_its_own_traffic_side(tmp_path: Path) -> None:
    from testbed.twin.world import intersection_geometry

    net, _, _ = intersection_geometry(1)  # the shipped #1, built left-hand
    res = import_map(net, tmp_path / "again", rsu_xy=(9.0, 9.0))
    assert res.traffic_side == "left" and "lefthand=true" in res.traffic_side_from
    keys = {m["key"]: m["exit"] for m in res.discovered["movements"]}
    assert keys["S2C-right"] == "C2E" and len(res.discovered["crosswalks"]) == 4
    assert res.discovered["signals"] == []


def test_the_traffic_side_comes_from_the_map_or_the_override(tmp_path: Path) -> None:
    assert map_traffic_side(write_osm_junction(tmp_path / "a.osm", "right"))[0] == "right"
    gb = write_osm_junction(tmp_path / "b.osm", None, country="GB")
    assert map_traffic_side(gb) == ("left", "the map's country GB")
    assert map_traffic_side(write_osm_junction(tmp_path / "c.osm", None, country="DE"))[0] == "right"
    assert map_traffic_side(write_osm_junction(tmp_path / "d.osm", None)) == (None, "no driving_side or country tag")
    xodr = tmp_path / "m.xodr"
    xodr.write_text('<OpenDRIVE><road id="1" rule="LHT"/><road id="2" rule="LHT"/><road id="3"/></OpenDRIVE>')
    assert map_traffic_side(xodr) == ("left", "2 of 2 roads rule=LHT")
    assert decide_traffic_side("left", None, "no tag") == ("left", "--traffic-side")
    assert decide_traffic_side("right", "left", "the map's country GB") == (
        "right", "--traffic-side (the map says left: the map's country GB)")
    assert decide_traffic_side(None, "left", "x") == ("left", "x")
    side, why = decide_traffic_side(None, None, "no driving_side or country tag")
    assert side == "right" and "pass --traffic-side left" in why


def test_bad_input_is_refused_before_netconvert_runs(tmp_path: Path, monkeypatch) -> None:
    osm = write_osm_junction(tmp_path / "j.osm")
    import testbed.twin.importer as importer

    def no_netconvert(*a, **k):
        raise AssertionError("netconvert ran")

    monkeypatch.setattr(importer, "_netconvert", no_netconvert)
    (tmp_path / "m.shp").write_text("x")
    with pytest.raises(UserError, match=r"not a map this imports; allowed: \.osm"):
        import_map(tmp_path / "m.shp", tmp_path / "o")
    with pytest.raises(UserError, match=r"--range 0: allowed: > 0"):
        import_map(osm, tmp_path / "o", sensor_range_m=0)
    with pytest.raises(UserError, match=r"--traffic-side 'middle'"):
        import_map(osm, tmp_path / "o", traffic_side="middle")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(UserError, match=r"exists and is not empty \(pass --force"):
        import_map(osm, tmp_path / "full")
    with pytest.raises(UserError, match=r"is not a twin folder \(no twin.yaml\); --force replaces only"):
        import_map(osm, tmp_path / "full", force=True)
    assert (tmp_path / "full" / "x").is_file()  # --force never deleted a folder that is not a twin
    bad = tmp_path / "counts.yaml"
    bad.write_text("counts: {S2C-right: {car: 10, tram: 3}}\n")
    with pytest.raises(ProfileError, match=r"counts\.yaml.*counts\.S2C-right\.tram"):
        import_map(osm, tmp_path / "o", counts=bad)
    bad.write_text("counts: {S2C-sideways: {car: 10}}\n")
    with pytest.raises(ProfileError, match=r"expected a route key APPROACH-MOVEMENT"):
        import_map(osm, tmp_path / "o", counts=bad)
    assert main(["twin", "import", str(osm), "--out", str(tmp_path / "o"), "--rsu", "3"]) == 2


def test_an_unknown_junction_lists_the_candidates_and_counts_for_a_missing_movement_are_refused(
        imported: Path) -> None:
    from testbed.twin.importer import choose_junction, junction_candidates
    from testbed.twin.traffic import CountsSpec, load_twin_profile, read_layout, validate_against_network
    from testbed.twin.world import profile_network

    profile = load_twin_profile(imported)
    net = profile_network(profile)
    candidates = junction_candidates(net)
    assert choose_junction(candidates, None).id == "C"  # the twin's junction is named C in its network
    with pytest.raises(UserError, match=r"--junction 'nope' is not a junction .*candidates \(best first\): C"):
        choose_junction(candidates, "nope")
    with pytest.raises(UserError, match="the map has no junction with three or more road arms"):
        choose_junction([], None)
    spec = replace(profile.traffic, counts=CountsSpec({("S2C", "right"): {"car": 10.0}, ("X2C", "left"): {"car": 5.0}},
                                                      path="c.yaml"))
    with pytest.raises(ProfileError, match=r"c.yaml.*X2C-left.*not an edge into the junction; allowed: E2C, N2C"):
        validate_against_network(spec, read_layout(net), "p.yaml")
    spec = replace(profile.traffic, counts=CountsSpec({("E2C", "right"): {"car": 10.0}}, path="c.yaml"))
    validate_against_network(spec, read_layout(net), "p.yaml")


def test_signals_mapped_on_the_stop_lines_become_the_junctions_signal(tmp_path: Path) -> None:
    """OSM often maps a signal on each approach's stop line, not on the junction node: netconvert's
    --tls.guess-signals makes them one program of the junction."""
    import xml.etree.ElementTree as ET

    from testbed.twin.importer import _netconvert, junction_candidates, read_options

    osm, net = write_osm_junction(tmp_path / "s.osm", stop_line_signals=True), tmp_path / "s.net.xml"
    _netconvert(["--osm-files", str(osm), *read_options("osm", "left"), "--output-file", str(net)], "s.osm")
    (centre, *_) = junction_candidates(net)
    assert centre.type == "traffic_light" and centre.arms == 4
    root = ET.parse(net).getroot()
    (program,) = root.iter("tlLogic")  # one program, not four
    links = {c.get("from") for c in root.iter("connection") if c.get("tl") == program.get("id")}
    ends = {e.get("id"): e.get("to") for e in root.iter("edge") if not e.get("function")}
    assert {ends[e] for e in links if e in ends} == {centre.id}


def test_an_opendrive_map_imports_with_the_shipped_names(tmp_path: Path) -> None:
    """OpenDRIVE (written by netconvert from the shipped #1): each direction of a road ends at a node of its
    own, and the edges are still named by their compass sector; the traffic side is the override."""
    import subprocess

    from testbed.twin.world import intersection_geometry

    net, _, _ = intersection_geometry(1)
    xodr = tmp_path / "one.xodr"
    subprocess.run(["netconvert", "--sumo-net-file", str(net), "--opendrive-output", str(xodr),
                    "--no-warnings", "true"], check=True, capture_output=True)
    res = import_map(xodr, tmp_path / "from-xodr", traffic_side="left")
    keys = {m["key"]: m["exit"] for m in res.discovered["movements"]}
    assert len(keys) == 12 and keys["S2C-right"] == "C2E" and keys["N2C-left"] == "C2E"
    assert res.traffic_side_from == "--traffic-side" and res.discovered["map"]["format"] == "xodr"


def test_crossings_mapped_as_footway_ways_are_found_where_their_ends_lie(tmp_path: Path) -> None:
    """OSM also maps a crossing as a short footway way across the road (``footway=crossing``); netconvert
    builds no crossing for it, so the import takes the mean of its end junctions as the crossing's
    position (then put on the nearest arm like a crossing node)."""
    from testbed.twin.importer import osm_crossing_ways, way_midpoints

    osm = tmp_path / "w.osm"
    osm.write_text('<osm><node id="31" lat="0" lon="0"/><node id="6" lat="0" lon="0"/><node id="32" lat="0" lon="0"/>'
                   '<way id="300"><nd ref="31"/><nd ref="6"/><nd ref="32"/><tag k="highway" v="footway"/>'
                   '<tag k="footway" v="crossing"/></way>'
                   '<way id="301"><nd ref="40"/><nd ref="41"/><tag k="highway" v="footway"/></way>'
                   '<way id="302"><nd ref="50"/><nd ref="51"/><tag k="highway" v="path"/>'
                   '<tag k="crossing" v="traffic_signals"/></way></osm>')
    assert osm_crossing_ways(osm) == [["31", "6", "32"], ["50", "51"]]
    net = tmp_path / "w.net.xml"
    net.write_text('<net><junction id="31" type="dead_end" x="-10" y="-8"/><junction id="32" type="dead_end" '
                   'x="10" y="-8"/><junction id=":1_0" type="internal" x="0" y="0"/></net>')
    assert way_midpoints(net, osm_crossing_ways(osm)) == [(0.0, -8.0)]


def test_of_two_junctions_the_one_asked_for_is_the_twins_everywhere(tmp_path: Path) -> None:
    """Two equal junctions 100 m apart: the twin is centred on the one asked for, which is named C, so the
    demand, the world's centre and the discovery all use it, not the other (they once took the junction
    with the most incoming lanes, a tie here)."""
    from testbed.twin.network import junction_centre
    from testbed.twin.traffic import read_layout

    nodes = {1: (0, 0), 2: (100, 0), 3: (-100, 0), 4: (200, 0), 5: (0, -100), 6: (0, 100), 7: (100, -100),
             8: (100, 100)}
    out = ['<osm version="0.6">']
    for n, (x, y) in nodes.items():
        lat, lon = _ll(x, y)
        out.append(f'<node id="{n}" lat="{lat:.7f}" lon="{lon:.7f}"/>')
    for w, refs in {1: [3, 1, 2, 4], 2: [5, 1, 6], 3: [7, 2, 8]}.items():
        out.append(f'<way id="{w}">' + "".join(f'<nd ref="{r}"/>' for r in refs)
                   + '<tag k="highway" v="residential"/><tag k="addr:country" v="JP"/></way>')
    osm = tmp_path / "two.osm"
    osm.write_text("\n".join(out + ["</osm>"]), encoding="utf-8")
    res = import_map(osm, tmp_path / "east", junction="2")
    assert sorted(c.id for c in res.candidates) == ["1", "2"] and res.discovered["map"]["junction"] == "2"
    assert res.traffic_side == "left"  # the country tag
    assert np.allclose(junction_centre(res.net_path), (0.0, 0.0), atol=0.01)
    assert read_layout(res.net_path).incoming == ["E2C", "N2C", "S2C", "W2C"]
    keys = {m["key"]: m["exit"] for m in res.discovered["movements"]}
    assert res.discovered["junction"]["id"] == "C" and keys["W2C-straight"] == "C2E"
