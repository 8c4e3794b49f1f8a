"""``ldt twin import``: a twin folder of one's own intersection from OpenStreetMap, OpenDRIVE or a SUMO network.

The map goes through SUMO's netconvert twice, then the twin folder (``testbed.twin.folder``) is written:

1. **Read** (``--osm-files`` / ``--opendrive-files`` / ``--sumo-net-file``) into a whole network, with
   netconvert's own clean-up for real maps: ``--junctions.join`` (an OSM junction is often several
   nodes a few metres apart), ``--geometry.remove`` (shape-only nodes), ``--tls.guess-signals`` and
   ``--tls.join`` (OSM maps signals on the stop lines around a junction, not on it), ``--tls.discard-simple``,
   and from OSM its sidewalks and crossings (``--osm.sidewalks``, ``--osm.crossings``; ``--sidewalks.guess``
   where the map says nothing). ``--lefthand`` on a left-hand map.
2. **Centre** on the junction: the one asked for (``--junction``), else the proposal, the junction with
   the most incoming road lanes, the nearest to the map's centre among equals (``junction_candidates``
   lists them). netconvert writes the plain XML (nodes, edges, connections with the crossings, signal
   programs, types) with offset normalisation off and the junction's position subtracted, so that the
   junction centre is the origin, as in the shipped twins; ``--keep-edges.in-boundary`` keeps a square of
   ``crop_m`` around it.
3. **Name** the roads like the shipped twins: the arm whose far end lies south of the junction is ``S``,
   its edge into the junction ``S2C``, out of it ``C2S``, and the edges further out along the arm
   ``S2C.1``, ``C2S.1``, ... (8-point compass names where two arms share a quarter). The movements are
   then ``S2C-right`` (route key) and ``S2C-right-C2E`` (full name), as ``testbed.rl.lanes`` names them.
4. **Build** the network the way every twin does (``testbed.twin.network.build_network``) and read
   off it what the twin needs (``discover``): approaches and their movements, signals, crosswalks,
   speed limits. They go to ``discovered.yaml``; the twin profile ``twin.yaml`` gets the approaches
   with equal shares and turn ratios (``DEFAULT_TURNS``, renormalised over the movements an approach has),
   the RSU (``--rsu``, ``--rsu-height``, ``--range``), and the traffic side.

Traffic side: ``--traffic-side`` wins; else the map's (OSM: a ``driving_side`` tag, else a country tag
among the left-hand-traffic countries; OpenDRIVE: the roads' ``rule="LHT"``/``"RHT"``; a SUMO network: its
``lefthand`` attribute); else right, the OpenDRIVE default and most of the world, with a note.

The driver population, cyclists, pedestrians and density levels come from the shipped intersection #1
as a starting point: they are the paper's field, not the imported one's, until counts
(``traffic.demand``, ``testbed.twin.traffic.parse_counts``) or a calibration replace them.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from testbed.errors import UserError
from testbed.twin.folder import DISCOVERED, HERE, SOURCES, TWIN_PROFILE, shipped_twin_folders
from testbed.twin.network import CENTRE_NODE, CONFIG_NAME, TRAFFIC_SIDES, build_network

FORMATS = ("osm", "xodr", "net")
#: turn ratios of an imported approach before any counts: straight, left, right (renormalised over the
#: movements the approach has); the shipped #1's main road
DEFAULT_TURNS = {"straight": 0.6, "left": 0.2, "right": 0.2}
#: ISO 3166-1 alpha-2 codes of countries that drive on the left (the larger ones; a map of another
#: left-hand country without a driving_side tag needs --traffic-side left)
LEFT_HAND_COUNTRIES = frozenset(
    "JP GB IE AU NZ IN PK BD LK NP TH MY SG ID HK MO ZA KE TZ UG ZM ZW MW MZ BW NA SZ LS MU CY MT JM TT BS BB "
    "GY SR FJ PG BN BT TL".split())
PLAIN = "net"  # the plain XML files' prefix: net.nod.xml, net.edg.xml, ...
PLAIN_FILES = {"node-files": "nod", "edge-files": "edg", "connection-files": "con", "tllogic-files": "tll",
               "type-files": "typ"}
COMPASS4 = ("E", "N", "W", "S")
#: a map crossing this close to the junction (its midpoint, m) is the crossing of the arm it lies on
CROSSING_SNAP_M = 25.0
#: the counts file's name in a twin folder (``--counts``; ``traffic.demand`` names it)
COUNTS_FILE = "demand.yaml"
COMPASS8 = ("E", "NE", "N", "NW", "W", "SW", "S", "SE")


class MapImportError(UserError):
    """A map could not be imported: unknown format, netconvert failed, no junction, a bad option."""


# ------------------------------------------------------------------------------------------ the map


def map_format(path: str | Path) -> str:
    """``osm``, ``xodr`` or ``net`` from the file's name (``.osm``, ``.osm.xml``, ``.xodr``, ``.net.xml``)."""
    name = Path(path).name.lower()
    if name.endswith((".osm", ".osm.xml")):
        return "osm"
    if name.endswith(".xodr"):
        return "xodr"
    if name.endswith(".net.xml"):
        return "net"
    raise MapImportError(f"{str(path)!r}: not a map this imports; allowed: .osm / .osm.xml (OpenStreetMap), "
                       f".xodr (OpenDRIVE), .net.xml (SUMO)")


def map_traffic_side(path: str | Path, fmt: str | None = None) -> tuple[str | None, str]:
    """(side or None, where it came from) as the map states it; None: the map does not say."""
    fmt = fmt or map_format(path)
    try:
        if fmt == "net":
            for _, elem in ET.iterparse(str(path), events=("start",)):
                if elem.tag == "net":
                    left = elem.get("lefthand", "false").lower() == "true"
                    return ("left" if left else "right"), f"the network's lefthand={str(left).lower()}"
            return None, "no <net> element"
        if fmt == "xodr":
            rules = [e.get("rule") for _, e in ET.iterparse(str(path)) if e.tag == "road" and e.get("rule")]
            if not rules:
                return None, "no road has a rule attribute (OpenDRIVE's default is RHT)"
            lht = sum(r.upper() == "LHT" for r in rules)
            return ("left" if lht * 2 > len(rules) else "right"), f"{lht} of {len(rules)} roads rule=LHT"
        sides: dict[str, int] = {}
        country = None
        for _, elem in ET.iterparse(str(path)):
            if elem.tag == "tag":
                k, v = elem.get("k", ""), (elem.get("v") or "").strip()
                if k == "driving_side" and v in TRAFFIC_SIDES:
                    sides[v] = sides.get(v, 0) + 1
                elif k in ("addr:country", "ISO3166-1", "ISO3166-1:alpha2", "is_in:country_code", "country_code"):
                    country = country or v.upper()
            elif elem.tag in ("node", "way", "relation"):
                elem.clear()
        if sides:
            side = max(sides, key=sides.get)
            return side, f"the map's driving_side={side} tag ({sides[side]} of {sum(sides.values())})"
        if country:
            side = "left" if country in LEFT_HAND_COUNTRIES else "right"
            return side, f"the map's country {country}"
        return None, "no driving_side or country tag"
    except ET.ParseError as exc:
        raise MapImportError(f"{str(path)!r}: not readable XML ({exc})") from None


def decide_traffic_side(override: str | None, map_side: str | None, map_from: str) -> tuple[str, str]:
    """(side, why): the override, else the map's, else right (OpenDRIVE's default and most of the world's)."""
    if override is not None:
        differs = map_side is not None and map_side != override
        return override, "--traffic-side" + (f" (the map says {map_side}: {map_from})" if differs else "")
    if map_side is not None:
        return map_side, map_from
    return "right", f"default right ({map_from}; pass --traffic-side left for a left-hand map)"


def has_osm_crossings(path: str | Path) -> bool:
    """Whether an OSM file tags any crossing (``highway=crossing``, ``footway=crossing``, ``crossing=*``)."""
    for _, elem in ET.iterparse(str(path)):
        if elem.tag == "tag" and ((elem.get("k") in ("highway", "footway") and elem.get("v") == "crossing")
                                  or elem.get("k") == "crossing"):
            return True
        if elem.tag in ("node", "way", "relation"):
            elem.clear()
    return False


def read_options(fmt: str, traffic_side: str) -> list[str]:
    """netconvert options of the first pass (the whole map into one network)."""
    common = ["--junctions.join", "true", "--geometry.remove", "true", "--tls.guess-signals", "true",
              "--tls.join", "true", "--tls.discard-simple", "true", "--no-turnarounds", "true",
              "--walkingareas", "true", "--lefthand", "true" if traffic_side == "left" else "false",
              "--remove-edges.isolated", "true"]
    if fmt == "osm":
        # crossings: the map's own are read in a pass of their own (``map_crossings``) and put on the
        # junction's arms; imported as netconvert does, a crossing node a few metres out on an arm
        # splits the approach into a stub of a few decimetres
        return common + ["--osm.sidewalks", "true",
                         "--keep-edges.by-vclass", "passenger,bicycle,pedestrian"]
    if fmt == "xodr":
        return common + ["--sidewalks.guess", "true", "--crossings.guess", "true"]
    return ["--no-turnarounds", "true", "--walkingareas", "true",
            "--lefthand", "true" if traffic_side == "left" else "false"]


def _netconvert(args: Sequence[str], what: str) -> None:
    try:
        result = subprocess.run(["netconvert", "--no-warnings", "true", *args], capture_output=True, text=True,
                                check=False)
    except FileNotFoundError:
        raise MapImportError("netconvert is not on PATH (install eclipse-sumo)") from None
    if result.returncode != 0:
        detail = (result.stderr or result.stdout).strip().splitlines()[-4:]
        raise MapImportError(f"netconvert failed on {what}: " + " | ".join(detail))


# ------------------------------------------------------------------------------------ the junction


@dataclass(frozen=True)
class Candidate:
    """A junction the twin could centre on."""

    id: str
    x: float
    y: float
    type: str
    incoming_lanes: int
    arms: int
    distance_to_centre_m: float

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "x_m": round(self.x, 2), "y_m": round(self.y, 2), "type": self.type,
                "incoming_lanes": self.incoming_lanes, "arms": self.arms,
                "distance_to_map_centre_m": round(self.distance_to_centre_m, 1)}


def _is_road_lane(lane: ET.Element) -> bool:
    allow = (lane.get("allow") or "").split()
    return not allow or any(c in allow for c in ("passenger", "private", "bus", "truck", "motorcycle"))


def junction_candidates(net_path: str | Path) -> list[Candidate]:
    """Junctions with at least three arms, best first: most incoming road lanes, then nearest the map's
    centre (the convBoundary's), then id."""
    root = ET.parse(net_path).getroot()
    loc = root.find("location")
    bx0, by0, bx1, by1 = (float(v) for v in (loc.get("convBoundary") if loc is not None else "0,0,0,0").split(","))
    mx, my = (bx0 + bx1) / 2, (by0 + by1) / 2
    road_lanes: dict[str, int] = {}
    ends: dict[str, tuple[str, str]] = {}
    for edge in root.iter("edge"):
        if edge.get("function"):  # internal, crossing, walkingarea
            continue
        lanes = [ln for ln in edge.iter("lane") if _is_road_lane(ln)]
        if lanes:
            road_lanes[edge.get("id")] = len(lanes)
            ends[edge.get("id")] = (edge.get("from"), edge.get("to"))
    out = []
    for j in root.iter("junction"):
        if j.get("type") in ("internal", "dead_end"):
            continue
        jid = j.get("id")
        inc = [e for e, (_, t) in ends.items() if t == jid]
        arms = {f for e, (f, t) in ends.items() if t == jid} | {t for e, (f, t) in ends.items() if f == jid}
        if len(arms) < 3 or not inc:
            continue
        x, y = float(j.get("x")), float(j.get("y"))
        out.append(Candidate(jid, x, y, j.get("type"), sum(road_lanes[e] for e in inc), len(arms),
                             math.hypot(x - mx, y - my)))
    return sorted(out, key=lambda c: (-c.incoming_lanes, c.distance_to_centre_m, c.id))


def choose_junction(candidates: list[Candidate], junction: str | None) -> Candidate:
    if not candidates:
        raise MapImportError("the map has no junction with three or more road arms to centre the twin on")
    if junction is None:
        return candidates[0]
    for c in candidates:
        if c.id == junction:
            return c
    listed = ", ".join(c.id for c in candidates[:10])
    raise MapImportError(f"--junction {junction!r} is not a junction with three or more road arms; candidates "
                       f"(best first): {listed}")


def map_crossings(net_path: str | Path) -> list[tuple[float, float]]:
    """Midpoints of the crossings of a network read with ``--osm.crossings`` (map coordinates)."""
    out = []
    for edge in ET.parse(net_path).getroot().iter("edge"):
        lane = edge.find("lane")
        if edge.get("function") == "crossing" and lane is not None and lane.get("shape"):
            pts = [tuple(map(float, p.split(","))) for p in lane.get("shape").split()]
            out.append((sum(p[0] for p in pts) / len(pts), sum(p[1] for p in pts) / len(pts)))
    return out


def osm_crossing_ways(path: str | Path) -> list[list[str]]:
    """Node ids of the OSM ways mapped as crossings (``footway=crossing``, or a footway/path with a
    ``crossing`` tag): netconvert builds no crossing for them, only a footway across the road."""
    out = []
    for _, elem in ET.iterparse(str(path)):
        if elem.tag == "way":
            tags = {t.get("k"): t.get("v") for t in elem.iter("tag")}
            if tags.get("footway") == "crossing" or (tags.get("highway") in ("footway", "path", "cycleway")
                                                     and "crossing" in tags):
                out.append([nd.get("ref") for nd in elem.iter("nd")])
            elem.clear()
    return out


def way_midpoints(net_path: str | Path, ways: list[list[str]]) -> list[tuple[float, float]]:
    """The mean position of each way's nodes that the network keeps as junctions (a crossing way's ends)."""
    pos = {j.get("id"): (float(j.get("x")), float(j.get("y"))) for j in ET.parse(net_path).getroot().iter("junction")
           if j.get("type") != "internal"}
    out = []
    for refs in ways:
        pts = [pos[r] for r in refs if r in pos]
        if pts:
            out.append((sum(p[0] for p in pts) / len(pts), sum(p[1] for p in pts) / len(pts)))
    return out


def add_crossings(folder: Path, centre: str, arms: dict[str, tuple[str, str, float]],
                  crossings: list[tuple[float, float]], snap_m: float) -> tuple[list[str], list[float]]:
    """Put each map crossing within ``snap_m`` of the centre on the arm it lies along (the nearest bearing)
    as a zebra crossing of the centre junction (plain ``<crossing>``: pedestrians have priority where no
    signal rules). ``arms``: compass name -> (edge in, edge out, bearing in degrees), centred coordinates.
    Returns (arms given a crossing, distances of the crossings left out: further than ``snap_m``)."""
    chosen, far = [], []
    for x, y in crossings:
        d = math.hypot(x, y)
        if d > snap_m:
            far.append(round(d, 1))
            continue
        b = math.degrees(math.atan2(y, x))
        name = min(arms, key=lambda a: abs((arms[a][2] - b + 180.0) % 360.0 - 180.0))
        if name not in chosen:
            chosen.append(name)
    if not chosen:
        return chosen, far
    path = folder / f"{PLAIN}.con.xml"
    tree = ET.parse(path) if path.is_file() else ET.ElementTree(ET.Element("connections"))
    root = tree.getroot()
    have = {frozenset((c.get("edges") or "").split()) for c in root.iter("crossing")}
    for name in chosen:
        e_in, e_out, _ = arms[name]
        edges = frozenset(e for e in (e_in, e_out) if e)
        if edges and edges not in have:
            ET.SubElement(root, "crossing", node=centre, edges=" ".join(sorted(edges)), priority="true")
    tree.write(path, encoding="UTF-8", xml_declaration=True)
    return chosen, far


# ------------------------------------------------------------------------------- naming the roads


def _sector(dx: float, dy: float, names: tuple[str, ...]) -> str:
    step = 360.0 / len(names)
    return names[int(((math.degrees(math.atan2(dy, dx)) + step / 2) % 360.0) // step)]


def _edge_is_road(edge: ET.Element) -> bool:
    """A plain edge that carries motor vehicles: by its lanes' ``allow`` where they say, else the edge's."""
    lanes = edge.findall("lane")
    if any(ln.get("allow") for ln in lanes):
        return any(_is_road_lane(ln) for ln in lanes)
    return _is_road_lane(edge)


def road_names(nodes: ET.Element, edges: ET.Element,
               centre: str) -> tuple[dict[str, str], dict[str, tuple[str, str, float]]]:
    """(old edge id -> new, compass name -> (edge in, edge out, bearing deg)) for the centre's arms."""
    pos = {n.get("id"): (float(n.get("x")), float(n.get("y"))) for n in nodes.iter("node")}
    road = {e.get("id"): (e.get("from"), e.get("to")) for e in edges.iter("edge") if _edge_is_road(e)}
    cx, cy = pos[centre]
    # each edge at the junction is named by the compass sector of its far end (an arm's two directions
    # may end at different nodes, as OpenDRIVE's roads do), unique among the edges in and among those out
    inc = sorted(e for e, (f, t) in road.items() if t == centre and f != centre)
    out = sorted(e for e, (f, t) in road.items() if f == centre and t != centre)
    vec = {e: (pos[road[e][0]][0] - cx, pos[road[e][0]][1] - cy) for e in inc}
    vec.update({e: (pos[road[e][1]][0] - cx, pos[road[e][1]][1] - cy) for e in out})

    def sector_names(group: list[str]) -> dict[str, str]:
        for compass in (COMPASS4, COMPASS8):
            names = [_sector(*vec[e], compass) for e in group]
            if len(set(names)) == len(names):
                return dict(zip(group, names))
        seen: dict[str, int] = {}
        out_names = {}
        for e, n in zip(group, names):
            seen[n] = seen.get(n, 0) + 1
            out_names[e] = n if names.count(n) == 1 else f"{n}{seen[n]}"
        return out_names

    inc_name, out_name = sector_names(inc), sector_names(out)
    rename: dict[str, str] = {e: f"{n}2C" for e, n in inc_name.items()}
    rename.update({e: f"C2{n}" for e, n in out_name.items()})

    def chain(edge_id: str, base: str, upstream: bool) -> None:
        """Name the edges further out along an arm (``S2C.1``, ...) while the way goes on unbranched."""
        visited, current, k = {centre}, edge_id, 0
        while True:
            f, t = road[current]
            node, back = (f, t) if upstream else (t, f)
            if node in visited:
                return
            visited.add(node)
            nxt = [e for e, (ef, et) in road.items() if e not in rename
                   and ((et == node and ef != back) if upstream else (ef == node and et != back))]
            if len(nxt) != 1:
                return
            k += 1
            rename[nxt[0]] = f"{base}.{k}"
            current = nxt[0]

    for eid, new in list(rename.items()):
        chain(eid, new, upstream=new.endswith("2C"))
    arms: dict[str, tuple[str, str, float]] = {}
    for n in sorted(set(inc_name.values()) | set(out_name.values())):
        e_in = next((e for e, m in inc_name.items() if m == n), None)
        e_out = next((e for e, m in out_name.items() if m == n), None)
        dx, dy = vec[e_in if e_in is not None else e_out]
        arms[n] = (rename[e_in] if e_in else "", rename[e_out] if e_out else "", math.degrees(math.atan2(dy, dx)))
    return rename, arms


def _rename_attr(elem: ET.Element, key: str, rename: dict[str, str], sep: str | None = None) -> None:
    value = elem.get(key)
    if value is None:
        return
    if sep is None:
        elem.set(key, rename.get(value, value))
    else:
        elem.set(key, sep.join(rename.get(v, v) for v in value.split(sep)))


def apply_names(folder: Path, rename: dict[str, str], centre_node: str | None = None) -> None:
    """Rewrite the plain XML's edge ids (edges, connections, crossings, prohibitions, signal links), and
    name the centre junction ``C`` (a map's own node ``C``, if any, becomes ``C.map``) so that every
    reader of the network finds the twin's junction among several."""
    nodes = {}
    if centre_node is not None and centre_node != CENTRE_NODE:
        nodes = {centre_node: CENTRE_NODE, CENTRE_NODE: f"{CENTRE_NODE}.map"}
    for kind in ("edg", "con", "tll", "nod"):
        path = folder / f"{PLAIN}.{kind}.xml"
        if not path.is_file():
            continue
        tree = ET.parse(path)
        for elem in tree.getroot().iter():
            if kind == "edg" and elem.tag == "edge":
                _rename_attr(elem, "id", rename)
                _rename_attr(elem, "from", nodes)
                _rename_attr(elem, "to", nodes)
            elif kind == "edg" and elem.tag == "roundabout":
                _rename_attr(elem, "edges", rename, " ")
            elif elem.tag == "connection":
                _rename_attr(elem, "from", rename)
                _rename_attr(elem, "to", rename)
            elif elem.tag in ("crossing", "walkingArea"):
                _rename_attr(elem, "edges", rename, " ")
                _rename_attr(elem, "node", nodes)
            elif elem.tag == "prohibition":
                for key in ("prohibitor", "prohibited"):
                    value = elem.get(key)
                    if value and "->" in value:
                        a, b = value.split("->", 1)
                        elem.set(key, f"{rename.get(a, a)}->{rename.get(b, b)}")
            elif kind == "nod" and elem.tag == "node":
                _rename_attr(elem, "id", nodes)
                _rename_attr(elem, "controlledInner", rename, " ")
        tree.write(path, encoding="UTF-8", xml_declaration=True)


def write_config(folder: Path) -> None:
    inputs = "\n".join(f'        <{opt} value="{PLAIN}.{kind}.xml"/>' for opt, kind in PLAIN_FILES.items()
                       if (folder / f"{PLAIN}.{kind}.xml").is_file())
    (folder / CONFIG_NAME).write_text(f"""<?xml version="1.0" encoding="UTF-8"?>
<!-- netconvert options of an imported twin (ldt twin import); input paths are relative to this file.
     The junction centre is the origin; offset normalisation is off. The traffic side is the twin's
     (testbed.twin.network adds netconvert's lefthand option). -->
<configuration>
    <input>
{inputs}
    </input>
    <processing>
        <offset.disable-normalization value="true"/>
    </processing>
    <junctions>
        <no-turnarounds value="true"/>
    </junctions>
    <pedestrian>
        <walkingareas value="true"/>
    </pedestrian>
    <report>
        <xml-validation value="never"/>
    </report>
</configuration>
""", encoding="utf-8")


# ------------------------------------------------------------------------------------- discovery


def discover(net_path: str | Path) -> dict[str, Any]:
    """What a twin needs to know about its built network: the centre junction, approaches and their
    movements (route keys ``S2C-right``, full names ``S2C-right-C2E``), signals, crosswalks, speed limits."""
    from testbed.twin.traffic import read_layout

    layout = read_layout(net_path)
    root = ET.parse(net_path).getroot()
    junctions = {j.get("id"): j for j in root.iter("junction")}
    edges = {e.get("id"): e for e in root.iter("edge")}
    inc_lanes = {j: len((e.get("incLanes") or "").split()) for j, e in junctions.items()
                 if e.get("type") not in ("internal", "dead_end")}
    centre_id = CENTRE_NODE if CENTRE_NODE in inc_lanes else max(inc_lanes, key=inc_lanes.get)
    centre = junctions[centre_id]
    cx, cy = float(centre.get("x")), float(centre.get("y"))

    def road_lanes(eid: str) -> list[ET.Element]:
        return [ln for ln in edges[eid].iter("lane") if _is_road_lane(ln)]

    def speed(eid: str) -> float:
        return max((float(ln.get("speed", "13.89")) for ln in road_lanes(eid)), default=0.0)

    approaches, movements = [], []
    for eid in layout.incoming:
        if not road_lanes(eid):
            continue  # a footway into the junction: not an approach
        moves = {m.movement: m.outgoing for m in layout.movements if m.incoming == eid}
        approaches.append({"edge": eid, "lanes": len(road_lanes(eid)), "speed_limit_mps": round(speed(eid), 2),
                           "speed_limit_kmh": round(speed(eid) * 3.6, 1),
                           "movements": {k: moves[k] for k in ("left", "straight", "right") if k in moves}})
        for k in ("left", "straight", "right"):
            if k in moves:
                movements.append({"key": f"{eid}-{k}", "name": f"{eid}-{k}-{moves[k]}", "approach": eid,
                                  "movement": k, "exit": moves[k]})
    signalled = {j.get("id") for j in junctions.values() if j.get("type", "").startswith("traffic_light")}
    signals = []
    for tl in root.iter("tlLogic"):
        phases = tl.findall("phase")
        tl_junctions = sorted({edges[c.get("from")].get("to") for c in root.iter("connection")
                               if c.get("tl") == tl.get("id") and c.get("from") in edges
                               and not edges[c.get("from")].get("function")})
        signals.append({"id": tl.get("id"), "type": tl.get("type"), "program": tl.get("programID"),
                        "phases": len(phases), "cycle_s": round(sum(float(p.get("duration", "0")) for p in phases), 1),
                        "junctions": tl_junctions, "controls_centre": centre_id in tl_junctions})
    crosswalks = []
    for e in edges.values():
        if e.get("function") != "crossing":
            continue
        node = _crossing_node(e.get("id"))
        lane = e.find("lane")
        shape = [tuple(map(float, p.split(","))) for p in (lane.get("shape") or "").split()] if lane is not None else []
        mid = (sum(p[0] for p in shape) / len(shape), sum(p[1] for p in shape) / len(shape)) if shape else (cx, cy)
        crosswalks.append({"id": e.get("id"), "junction": node, "crosses": (e.get("crossingEdges") or "").split(),
                           "width_m": round(float(lane.get("width", "4")), 2) if lane is not None else None,
                           "distance_m": round(math.hypot(mid[0] - cx, mid[1] - cy), 1),
                           "signalled": node in signalled})
    crosswalks.sort(key=lambda c: (c["distance_m"], c["id"]))
    speed_limits = {eid: round(speed(eid), 2) for eid in layout.incoming + layout.outgoing if road_lanes(eid)}
    return {"junction": {"id": centre_id, "type": centre.get("type"), "x_m": round(cx, 2), "y_m": round(cy, 2),
                         "incoming_lanes": inc_lanes[centre_id]},
            "approaches": approaches, "movements": movements, "exits": list(layout.outgoing),
            "signals": signals, "crosswalks": crosswalks, "speed_limits_mps": speed_limits}


def _crossing_node(crossing_id: str) -> str:
    # crossing edges are named :<junction>_c<k>
    return crossing_id[1:].rsplit("_c", 1)[0] if crossing_id.startswith(":") else crossing_id


# ------------------------------------------------------------------------------------ the folder


@dataclass
class ImportResult:
    folder: Path
    junction: Candidate
    candidates: list[Candidate]
    traffic_side: str
    traffic_side_from: str
    discovered: dict[str, Any]
    net_path: Path
    notes: list[str] = field(default_factory=list)


def _template_profile() -> dict[str, Any]:
    from testbed.config import read_yaml, resolve_profile

    return read_yaml(resolve_profile("intersection-1", "twin", "twin profile"))


def _turns(available: dict[str, str]) -> dict[str, float]:
    total = sum(DEFAULT_TURNS[k] for k in available)
    return {k: round(DEFAULT_TURNS[k] / total, 4) for k in ("straight", "left", "right") if k in available}


#: whose calibrated driver, cyclist and pedestrian behaviour an imported twin borrows (``traffic.calibration``)
DEFAULT_CALIBRATION = "intersection-1"


def profile_data(name: str, discovered: dict[str, Any], traffic_side: str, rsu_xy: tuple[float, float],
                 sensor_range_m: float, rsu_height_m: float, area_radius_m: float,
                 description: str, calibration: str = DEFAULT_CALIBRATION) -> dict[str, Any]:
    """The imported twin's profile (validated on load like every twin profile). Its road users'
    behaviour is named, not copied: ``traffic.calibration`` (a shipped twin, by default #1) lends its
    drivers, cyclists and pedestrians, so the profile says whose they are and one key changes them."""
    template = _template_profile()
    traffic: dict[str, Any] = {"calibration": calibration}
    traffic |= {k: template["traffic"][k] for k in ("lateral_resolution_m", "warmup_s", "horizon_s", "vehicle_mix",
                                                    "densities", "mixed")}
    approaches = [a for a in discovered["approaches"] if a["movements"]]
    share = round(1.0 / len(approaches), 4) if approaches else 1.0
    traffic["approaches"] = {a["edge"]: {"share": share, **_turns(a["movements"])} for a in approaches}
    perception = dict(template.get("perception") or {})
    occlusion = dict(perception.get("occlusion") or {})
    occlusion["sensor_height_m"] = float(rsu_height_m)
    perception["occlusion"] = occlusion
    return {"name": name, "description": description, "network": HERE, "traffic_side": traffic_side,
            "rsu": {"x_m": float(rsu_xy[0]), "y_m": float(rsu_xy[1]), "sensor_range_m": float(sensor_range_m),
                    "area_radius_m": float(area_radius_m)},
            "traffic": traffic, "perception": perception}


def default_rsu_xy(net_path: Path, junction_id: str) -> tuple[float, float]:
    """The junction's north-east corner, 2 m out (the shipped twins' RSUs stand on a corner): the largest
    x + y of the junction's shape."""
    root = ET.parse(net_path).getroot()
    for j in root.iter("junction"):
        if j.get("id") == junction_id and j.get("shape"):
            pts = [tuple(map(float, p.split(","))) for p in j.get("shape").split()]
            x, y = max(pts, key=lambda p: p[0] + p[1])
            d = math.hypot(x, y) or 1.0
            return round(x + 2.0 * x / d, 1), round(y + 2.0 * y / d, 1)
    return 9.0, 9.0


def import_map(map_path: str | Path, out: str | Path, *, junction: str | None = None,
               rsu_xy: tuple[float, float] | None = None, rsu_height_m: float = 5.0, sensor_range_m: float = 50.0,
               traffic_side: str | None = None, name: str | None = None, crop_m: float | None = None,
               area_radius_m: float | None = None, counts: str | Path | None = None,
               force: bool = False, calibration: str = DEFAULT_CALIBRATION) -> ImportResult:
    """Import ``map_path`` into the twin folder ``out`` (see the module docstring)."""
    src = Path(map_path).expanduser()
    if not src.is_file():
        raise MapImportError(f"map {str(src)!r} does not exist")
    fmt = map_format(src)
    if traffic_side is not None and traffic_side not in TRAFFIC_SIDES:
        raise MapImportError(f"--traffic-side {traffic_side!r}: allowed: {', '.join(TRAFFIC_SIDES)}")
    if not 0 < sensor_range_m <= 1000:
        raise MapImportError(f"--range {sensor_range_m!r}: allowed: > 0 and <= 1000 m")
    if not 0 < rsu_height_m <= 100:
        raise MapImportError(f"--rsu-height {rsu_height_m!r}: allowed: > 0 and <= 100 m")
    if calibration != "none":
        from testbed.twin.traffic import read_twin_profile_data

        try:
            read_twin_profile_data(calibration)  # an unknown one is refused before netconvert runs
        except UserError as exc:
            raise MapImportError(f"--calibration {calibration!r}: {exc}; allowed: a twin profile (name or path) "
                                 "whose drivers the twin borrows, or none") from None
    counts_src = Path(counts).expanduser() if counts is not None else None
    if counts_src is not None:
        from testbed.twin.traffic import load_counts

        load_counts(counts_src)  # a bad file is refused before netconvert runs
    folder = Path(out).expanduser()
    if folder.exists() and not folder.is_dir():
        raise MapImportError(f"--out {str(folder)!r} is a file, not a folder")
    if folder.exists() and any(folder.iterdir()):
        if not force:
            raise MapImportError(f"--out {str(folder)!r} exists and is not empty (pass --force to replace it)")
        if not (folder / TWIN_PROFILE).is_file():
            # --force deletes the folder: only a twin folder (an earlier import) is ever replaced
            raise MapImportError(f"--out {str(folder)!r} is not a twin folder (no {TWIN_PROFILE}); --force "
                                 f"replaces only an earlier import, never another folder")
    if not folder.parent.is_dir():
        raise MapImportError(f"--out {str(folder)!r}: folder {str(folder.parent)!r} does not exist")
    notes: list[str] = []
    side, side_from = decide_traffic_side(traffic_side, *map_traffic_side(src, fmt))
    if traffic_side is None and side_from.startswith("default"):
        notes.append(side_from)
    crop = crop_m if crop_m is not None else max(3.0 * sensor_range_m, 200.0)
    with tempfile.TemporaryDirectory(prefix="ldt-import-") as tmp_name:
        tmp = Path(tmp_name)
        whole = tmp / "whole.net.xml"
        flag = {"osm": "--osm-files", "xodr": "--opendrive-files", "net": "--sumo-net-file"}[fmt]
        _netconvert([flag, str(src), *read_options(fmt, side), "--output-file", str(whole)], str(src))
        crossings: list[tuple[float, float]] = []
        if fmt == "osm" and has_osm_crossings(src):
            with_crossings = tmp / "crossings.net.xml"
            _netconvert([flag, str(src), *read_options(fmt, side), "--osm.crossings", "true",
                         "--output-file", str(with_crossings)], f"{src} (its crossings)")
            crossings = map_crossings(with_crossings) + way_midpoints(whole, osm_crossing_ways(src))
        candidates = junction_candidates(whole)
        chosen = choose_junction(candidates, junction)
        plain = tmp / "plain"
        plain.mkdir()
        _netconvert(["--sumo-net-file", str(whole), "--offset.disable-normalization", "true",
                     "--offset.x", f"{-chosen.x:.3f}", "--offset.y", f"{-chosen.y:.3f}",
                     # the boundary is in the offset (centred) coordinates
                     "--keep-edges.in-boundary", f"{-crop:.2f},{-crop:.2f},{crop:.2f},{crop:.2f}",
                     "--lefthand", "true" if side == "left" else "false",
                     "--plain-output-prefix", str(plain / PLAIN), "--output-file", str(tmp / "centred.net.xml")],
                    f"{src} (centring on junction {chosen.id})")
        (plain / f"{PLAIN}.netccfg").unlink(missing_ok=True)
        nodes = ET.parse(plain / f"{PLAIN}.nod.xml").getroot()
        edges = ET.parse(plain / f"{PLAIN}.edg.xml").getroot()
        rename, arms = road_names(nodes, edges, chosen.id)
        apply_names(plain, rename, centre_node=chosen.id)
        centred = [(x - chosen.x, y - chosen.y) for x, y in crossings]
        crossing_arms, far = add_crossings(plain, CENTRE_NODE, arms, centred, snap_m=CROSSING_SNAP_M)
        if crossing_arms and fmt == "osm":
            # the map has no signal programs: netconvert's own, rebuilt with the crossings' pedestrian phases
            (plain / f"{PLAIN}.tll.xml").unlink(missing_ok=True)
        if far:
            notes.append(f"{len(far)} crossing(s) of the map further than {CROSSING_SNAP_M:g} m from the junction "
                         f"are not modelled (at {', '.join(f'{d:g}' for d in far)} m)")
        write_config(plain)
        if folder.exists():
            shutil.rmtree(folder)
        shutil.copytree(plain, folder)
    (folder / SOURCES).mkdir()
    shutil.copy2(src, folder / SOURCES / src.name)
    net = build_network(folder, side)
    discovered = discover(net)
    discovered["traffic_side"] = {"side": side, "from": side_from}
    discovered["map"] = {"file": f"{SOURCES}/{src.name}", "format": fmt, "junction": chosen.id,
                         "junction_in_map_network_m": [round(chosen.x, 2), round(chosen.y, 2)]}
    discovered["candidates"] = [c.to_dict() for c in candidates[:10]]
    discovered["notes"] = notes
    twin_name = name or folder.resolve().name
    rsu = rsu_xy if rsu_xy is not None else default_rsu_xy(net, discovered["junction"]["id"])
    area = area_radius_m if area_radius_m is not None else min(15.0, sensor_range_m)
    desc = (f"Imported by ldt twin import from {src.name} ({fmt}), centred on junction {chosen.id}; "
            f"traffic side {side} ({side_from}). Traffic: the drivers, cyclists and pedestrians of "
            f"{calibration} (traffic.calibration), intersection-1's densities with equal approach shares, "
            f"until counts or a calibration of the demand replace them.")
    data = profile_data(twin_name, discovered, side, rsu, sensor_range_m, rsu_height_m, area, desc,
                        calibration=calibration)
    if counts_src is not None:
        shutil.copy2(counts_src, folder / COUNTS_FILE)
        data["traffic"]["demand"] = COUNTS_FILE
    (folder / TWIN_PROFILE).write_text("# ldt twin import: the twin profile (schema: profiles/twin/*.yaml)\n"
                                       + yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    (folder / DISCOVERED).write_text("# ldt twin import: read off the built network (testbed.twin.importer)\n"
                                     + yaml.safe_dump(discovered, sort_keys=False), encoding="utf-8")
    from testbed.twin.traffic import load_twin_profile, read_layout, validate_against_network

    try:
        profile = load_twin_profile(folder)
        validate_against_network(profile.traffic, read_layout(net), str(folder / TWIN_PROFILE))
    except UserError as exc:
        raise MapImportError(f"{exc} (the twin folder {str(folder)!r} is written; fix the file and load it again, "
                           f"or import again with --force)") from None
    return ImportResult(folder, chosen, candidates, side, side_from, discovered, net, notes)


# ------------------------------------------------------------------------------ the shipped twins


def shipped_discovered(folder: Path) -> dict[str, Any]:
    """What ``discovered.yaml`` of a shipped twin folder holds: its network read the way an import reads one."""
    from testbed.twin.traffic import load_twin_profile
    from testbed.twin.world import profile_network

    profile = load_twin_profile(folder)
    data = discover(profile_network(profile))
    data["traffic_side"] = {"side": profile.traffic_side, "from": f"the twin profile ({TWIN_PROFILE})"}
    data["map"] = {"file": None, "format": "plain", "junction": data["junction"]["id"],
                   "note": "hand-written netconvert sources (this folder); no map"}
    return data


def write_shipped_discovered() -> list[Path]:
    """Regenerate the shipped twin folders' ``discovered.yaml`` (``python3 -m testbed.twin.importer``)."""
    written = []
    for folder in shipped_twin_folders():
        path = folder / DISCOVERED
        path.write_text("# generated by python3 -m testbed.twin.importer: the network read as ldt twin import "
                        "reads one\n" + yaml.safe_dump(shipped_discovered(folder), sort_keys=False), encoding="utf-8")
        written.append(path)
    return written


if __name__ == "__main__":
    for p in write_shipped_discovered():
        print(p)
