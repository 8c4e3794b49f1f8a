"""The twin's world: one SUMO instance stepping an intersection at 10 Hz, as ground-truth frames.

``SumoWorld(intersection, density, seed)`` loads the twin profile
(``profiles/twin/intersection-N.yaml``), builds (or reuses) the network, draws the
demand for ``density`` from ``seed`` into a private run folder, starts SUMO (libsumo
in-process by default, or traci with a label of its own) and hands out one
``GroundTruthFrame`` per ``step()``: every vehicle, cyclist and pedestrian, in the RSU
frame (origin at ``rsu.x_m, rsu.y_m``, x east, y north).

Conventions beyond ``testbed.twin.frame``:

- ``x, y``: the object's centre (SUMO reports a vehicle's front bumper; the world
  moves it back by half the length along the heading).
- ``v_lon``: SUMO's speed along the lane; ``v_lat``: SUMO's lateral speed (sublane
  model, positive to the left); ``v = hypot(v_lon, v_lat)``. Pedestrians: ``v_lat = 0``.
- ``yaw``: from SUMO's angle (which follows the lateral motion in the sublane model).
- ``true_direction``: the movement of the vehicle's route at the junction (SUMO's
  connection direction s/l/L/r/R); ``unknown`` for pedestrians and the parked vehicle.
- ``parked``: the scenario's stopped vehicle (``traffic.parked``) while it stands.
- Frame time ``t`` starts after the profile's ``traffic.warmup_s`` (SUMO runs the warm-up
  before the first frame, so frame 0 already shows traffic).

The ego (``add_ego`` / ``move_ego`` / ``remove_ego``, used by ``testbed.rl.env``): one vehicle
driven from outside. ``move_ego(x, y, yaw)`` takes the ego's centre in the RSU frame and places
it for the next ``step()`` with ``vehicle.moveToXY(keepRoute=2)`` (SUMO maps it onto the nearest
lane, off-road allowed; SUMO derives its speed from the distance moved), so SUMO's drivers see
it as a leader, a junction occupant and a collision partner (not while it is off-road: then it
is on no lane). ``step()`` leaves the ego out of the frame (the frame holds the others only);
with no ego the frames are exactly what they were.

Snapshots (``SumoWorld(..., snapshots=True)``, ``save_state`` / ``load_state``): SUMO's state
file with its random generators, persons and full precision. ``load_state`` restarts SUMO from
the file (``--load-state``; its cost: docs/twin.md, Speed): SUMO 1.28's in-place ``simulation.loadState`` crashes a few
steps later when persons walk with the striping model, and loses the subscriptions. Loading a
file gives the same frames every time, in any process; they continue the saved run closely
(the same objects, positions within centimetres at first) but not exactly, so after a while
the traffic is another sample of the same demand. SUMO writes a random generator's state as its
number of draws counted since the *process's* first SUMO run; the world subtracts the counts
its run started with, so that a state file does not depend on what ran before in the process.

Density count (``objects_in_area``): objects whose centre lies inside the circle of
``rsu.area_radius_m`` around the junction centre (a circle, not the junction polygon:
it is simple, the same for recorded real logs, and includes the crossings).
"""

from __future__ import annotations

import contextlib
import io
import itertools
import logging
import math
import re
import select
import shutil
import socket
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from testbed.errors import UserError
from testbed.twin.folder import profile_path_of
from testbed.twin.frame import CATEGORY_CODE, DIRECTION_CODE, FRAME_PERIOD_S, UNKNOWN_DIRECTION, GroundTruthFrame
from testbed.twin.network import CENTRE_NODE, build_network, junction_centre
from testbed.twin.traffic import (
    DENSITIES,
    TwinProfile,
    generate_demand,
    level_at,
    load_twin_profile,
    read_layout,
)

__all__ = ["SumoWorld", "IntersectionInfo", "WorldError", "WorldSnapshot", "load_twin_profile",
           "intersection_geometry", "resolve_intersection", "DENSITIES", "profile_network", "intersection_info",
           "DENSITY_CLASSES", "density_class"]

BACKENDS = ("libsumo", "traci")
#: SUMO vehicle classes as frame categories
VCLASS_CATEGORY = {
    "passenger": "car", "private": "car", "taxi": "car", "evehicle": "car", "emergency": "car", "authority": "car",
    "delivery": "truck", "truck": "truck", "trailer": "truck", "bus": "bus", "coach": "bus",
    "motorcycle": "motorcycle", "moped": "motorcycle", "bicycle": "bicycle", "pedestrian": "pedestrian",
}

_VAR_SPEED = 0x40
_VAR_POSITION = 0x42
_VAR_ANGLE = 0x43
_VAR_SPEED_LAT = 0x32
_CMD_GET_VEHICLE_VARIABLE = 0xA4
_CMD_GET_PERSON_VARIABLE = 0xAE

_libsumo_open = False

# the two lines libsumo's __init__ prints (to stdout) when the installed pyarrow's version differs
# from the libarrow SUMO was built against
PYARROW_NOTICE = ("Warning! pyarrow is installed with version", " Try to uninstall pyarrow")


@contextlib.contextmanager
def _without_pyarrow_notice() -> Iterator[None]:
    """Import libsumo without its pyarrow notice on the user's terminal.

    libsumo's import prints, on stdout, that the installed pyarrow is not the one SUMO was built
    against. SUMO uses Arrow only for its own Parquet outputs, which the twin never asks for (it
    reads the state through the API), so the notice is noise on every agents and experiment
    command. Exactly those lines are dropped; anything else printed meanwhile goes to stderr,
    never to stdout, where it would land in the middle of ``--json`` output. (``LIBSUMO_AS_TRACI``
    is no way out: traci reads that variable as "be libsumo".)
    """
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            yield
    finally:
        for line in buf.getvalue().splitlines(keepends=True):
            if not line.startswith(PYARROW_NOTICE):
                sys.stderr.write(line)
        sys.stderr.flush()
_labels = itertools.count()
_ego_routes = itertools.count()

#: SUMO options for state files that continue a run exactly (``snapshots=True``)
SNAPSHOT_OPTIONS = ("--save-state.rng", "true", "--save-state.transportables", "true",
                    "--save-state.precision", "8")


class WorldError(UserError):
    """SUMO could not start, or the world was asked for something it does not have."""


@dataclass(frozen=True)
class IntersectionInfo:
    """What later stages need to know about the intersection (reward, perception, plots)."""

    name: str
    number: int | None
    net_path: Path
    #: junction centre and RSU position, SUMO network coordinates (metres)
    centre_xy: tuple[float, float]
    rsu_xy: tuple[float, float]
    #: junction centre in the RSU frame
    centre_rsu: tuple[float, float]
    area_radius_m: float
    sensor_range_m: float
    #: median width of the road lanes entering the junction (metres)
    lane_width_m: float
    #: highest speed limit on the roads entering the junction (m/s)
    speed_limit_mps: float


@dataclass(frozen=True)
class WorldSnapshot:
    """A saved SUMO state (no ego in it) and the world's frame counter at that moment."""

    path: Path
    sumo_time_s: float
    frame: int


def resolve_intersection(intersection: int | str | Path) -> str:
    """``1`` / ``"1"`` / ``"intersection-1"`` / a profile path / a twin folder -> the profile's name or path
    (a twin folder's ``twin.yaml``: ``testbed.twin.folder``)."""
    if isinstance(intersection, bool):
        raise WorldError(f"intersection {intersection!r}: expected a number, a profile name or a twin folder")
    if isinstance(intersection, int) or (isinstance(intersection, str) and intersection.isdigit()):
        return f"intersection-{int(intersection)}"
    return str(profile_path_of(intersection))


def _number_of(name: str) -> int | None:
    tail = name.rsplit("-", 1)[-1]
    return int(tail) if tail.isdigit() else None


def _lane_stats(net_path: Path, centre_node: str | None = None) -> tuple[float, float]:
    import xml.etree.ElementTree as ET

    incoming: set[str] = set()
    widths, speeds = [], []
    root = ET.parse(net_path).getroot()
    junctions = [j for j in root.iter("junction") if j.get("type") not in ("internal", "dead_end")]
    main = next((j for j in junctions if j.get("id") == CENTRE_NODE), None) or max(
        junctions, key=lambda j: len((j.get("incLanes") or "").split()))
    incoming = {lane.rsplit("_", 1)[0] for lane in (main.get("incLanes") or "").split() if not lane.startswith(":")}
    for edge in root.iter("edge"):
        if edge.get("id") in incoming:
            for lane in edge.iter("lane"):
                if "pedestrian" in (lane.get("allow") or "") and "passenger" not in (lane.get("allow") or ""):
                    continue
                widths.append(float(lane.get("width", "3.2")))
                speeds.append(float(lane.get("speed", "13.89")))
    return (float(np.median(widths)) if widths else 3.2), (max(speeds) if speeds else 13.89)


def intersection_info(profile: TwinProfile, net_path: Path) -> IntersectionInfo:
    cx, cy = junction_centre(net_path)
    rx, ry = profile.rsu.x_m, profile.rsu.y_m
    width, speed = _lane_stats(net_path)
    return IntersectionInfo(profile.name, _number_of(profile.name), net_path, (cx, cy), (rx, ry), (cx - rx, cy - ry),
                            profile.rsu.area_radius_m, profile.rsu.sensor_range_m, width, speed)


def profile_network(profile: TwinProfile) -> Path:
    """The built network of a twin profile, on the profile's traffic side when it names one
    (the one place the world, the lane map and the replay build a profile's network)."""
    side = getattr(profile, "traffic_side", None)
    return build_network(profile.network) if side is None else build_network(profile.network, side)


def intersection_geometry(name: str | int) -> tuple[Path, tuple[float, float], float]:
    """(built network path, RSU position in network coordinates, sensor range) of an intersection."""
    profile = load_twin_profile(resolve_intersection(name))
    return profile_network(profile), (profile.rsu.x_m, profile.rsu.y_m), profile.rsu.sensor_range_m


class SumoWorld:
    """One SUMO instance of one intersection; ``step()`` advances 0.1 s and returns the ground truth."""

    def __init__(self, intersection: int | str, density: str, seed: int, step_s: float = FRAME_PERIOD_S,
                 backend: str = "libsumo", end_s: float | None = None, keep_run_dir: bool = False,
                 snapshots: bool = False, live_port: int | None = None, gui: bool = False) -> None:
        global _libsumo_open
        self._closed = True
        self._live: _LiveSlot | None = None
        self._run_dir: Path | None = None
        self._ego_id: str | None = None
        self._ego_length_m = 0.0
        self._ego_types: set[str] = set()
        self.snapshots = bool(snapshots)
        if density not in DENSITIES:
            raise WorldError(f"density {density!r} is not allowed; allowed: {', '.join(DENSITIES)}")
        if backend not in BACKENDS:
            raise WorldError(f"backend {backend!r} is not allowed; allowed: {', '.join(BACKENDS)}")
        if not step_s > 0:
            raise WorldError(f"step_s {step_s!r}: allowed: > 0")
        if end_s is not None and not end_s > 0:
            raise WorldError(f"end_s {end_s!r}: allowed: > 0 or None")
        if live_port is not None and not 0 <= live_port <= 65535:
            raise WorldError(f"live_port {live_port!r}: allowed: 0 (any free port) to 65535, or None")
        if live_port is not None or gui:
            backend = "traci"  # libsumo is in-process: no window, no second client
        self.live_port = live_port
        self.gui = bool(gui)
        if backend == "libsumo" and _libsumo_open:
            raise WorldError("a libsumo world is already open in this process (libsumo allows one instance); "
                             "close it first or use backend='traci'")
        self.profile = load_twin_profile(resolve_intersection(intersection))
        self.density = density
        self.seed = int(seed)
        self.step_s = float(step_s)
        self.backend = backend
        self.end_s = end_s
        self.keep_run_dir = keep_run_dir
        self.net_path = profile_network(self.profile)
        self.intersection = intersection_info(self.profile, self.net_path)
        traffic = self.profile.traffic
        self.warmup_s = traffic.warmup_s
        self._run_dir = Path(tempfile.mkdtemp(prefix=f"ldt-world-{self.profile.name}-"))
        self.layout = read_layout(self.net_path)
        self.demand = generate_demand(traffic, self.layout, density, self.seed, self._run_dir, end_s=end_s,
                                      source=self.profile.source)
        self.error_log = self._run_dir / "sumo-errors.log"
        self.argv = self._argv()
        self.label = f"ldt-world-{next(_labels)}"
        self._start()
        self._closed = False
        if backend == "libsumo":
            _libsumo_open = True
        self._setup()

    # -- starting and stopping ------------------------------------------------------------------

    def _argv(self) -> list[str]:
        traffic = self.profile.traffic
        argv = [
            "sumo-gui" if self.gui else "sumo", "--net-file", str(self.net_path),
            "--route-files", str(self.demand.path),
            "--step-length", f"{self.step_s:g}", "--seed", str(self.seed),
            "--lateral-resolution", f"{traffic.lateral_resolution_m:g}",
            "--step-method.ballistic", "true",
            "--pedestrian.model", "striping",
            # deadlock breakers: a vehicle standing inside the junction is ignored by its foes after 20 s
            # (humans squeeze past), and a vehicle stuck for 120 s is teleported (rare: see docs)
            "--ignore-junction-blocker", "20", "--time-to-teleport", "120",
            "--collision.action", "warn", "--collision.check-junctions", "false",
            "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
            "--error-log", str(self.error_log),
            "--begin", "0",
        ]
        if self.end_s is not None:
            argv += ["--end", f"{self.warmup_s + self.end_s + self.step_s:g}"]
        if self.snapshots:
            argv += list(SNAPSHOT_OPTIONS)
        if self.gui:
            argv += ["--start", "true", "--quit-on-end", "true"]  # step at once, close with the world
        if self.live_port is not None:
            argv += ["--num-clients", "2"]  # the world and the slot it holds for a user's client
        return argv

    def _start(self, extra: tuple[str, ...] = ()) -> None:
        argv = self.argv + list(extra)
        if self.live_port is not None:
            sumo_port = _free_port()
            slot = _LiveSlot(sumo_port, self.live_port)  # the user's port first: a taken one is named
        try:
            if self.backend == "libsumo":
                with _without_pyarrow_notice():
                    import libsumo

                libsumo.start(argv)
                self._api = libsumo
            elif self.live_port is None:
                import traci

                traci.start(argv, label=self.label)
                self._api = traci.getConnection(self.label)
            else:
                import traci

                try:
                    traci.start(argv, port=sumo_port, label=self.label)  # returns once the slot is in too
                    self._api = traci.getConnection(self.label)
                    self._api.setOrder(1)  # the world steps first, a user's client after it
                    slot.start()
                except BaseException:
                    slot.close()
                    raise
                self._live = slot
        except Exception as exc:  # noqa: BLE001 - SUMO's errors come as several exception types
            detail = ""
            if self.error_log.is_file():
                detail = " ".join(self.error_log.read_text(errors="replace").split())[-800:]
            if self.backend == "libsumo":
                try:
                    import libsumo

                    libsumo.close()
                except Exception:  # noqa: BLE001
                    pass
            # the run folder stays for inspection
            raise WorldError(f"SUMO failed to start ({self.backend}) on {self.net_path} and {self.demand.path}: "
                             f"{detail or exc}") from None

    def _subscribe(self) -> None:
        api = self._api
        reach = 2000.0
        api.junction.subscribeContext(self._centre_id, _CMD_GET_VEHICLE_VARIABLE, reach,
                                      [_VAR_POSITION, _VAR_ANGLE, _VAR_SPEED, _VAR_SPEED_LAT])
        api.junction.subscribeContext(self._centre_id, _CMD_GET_PERSON_VARIABLE, reach,
                                      [_VAR_POSITION, _VAR_ANGLE, _VAR_SPEED])

    def _setup(self) -> None:
        api = self._api
        self._centre_id = self._centre_junction_id()
        self._subscribe()
        # SUMO writes each random generator's state as the number of draws, counted since the
        # process's first SUMO run (the count is not reset when a new run seeds the generator);
        # the counts at the start of this run make this run's state files independent of that
        self._rng_offsets: dict[tuple[str, str, str], int] | None = None
        if self.snapshots:
            start_file = self._run_dir / "run-start.state.xml"
            api.simulation.saveState(str(start_file))
            self._rng_offsets = _rng_counts(start_file.read_text())
        self._static: dict[str, tuple[int, float, float, int, bool]] = {}
        self._held: dict[str, tuple[float, float, float]] = {}  # stopped cars: SUMO position, angle
        self._vclass_cat: dict[str, int] = {}
        self._frame = 0
        self._rsu = np.array(self.intersection.rsu_xy)
        self._movement_code = {vid: DIRECTION_CODE[m] for vid, m in self.demand.movement_of.items()}
        if self.warmup_s > 0:
            api.simulationStep(self.warmup_s)
        self._t0 = api.simulation.getTime()

    def _centre_junction_id(self) -> str:
        cx, cy = self.intersection.centre_xy
        best, dist = None, math.inf
        for jid in self._api.junction.getIDList():
            if jid.startswith(":"):
                continue
            x, y = self._api.junction.getPosition(jid)
            d = math.hypot(x - cx, y - cy)
            if d < dist:
                best, dist = jid, d
        return best

    def close(self) -> None:
        """Stop SUMO and remove the run folder; safe to call more than once."""
        global _libsumo_open
        if not self._closed:
            self._closed = True
            process = getattr(self._api, "_process", None)
            try:
                self._api.close(wait=False) if self._live is not None else self._api.close()
            except Exception:  # noqa: BLE001 - closing a SUMO that already ended
                pass
            if self._live is not None:  # SUMO goes on with the slot alone until it lets go too
                self._live.close()
            if self._live is not None and process is not None:
                try:
                    process.wait(timeout=5)
                except Exception:  # noqa: BLE001 - a SUMO that does not end is ended
                    process.kill()
                    process.wait()
                self._live = None
            if self.backend == "libsumo":
                _libsumo_open = False
        self._cleanup_run_dir()

    def _cleanup_run_dir(self) -> None:
        if self._run_dir is not None and not self.keep_run_dir:
            shutil.rmtree(self._run_dir, ignore_errors=True)
            self._run_dir = None

    def __enter__(self) -> SumoWorld:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # a forgotten world must not block the next libsumo one
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass

    # -- stepping -------------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def run_dir(self) -> Path | None:
        return self._run_dir

    @property
    def live_address(self) -> tuple[str, int] | None:
        """Where a user's TraCI client connects (``live_port``; loopback only), or None."""
        return None if self._live is None else self._live.address

    @property
    def sumo(self) -> object:
        """The running SUMO's API (libsumo, or this world's traci connection), for measurements that
        read what the frames do not carry (teleports, the insertion backlog). Step only through
        :meth:`step`: a step taken on this handle would not be a frame."""
        if self._closed:
            raise WorldError("the world is closed")
        return self._api

    @property
    def time_s(self) -> float:
        """Frame time of the last step (seconds after the warm-up)."""
        return self._frame * self.step_s

    def demand_level(self, t: float | None = None) -> str:
        """The demand level in force at frame time ``t`` (``mixed`` cycles them)."""
        return level_at(self.profile.traffic, self.density, self.time_s if t is None else t)

    def _static_of(self, oid: str, is_person: bool) -> tuple[int, float, float, int, bool]:
        api = self._api
        if is_person:
            tid = api.person.getTypeID(oid)
            info = (CATEGORY_CODE["pedestrian"], api.person.getLength(oid), api.person.getWidth(oid),
                    UNKNOWN_DIRECTION, False)
        else:
            tid = api.vehicle.getTypeID(oid)
            cat = self._vclass_cat.get(tid)
            if cat is None:
                cat = CATEGORY_CODE[VCLASS_CATEGORY.get(api.vehicletype.getVehicleClass(tid), "unknown")]
                self._vclass_cat[tid] = cat
            info = (cat, api.vehicle.getLength(oid), api.vehicle.getWidth(oid),
                    self._movement_code.get(oid, UNKNOWN_DIRECTION), oid.startswith("parked."))
        self._static[oid] = info
        return info

    def step(self) -> GroundTruthFrame:
        """Advance one step and return every object SUMO simulates, in the RSU frame."""
        if self._closed:
            raise WorldError("the world is closed")
        api = self._api
        for vid, (fx, fy, angle) in self._held.items():
            api.vehicle.moveToXY(vid, "", -1, fx, fy, angle=angle, keepRoute=2)
            api.vehicle.setSpeed(vid, 0.0)
        api.simulationStep()
        self._frame += 1
        res = api.junction.getContextSubscriptionResults(self._centre_id)
        ids = sorted(res)  # the same order whatever the backend
        ego = self._ego_id
        if ego is not None and ego in res:
            ids.remove(ego)  # the frame holds the others only
        n = len(ids)
        static = self._static
        cat = np.empty(n, dtype=np.int8)
        length = np.empty(n)
        width = np.empty(n)
        direction = np.empty(n, dtype=np.int8)
        parked = np.zeros(n, dtype=bool)
        xy = np.empty((n, 2))
        angle = np.empty(n)
        v_lon = np.empty(n)
        v_lat = np.zeros(n)
        is_veh = np.zeros(n, dtype=bool)
        for i, oid in enumerate(ids):
            vals = res[oid]
            is_person = _VAR_SPEED_LAT not in vals
            info = static.get(oid) or self._static_of(oid, is_person)
            cat[i], length[i], width[i], direction[i], maybe_parked = info
            xy[i] = vals[_VAR_POSITION]
            angle[i] = vals[_VAR_ANGLE]
            v_lon[i] = vals[_VAR_SPEED]
            if not is_person:
                is_veh[i] = True
                v_lat[i] = vals[_VAR_SPEED_LAT]
                if maybe_parked and api.vehicle.isStopped(oid):
                    parked[i] = True
        yaw = np.radians(90.0 - angle)
        yaw = np.pi - np.mod(np.pi - yaw, 2.0 * np.pi)
        # SUMO reports the front bumper of a vehicle: move to the centre
        half = np.where(is_veh, 0.5 * length, 0.0)
        x = xy[:, 0] - half * np.cos(yaw) - self._rsu[0]
        y = xy[:, 1] - half * np.sin(yaw) - self._rsu[1]
        direction[parked] = UNKNOWN_DIRECTION
        if len(static) > 4096:
            live = set(ids)
            for oid in [k for k in static if k not in live]:
                del static[oid]
        return GroundTruthFrame(
            t=round(self._frame * self.step_s - self.step_s, 9), frame=self._frame - 1, sumo_id=ids, category=cat,
            length=length, width=width, x=x, y=y, yaw=yaw, v=np.hypot(v_lon, v_lat), v_lon=v_lon, v_lat=v_lat,
            true_direction=direction, parked=parked)

    def advance(self, seconds: float) -> None:
        """Run SUMO for ``seconds`` (whole steps) without building frames (fast-forward)."""
        if self._closed:
            raise WorldError("the world is closed")
        steps = int(round(seconds / self.step_s))
        if steps > 0:
            self._frame += steps
            # SUMO runs to the time it has after `_frame` steps
            self._api.simulationStep(self._t0 + self._frame * self.step_s)

    # -- the ego --------------------------------------------------------------------------------

    @property
    def ego_id(self) -> str | None:
        """The ego's SUMO id while one is in the world, else None."""
        return self._ego_id

    def add_ego(self, route_edges: list[str], depart_pos_m: float = 0.0, length_m: float = 4.5,
                width_m: float = 1.8, ego_id: str = "ego", depart_lane: int | str = "best",
                vehicle_class: str = "passenger") -> None:
        """Add the ego vehicle on ``route_edges`` (SUMO edge ids), front bumper ``depart_pos_m``
        along the first edge. SUMO inserts it at the next ``step()``; call ``move_ego`` first to
        put it exactly where the driving model has it (insertion is then forced, even into a
        gap SUMO would refuse). SUMO never steers it: lane changes off, and every ``move_ego``
        overrides its position."""
        if self._closed:
            raise WorldError("the world is closed")
        if self._ego_id is not None:
            raise WorldError(f"the world already has an ego ({self._ego_id!r}); remove it first")
        if not (length_m > 0 and width_m > 0):
            raise WorldError(f"ego size {length_m!r} x {width_m!r}: allowed: > 0")
        api = self._api
        type_id = f"ldt.ego.{vehicle_class}.{length_m:g}x{width_m:g}"
        if type_id not in self._ego_types:
            api.vehicletype.copy("DEFAULT_VEHTYPE", type_id)
            api.vehicletype.setVehicleClass(type_id, vehicle_class)
            api.vehicletype.setLength(type_id, float(length_m))
            api.vehicletype.setWidth(type_id, float(width_m))
            api.vehicletype.setImperfection(type_id, 0.0)
            self._ego_types.add(type_id)
        route_id = f"ldt.ego.route.{next(_ego_routes)}"
        try:
            api.route.add(route_id, list(route_edges))
            api.vehicle.add(ego_id, route_id, typeID=type_id, depart="now", departLane=str(depart_lane),
                            departPos=f"{float(depart_pos_m):.3f}", departSpeed="0")
            api.vehicle.setLaneChangeMode(ego_id, 0)
        except Exception as exc:  # noqa: BLE001 - TraCIException / libsumo's TraCIException
            raise WorldError(f"could not add the ego {ego_id!r} on {list(route_edges)}: {exc}") from None
        self._ego_id = ego_id
        self._ego_length_m = float(length_m)

    def move_ego(self, x: float, y: float, yaw: float) -> None:
        """Place the ego's centre at ``(x, y)`` (RSU frame, m) heading ``yaw`` (rad, CCW from east)
        for the next ``step()``: SUMO's front bumper goes half a length ahead, the angle is
        ``90 - degrees(yaw)`` (clockwise from north); ``keepRoute=2`` (any lane, or off-road)."""
        if self._closed:
            raise WorldError("the world is closed")
        if self._ego_id is None:
            raise WorldError("the world has no ego; add_ego first")
        half = 0.5 * self._ego_length_m
        fx = float(x) + self._rsu[0] + half * math.cos(yaw)
        fy = float(y) + self._rsu[1] + half * math.sin(yaw)
        angle = (90.0 - math.degrees(yaw)) % 360.0
        self._api.vehicle.moveToXY(self._ego_id, "", -1, fx, fy, angle=angle, keepRoute=2)

    def ego_pose(self) -> tuple[float, float, float, float] | None:
        """SUMO's view of the ego after the last ``step()``: centre ``(x, y)`` in the RSU frame,
        yaw (rad) and speed (m/s); None while it is not (yet) in the network."""
        ego = self._ego_id
        if ego is None or self._closed:
            return None
        api = self._api
        # asked directly: an off-road ego is in no lane, so the junction's subscription misses it
        if ego not in api.vehicle.getIDList():
            return None
        px, py = api.vehicle.getPosition(ego)
        yaw = float(np.pi - np.mod(np.pi - math.radians(90.0 - api.vehicle.getAngle(ego)), 2.0 * np.pi))
        half = 0.5 * self._ego_length_m
        return (px - half * math.cos(yaw) - self._rsu[0], py - half * math.sin(yaw) - self._rsu[1], yaw,
                float(api.vehicle.getSpeed(ego)))

    def add_stopped_vehicle(self, vehicle_id: str, route_edges: list[str], x: float, y: float, yaw: float,
                            length_m: float = 4.5, width_m: float = 1.8) -> None:
        """A car that stands still at ``(x, y, yaw)`` (RSU frame, centre) from the next step on: a
        broken-down car on the road, an obstacle the human drivers queue behind and the ego must
        stop for (or hit). SUMO simulates it like any vehicle; every step puts it back in place."""
        if self._closed:
            raise WorldError("the world is closed")
        api = self._api
        type_id = f"ldt.stopped.{length_m:g}x{width_m:g}"
        if type_id not in self._ego_types:
            api.vehicletype.copy("DEFAULT_VEHTYPE", type_id)
            api.vehicletype.setLength(type_id, float(length_m))
            api.vehicletype.setWidth(type_id, float(width_m))
            self._ego_types.add(type_id)
        route_id = f"ldt.stopped.route.{next(_ego_routes)}"
        try:
            api.route.add(route_id, list(route_edges))
            api.vehicle.add(vehicle_id, route_id, typeID=type_id, depart="now", departSpeed="0")
            api.vehicle.setLaneChangeMode(vehicle_id, 0)
        except Exception as exc:  # noqa: BLE001
            raise WorldError(f"could not add the stopped car {vehicle_id!r}: {exc}") from None
        half = 0.5 * float(length_m)
        self._held[vehicle_id] = (float(x) + self._rsu[0] + half * math.cos(yaw),
                                  float(y) + self._rsu[1] + half * math.sin(yaw), (90.0 - math.degrees(yaw)) % 360.0)

    def ego_collisions(self) -> list[str]:
        """Ids of the objects SUMO saw colliding with the ego in the last step (SUMO checks lanes
        only, not the junction's inside: ``--collision.check-junctions false``)."""
        ego = self._ego_id
        if ego is None or self._closed:
            return []
        out = []
        for c in self._api.simulation.getCollisions():
            if c.collider == ego:
                out.append(c.victim)
            elif c.victim == ego:
                out.append(c.collider)
        return sorted(set(out))

    def remove_ego(self) -> None:
        """Take the ego out of SUMO (safe when there is none)."""
        ego, self._ego_id = self._ego_id, None
        if ego is None or self._closed:
            return
        try:
            self._api.vehicle.remove(ego)
        except Exception:  # noqa: BLE001 - already gone (arrived, or never inserted)
            pass

    # -- snapshots ------------------------------------------------------------------------------

    def save_state(self, path: str | Path) -> WorldSnapshot:
        """Save SUMO's state (needs ``snapshots=True``, and no ego in the world)."""
        if self._closed:
            raise WorldError("the world is closed")
        if not self.snapshots:
            raise WorldError("this world was started without snapshots=True (SUMO would leave its random "
                             "generators and the pedestrians out of the state file)")
        if self._ego_id is not None:
            raise WorldError("remove the ego before saving the state (snapshots hold the human traffic only)")
        path = Path(path)
        self._api.simulation.saveState(str(path))
        if self._rng_offsets:  # a run started without a state file: count from its start
            path.write_text(_rebase_rng_counts(path.read_text(), self._rng_offsets))
        return WorldSnapshot(path, float(self._api.simulation.getTime()), self._frame)

    def load_state(self, snapshot: WorldSnapshot) -> None:
        """Go back to ``snapshot``: SUMO restarts from the state file (see the module docstring);
        the ego, if any, is gone afterwards."""
        global _libsumo_open
        if self._closed:
            raise WorldError("the world is closed")
        if not Path(snapshot.path).is_file():
            raise WorldError(f"state file {str(snapshot.path)!r} does not exist")
        if self._live is not None:
            raise WorldError("a live world (live_port) cannot load a state: SUMO would restart without the "
                             "user's client")
        self._ego_id = None
        self._ego_types = set()
        self._held = {}
        try:
            self._api.close()
        except Exception:  # noqa: BLE001
            pass
        if self.backend == "traci":
            self.label = f"ldt-world-{next(_labels)}"
        try:
            self._start(("--load-state", str(snapshot.path)))
        except WorldError:
            self._closed = True
            if self.backend == "libsumo":
                _libsumo_open = False
            raise
        self._subscribe()
        self._frame = snapshot.frame
        self._rng_offsets = None  # loading a state sets the counts to the file's

    def objects_in_area(self, frame: GroundTruthFrame) -> int:
        """The density count: objects whose centre is within ``area_radius_m`` of the junction centre."""
        cx, cy = self.intersection.centre_rsu
        r = self.intersection.area_radius_m
        return int(np.count_nonzero((frame.x - cx) ** 2 + (frame.y - cy) ** 2 <= r * r))

    def run(self, steps: int):
        """Yield ``steps`` frames."""
        for _ in range(steps):
            yield self.step()


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


log_live = logging.getLogger("testbed.twin.world")
_TRACI_STEP = struct.pack("!iBBd", 14, 10, 0x02, 0.0)  # CMD_SIMSTEP to "one step"
_TRACI_CLOSE = struct.pack("!iBB", 6, 2, 0x7F)  # CMD_CLOSE
_TRACI_ORDER_2 = struct.pack("!iBBi", 10, 6, 0x03, 2)  # CMD_SETORDER 2
_TRACI_ORDER_OK = struct.pack("!iBBBi", 11, 7, 0x03, 0x00, 0)  # its status answer: RTYPE_OK, no text
_TRACI_CLOSE_OK = struct.pack("!iBBBi", 11, 7, 0x7F, 0x00, 0)
_CMD_CLOSE = 0x7F
_CMD_SETORDER = 0x03
_TRACI_MAX_MESSAGE = 64 << 20


def _traci_commands(body: bytes) -> list[int]:
    """The command ids of one TraCI message body (after its 4-byte length)."""
    ids, pos = [], 0
    while pos < len(body):
        n = body[pos]
        if n == 0:  # the long form: 0, then a 4-byte length counting those 5 bytes
            if pos + 6 > len(body):
                break
            n = struct.unpack_from("!i", body, pos + 1)[0]
            ids.append(body[pos + 5])
        else:
            ids.append(body[pos + 1] if pos + 1 < len(body) else -1)
        if n <= 0:
            break
        pos += n
    return ids


class _LiveSlot:
    """The second TraCI client of a live world (``SumoWorld(live_port=...)``), held by the world.

    SUMO's multi-client TraCI steps only when every client has asked for the step, and its server
    listens on all interfaces (SUMO 1.28 has no option for the address) until all ``--num-clients``
    are in. So the world takes both places itself, at once, and SUMO closes that port; this slot
    asks for every step while nobody is attached (the run never waits for a user), and listens on
    loopback only, at ``address``. A client that connects there gets the slot: its TraCI messages,
    whole, go to SUMO and SUMO's answers come back, so it reads the world between the world's steps,
    and SUMO steps when both the world and the client have asked. When the client leaves (with
    ``close()`` or by dropping the connection), the slot answers what is in flight and goes back
    to stepping, and the next client may attach. One client at a time; while one is attached, the
    world waits for its steps (a client that stops stepping stops the world: that is SUMO's
    lockstep, and the point, for a debugger). The slot's execution order is 2, set before SUMO's first
    step as SUMO requires; a client's own ``setOrder`` and ``close`` are answered by the slot, not
    passed on (SUMO would drop the slot on a close)."""

    def __init__(self, sumo_port: int, listen_port: int) -> None:
        self._stop = threading.Event()
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind(("127.0.0.1", listen_port))
        except OSError as exc:
            self.listener.close()
            raise WorldError(f"live_port {listen_port}: 127.0.0.1:{listen_port} is not free ({exc.strerror})") from None
        self.listener.listen(1)
        self.address: tuple[str, int] = self.listener.getsockname()
        self._sumo_port = sumo_port
        self.sumo: socket.socket | None = None
        self.clients = 0  # how many clients attached so far
        self.error: BaseException | None = None
        self._connected = threading.Event()
        # connect while traci.start waits for SUMO (SUMO answers nobody before both are in), and
        # ask for the first step at once: SUMO may serve this client first
        self._thread = threading.Thread(target=self._main, name="ldt-world-live", daemon=True)
        self._thread.start()

    def _main(self) -> None:
        self._connect()
        if self.sumo is not None:
            try:  # SUMO wants every client's order before its first step: the world is 1, this 2
                self.sumo.sendall(_TRACI_ORDER_2)
                self._read_message(self.sumo)
            except (OSError, ConnectionError):
                self.sumo = None
        self._connected.set()
        if self.sumo is not None:
            self._run()

    def _connect(self) -> None:
        deadline = time.monotonic() + 60.0
        while not self._stop.is_set():
            try:
                sock = socket.create_connection(("127.0.0.1", self._sumo_port), timeout=1.0)
            except OSError:
                if time.monotonic() > deadline:
                    return
                time.sleep(0.02)
                continue
            sock.settimeout(None)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.sumo = sock
            return

    def start(self) -> None:
        """Check that the slot is SUMO's second client (traci.start has returned: both are in)."""
        self._connected.wait(timeout=5.0)
        if self.sumo is None:
            raise WorldError("the live world's second TraCI client did not connect to SUMO")

    # -- SUMO's side -----------------------------------------------------------------------------

    def _read_message(self, sock: socket.socket) -> bytes:
        head = self._read_exactly(sock, 4)
        return head + self._read_exactly(sock, struct.unpack("!i", head)[0] - 4)

    def _read_exactly(self, sock: socket.socket, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("connection closed")
            buf += chunk
        return bytes(buf)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self.sumo.sendall(_TRACI_STEP)
                user = None
                while not self._stop.is_set():  # the step's answer comes when the world steps
                    ready, _, _ = select.select([self.sumo, self.listener], [], [], 0.2)
                    if self.sumo in ready:
                        self._read_message(self.sumo)
                        break
                    if self.listener in ready and user is None:
                        user, _ = self.listener.accept()  # attached once this step is answered
                if self._stop.is_set():
                    return
                if user is None:
                    with contextlib.suppress(BlockingIOError, OSError):
                        self.listener.setblocking(False)
                        user, _ = self.listener.accept()
                    self.listener.setblocking(True)
                if user is not None:
                    self.clients += 1
                    if self._serve(user):
                        return  # the client closed the slot: SUMO goes on with the world alone
        except (OSError, ConnectionError) as exc:
            if not self._stop.is_set():
                self.error = exc
                log_live.warning("live world: the user's slot ended: %s", exc)

    def _serve(self, user: socket.socket) -> bool:
        """Splice ``user`` and SUMO; True when the user sent CMD_CLOSE (the slot is gone)."""
        user.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        pending = bytearray()  # the user's bytes of a message not yet whole
        in_flight = 0  # messages sent to SUMO not answered yet
        closed = leaving = False
        try:
            while not self._stop.is_set() and not leaving:
                ready, _, _ = select.select([user, self.sumo], [], [], 0.2)
                if self.sumo in ready:
                    msg = self._read_message(self.sumo)
                    in_flight -= 1
                    with contextlib.suppress(OSError):
                        user.sendall(msg)
                    if closed and in_flight == 0:
                        return True
                if user in ready:
                    try:
                        chunk = user.recv(1 << 16)
                    except OSError:
                        chunk = b""
                    if not chunk:
                        break
                    pending += chunk
                    while len(pending) >= 4:
                        n = struct.unpack_from("!i", pending)[0]
                        if not 4 < n <= _TRACI_MAX_MESSAGE:  # not TraCI: the client is let go
                            leaving = True
                            break
                        if len(pending) < n:
                            break
                        msg, pending = bytes(pending[:n]), pending[n:]
                        commands = _traci_commands(msg[4:])
                        if commands == [_CMD_SETORDER]:  # the slot's order is set; SUMO's docs have
                            with contextlib.suppress(OSError):  # clients call it: answered here
                                user.sendall(_TRACI_ORDER_OK)
                            continue
                        if commands == [_CMD_CLOSE]:  # the client leaves, the slot stays for the next
                            with contextlib.suppress(OSError):
                                user.sendall(_TRACI_CLOSE_OK)
                            leaving = True
                            break
                        self.sumo.sendall(msg)
                        in_flight += 1
                        if _CMD_CLOSE in commands:
                            closed = True
            if closed:
                return True
            while in_flight > 0 and not self._stop.is_set():  # the user left: answer what is in flight
                ready, _, _ = select.select([self.sumo], [], [], 0.2)
                if ready:
                    self._read_message(self.sumo)
                    in_flight -= 1
            return False
        finally:
            user.close()

    def close(self) -> None:
        self._stop.set()
        for sock in (self.listener, self.sumo):
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)
                with contextlib.suppress(OSError):
                    sock.close()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)


_RNG_ELEMENT = re.compile(r"<(rng\w+)\b([^>]*)>")
_ATTRIBUTE = re.compile(r'(\S+?)="([^"]*)"')


def _rng_counts(state_xml: str) -> dict[tuple[str, str, str], int]:
    """{(element, index, attribute): draws} of a state file's random generators (counts only)."""
    out = {}
    for tag, attrs in _RNG_ELEMENT.findall(state_xml):
        values = dict(_ATTRIBUTE.findall(attrs))
        index = values.pop("index", "")
        for name, value in values.items():
            if value.isdigit():
                out[(tag, index, name)] = int(value)
    return out


def _rebase_rng_counts(state_xml: str, offsets: dict[tuple[str, str, str], int]) -> str:
    """The state file with each generator's draw count less its count at the run's start
    (a generator past SUMO's count limit is written as its full state, which needs nothing)."""

    def element(m: re.Match) -> str:
        tag, attrs = m.group(1), m.group(2)
        index = dict(_ATTRIBUTE.findall(attrs)).get("index", "")

        def attribute(a: re.Match) -> str:
            name, value = a.group(1), a.group(2)
            if name != "index" and value.isdigit():
                value = str(max(0, int(value) - offsets.get((tag, index, name), 0)))
            return f'{name}="{value}"'

        return f"<{tag}{_ATTRIBUTE.sub(attribute, attrs)}>"

    return _RNG_ELEMENT.sub(element, state_xml)


#: the paper's density classes by objects inside the intersection area: (name, lowest, highest count)
DENSITY_CLASSES = (("low", 0, 2), ("middle", 3, 6), ("high", 7, 10**9))


def density_class(count: int) -> str:
    """The paper's class of a count: low (< 3), middle (3-6), high (> 6)."""
    return next(name for name, lo, hi in DENSITY_CLASSES if lo <= count <= hi)
