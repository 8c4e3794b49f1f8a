"""An intersection's map for the live view: lane centrelines, lane widths and junction outlines.

Read straight from the built SUMO ``.net.xml`` (``testbed.twin.network.build_network``) with the
standard library's XML parser: sumolib would do it too, but the view needs only three attributes
(``shape``, ``width``, ``allow``) and the tap process then imports no SUMO. Coordinates are the
network's own, which is the map frame the tap's records are in (``testbed.nodes.tap``).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from testbed.errors import UserError

#: kinds of :class:`Lane`: a road lane, a sidewalk (pedestrians only), a junction's internal lane
LANE_KINDS = ("road", "walk", "internal")


@dataclass(frozen=True)
class Lane:
    """One lane: its centreline (map frame, metres), its width and its kind (:data:`LANE_KINDS`)."""

    id: str
    points: tuple[tuple[float, float], ...]
    width_m: float
    kind: str


@dataclass(frozen=True)
class MapGeometry:
    """What the view draws of one intersection: its lanes and its junctions' outlines."""

    lanes: tuple[Lane, ...]
    junctions: tuple[tuple[tuple[float, float], ...], ...]


def _shape(text: str | None) -> tuple[tuple[float, float], ...]:
    points = []
    for pair in (text or "").split():
        xy = pair.split(",")
        points.append((float(xy[0]), float(xy[1])))
    return tuple(points)


def _kind(edge_function: str | None, allow: str | None) -> str:
    if edge_function == "internal":
        return "internal"
    allowed = (allow or "").split()
    return "walk" if "pedestrian" in allowed and "passenger" not in allowed else "road"


def parse_network(text: str, where: str = "network") -> MapGeometry:
    """The lanes and junction outlines of a SUMO network's XML ``text`` (``where`` names it in errors).

    Crossings and walking areas are left out (pedestrian paths that only clutter a driving view);
    a junction outline needs three points (dead ends often have none)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise UserError(f"{where}: not a SUMO network: {exc}") from None
    lanes: list[Lane] = []
    for edge in root.iter("edge"):
        function = edge.get("function")
        if function in ("crossing", "walkingarea"):
            continue
        for lane in edge.iter("lane"):
            try:
                points = _shape(lane.get("shape"))
                width = float(lane.get("width", "3.2"))
            except (ValueError, IndexError):
                raise UserError(f"{where}: lane {lane.get('id')!r}: a shape or width that is not numbers") from None
            if len(points) >= 2:
                lanes.append(Lane(str(lane.get("id")), points, width, _kind(function, lane.get("allow"))))
    junctions = []
    for junction in root.iter("junction"):
        if junction.get("type") == "internal":
            continue
        try:
            outline = _shape(junction.get("shape"))
        except (ValueError, IndexError):
            raise UserError(f"{where}: junction {junction.get('id')!r}: a shape that is not numbers") from None
        if len(outline) >= 3:
            junctions.append(outline)
    return MapGeometry(tuple(lanes), tuple(junctions))


def read_network(path: str | Path) -> MapGeometry:
    """:func:`parse_network` of the ``.net.xml`` file at ``path``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise UserError(f"{path}: cannot read the SUMO network: {exc.strerror}") from None
    return parse_network(text, str(path))
