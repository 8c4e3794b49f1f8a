"""A run's scenario: which worlds, RSUs, CAVs, links and faults ``ldt run`` starts.

Scenarios are YAML files in ``profiles/scenarios/`` (or any path), validated on
load like every profile: an unknown key, a wrong type or a value out of range
is a ``ProfileError`` naming the file and the key path. ``default.yaml`` is the
one ``ldt run`` takes with no argument. ``docs/nodes.md`` describes each key.

One RSU watches one intersection and has one world process (SUMO) of its own:
the twins of different intersections are different SUMO networks. A CAV
passes one RSU, on a route through its intersection; ``count`` replicates a
CAV entry (``cav-1`` .. ``cav-N``) departing ``spacing_s`` apart.

An RSU's twin is a shipped intersection (``intersection: 1``) or a twin folder of
one's own (``twin: DIR``, from ``ldt twin import``; relative to the scenario file).
A CAV's route is ``direction`` and ``approach``, or ``route: APPROACH-MOVEMENT``;
both are checked against the twin's routes (its folder's ``discovered.yaml``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from testbed.bundles.store import normalize_intersection
from testbed.config import Reader, kind, read_yaml, resolve_profile
from testbed.errors import ProfileError, UserError
from testbed.net.profile import load_profile
from testbed.net.realtime import DEFAULT_PRESET
from testbed.net.realtime import load_config as load_realtime
from testbed.twin.frame import FRAME_PERIOD_S
from testbed.twin.replay import TRAFFIC_MODES

__all__ = [
    "Scenario", "RsuSpec", "CavSpec", "CpSpec", "DownloadSpec", "DriveSpec", "FaultSpec", "LinkChoice",
    "load_scenario", "parse_scenario", "DEFAULT_SCENARIO", "RADIOS", "LOWLATENCY_MAX_BYTES", "CP_ENCODINGS",
    "RAW_HEADER_BYTES", "RAW_POINT_BYTES", "raw_frame_bytes", "raw_points_for_rate",
]

#: Largest message a sender puts on a zenoh low-latency session: under what zenoh 1.10's
#: low-latency transport delivered over tcp/ (49,144 B), with room for a longer key expression.
#: Defined here, below ``testbed.nodes``, because a scenario is refused on it (``cp.lowlatency``
#: with raw frames); ``testbed.nodes.bus`` uses this value.
LOWLATENCY_MAX_BYTES = 48_000
#: a raw CP frame's size: the message header and 16 B a point (``testbed.nodes.cp_message``'s
#: ``HEADER_BYTES`` and ``POINT_BYTES``, held equal by a test), for sizing frames from a rate
RAW_HEADER_BYTES = 56
RAW_POINT_BYTES = 16


def raw_frame_bytes(points: int) -> int:
    """Bytes of one raw CP frame of ``points`` points."""
    return RAW_HEADER_BYTES + points * RAW_POINT_BYTES


def raw_points_for_rate(mbps: float) -> int:
    """The fewest points whose frames, one per world step (10 Hz), make a stream of at least ``mbps``
    Mbit/s (1 Mbit = 10^6 bit): 25 Mbit/s is 312,500 B a frame, 19,528 points."""
    frame = mbps * 1e6 / 8 * FRAME_PERIOD_S
    return max(1, math.ceil((frame - RAW_HEADER_BYTES) / RAW_POINT_BYTES - 1e-9))

DEFAULT_SCENARIO = "default"
#: the radios of a CAV towards an RSU (``cellular`` goes to the cloud)
RADIOS = ("wifi", "mmwave")
DENSITIES = ("low", "middle", "high", "mixed")
DIRECTIONS = ("right", "left", "straight")
TRANSPORTS = ("tcp", "quic")
#: ``cp.encoding`` (``testbed.nodes.cp_message.ENCODINGS``, which a test holds equal)
CP_ENCODINGS = ("compact", "ros2", "cpm")
FAULT_KINDS = ("outage", "kill", "stall")
LINK_ROLES = ("wifi", "mmwave", "cellular", "backhaul")


@dataclass(frozen=True)
class LinkChoice:
    """The link profile of each role (names or paths, see ``ldt link list``)."""

    wifi: str = "wifi-5ghz"
    mmwave: str = "mmwave-60ghz"
    cellular: str = "cellular"
    backhaul: str = "backhaul"
    realtime: str = DEFAULT_PRESET
    """How the links process's relay thread is timed: a preset of ``testbed.net.realtime`` or a YAML file."""

    def of(self, role: str) -> str:
        return getattr(self, role)


@dataclass(frozen=True)
class RsuSpec:
    id: str
    intersection: int | str
    """A shipped intersection's number, or the profile (``DIR/twin.yaml``, absolute) of ``twin``."""
    density: str = "middle"
    agents: str = "agents"
    """Folder of agent bundles this RSU serves (relative paths: to the repository)."""
    world_seed: int | None = None
    """Traffic seed of this RSU's SUMO twin (None: the scenario's seed x 1000 + the RSU's index). The HiL
    matrix sets it to its world seed, so that a networked test meets the fast mode's traffic."""
    traffic: str = "reactive"
    """reactive: SUMO's drivers, who see the ego; replay: a recorded RSU object log replayed around the
    ego, non-reactive (``testbed.twin.replay``; the paper's HiL)."""
    traffic_log: str | None = None
    """replay: the object log (Parquet or CSV, this intersection's); None: the cached 30-minute mixed
    recording of the world seed (recorded when the run is planned, the first time)."""
    twin: str | None = None
    """``twin: DIR``: the twin folder of one's own this RSU watches (absolute); None: a shipped intersection."""

    @property
    def twin_label(self) -> str:
        """The twin in messages: ``intersection 1``, or ``twin DIR``."""
        return f"twin {self.twin}" if self.twin is not None else f"intersection {self.intersection}"


@dataclass(frozen=True)
class CavSpec:
    id: str
    rsu: str
    direction: str = "right"
    approach: str | None = None
    """Approach edge of the route (None: the intersection's default route, the paper's #1 / #2)."""
    depart_s: float = 1.0
    """Seconds after the world starts real time that the CAV starts driving."""
    start_before_m: float = 50.0
    """Where it starts: this far (along the route) before the stop line."""
    speed_kmh: float = 20.0
    time_of_day: str | None = None
    weather: str | None = None
    drive: str = "scripted"
    """"scripted": the world moves the CAV along its route at ``speed_kmh``; "closed": the CAV's own
    control (conventional planner, the local agent inside 15 m) moves it in SUMO (one per twin)."""
    agent: str = "auto"
    """"auto": the RSU picks the agent for the CAV's route; "none": no download, the conventional
    planner throughout; a bundle name (``intersection-2-right``): that agent, whatever the route
    (the experiment matrix drives local #2 through intersection #1)."""
    agent_intersection: str | None = None
    """With a bundle name as ``agent``: the intersection that agent's signed metadata must name
    (``intersection-1``), when it is another than the one this CAV drives: the paper's cross-check,
    local #1 on route #2. None: its RSU's own, as any agent the CAV takes (a signed agent of another
    intersection is refused, ``wrong_target``)."""
    episode: int | None = None
    """Closed loop only: start like run *k* of the experiment matrix: the world searches the
    traffic from episode seed *k*'s time for the density class and a free start spot (as the fast
    mode does), then places the ego; None: the ego starts when the warm-up ends."""
    stopped_car_m: float | None = None
    """Closed loop only: a broken-down car stands still on the route this far ahead of the start."""
    start_before_range_m: float | None = None
    """Closed loop only: start this far along the route before the point where it enters the 15 m
    local driving range (the fast mode's ``start_before_m``), instead of ``start_before_m``."""


@dataclass(frozen=True)
class CpSpec:
    mode: str = "objects"
    """"objects" (object lists, the SSMS message) or "raw" (point-cloud-sized frames)."""
    raw_points: int = 57_600
    """Points of a raw frame (16 B each, plus a 56 B header); the scenario may give ``rate_mbps``
    instead, the stream's mean rate, and the points are sized from it (``raw_points_for_rate``)."""
    max_age_s: float = 0.15
    """CP older than this is not fused, and the RSU counts as silent (1.5 control periods)."""
    probe_seconds: float = 1.0
    """Saturating capacity probe of the first CAV's Wi-Fi link before the drive (0: none)."""
    probe_mbps: float = 60.0
    """Offered rate of the probe; above the link's capacity, so that the link, not the sender, limits."""
    direct_mirror: bool = True
    """Mirror each CP message to the first CAV over a direct (unemulated) path: the middleware's own cost."""
    lowlatency: bool = True
    """The CP sessions use zenoh's low-latency transport (``testbed.nodes.bus``): less middleware
    delay per message (``ldt node bench``; docs/nodes.md), messages up to 48,000 B (705 objects; a
    larger frame is logged and not sent).
    Default: on for "objects", off for "raw", whose frames it cannot carry."""
    skew_ms: float = 10.0
    """The clock skew allowed between an RSU and a CAV (ms): a CP message generated more than this after
    its receipt is refused as from the future (``testbed.nodes.cp_auth``; one host here: 0 in fact)."""
    accept_age_s: float = 1.0
    """A CP message generated longer ago than this (+ skew) is refused as stale (at least ``max_age_s``:
    a late genuine message still counts in the latency KPI; driving uses only ``max_age_s``)."""
    replay_window: int = 64
    """Sequence numbers in the CAV's replay window per RSU (RFC 4303's sliding bitmap)."""
    plausibility_margin_m: float = 10.0
    """How far past its RSU's sensor range a CP object may lie before the message is refused."""
    auth: str = "signed"
    """``security.cp``: signed (each message signed by its RSU's certificate, checked by the CAV) or
    plain (the same checks without the signature: for a side-by-side measurement)."""
    encoding: str = "compact"
    """The bytes on the wire (:data:`CP_ENCODINGS`; ``testbed.nodes.cp_message.ENCODINGS``): the
    testbed's compact format, Autoware's ROS 2 ``TrackedObjects`` on rmw_zenoh's key expression
    (``ros2``), or the ETSI CPM (``cpm``). Object lists only: raw frames are compact."""


@dataclass(frozen=True)
class DownloadSpec:
    transport: str = "tcp"
    """"tcp": zenoh over the TCP relay; "quic": zenoh's reliable udp (``?rel=1``) through the UDP relay."""
    chunk_kib: int = 256
    chunk_timeout_s: float = 1.0
    prefer: tuple[str, ...] = ("mmwave", "wifi", "cellular")
    pipeline: int = 6
    """Chunk queries in flight beyond the one asked for (``transport.ZenohTransport``)."""
    deadline_s: float = 30.0
    """A download's limit from its first request (resumed calls included) to its end: a replier that
    trickles cannot hold the CAV (``download.Downloader``; reason ``deadline``)."""
    min_rate_kbps: float = 500.0
    """After ``min_rate_after_s`` of a call, the rate under which it stops (reason ``too_slow``); 0: off.
    A shipped bundle (2.49 MB) crosses the slowest link (cellular, 20 Mbit/s) at ~40x this, in ~1 s."""
    min_rate_after_s: float = 3.0
    timestamp_expiry_s: float = 3600.0
    """TUF timestamp and snapshot expiry after staging (s): short; longer than a run."""
    targets_expiry_s: float = 7 * 86400.0
    """TUF targets expiry after staging (s); root: a year."""
    state_dir: str | None = None
    """A folder that outlives runs for each CAV's trusted TUF metadata and installed versions
    (``<state_dir>/<cav>``); None: ``RUN/cav-state/<cav>`` (versions go forward within the run)."""


@dataclass(frozen=True)
class DriveSpec:
    """How the world measures the closed-loop pass (ground truth; ``testbed.rl.env.PassMeter``)."""

    max_pass_s: float = 60.0
    """A pass longer than this ends as timed out (the fast mode's ``max_episode_s``)."""
    max_approach_s: float = 60.0
    """No pass began this long after the CAV departed: the run records that it never arrived."""
    end_after_pass_s: float | None = None
    """End the run this long after every closed-loop pass is over (None: run for ``duration_s``)."""
    range_reference: str = "centre"
    """Centre of the 15 m local driving range, for the world's pass and the CAV's mode switch alike
    (``testbed.rl.env.range_centre``): ``centre`` the junction centre (the paper's range "covers the
    entire intersection"), ``rsu`` the RSU (the setting before 2026-12-21)."""


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    at_s: float
    """Seconds after the world starts real time."""
    node: str | None = None
    cav: str | None = None
    link: str | None = None
    duration_s: float | None = None
    after_bytes: int | None = None
    """Outage only: start once the link has delivered this many bytes down (mid-download), not at at_s."""


@dataclass(frozen=True)
class LimitsSpec:
    """The scenario's ``security.limits``: what the RSU's capacity probe and agents queryable take
    from any one client and from all of them (``testbed.nodes.limits``); a request past them gets
    an error reply at once and an ``rsu_refused`` row."""

    probe_concurrent: int = 1
    """Capacity probes running at once, all clients together."""
    probe_per_client: int = 1
    """Capacity probes running at once for one client (the probe's ``cav=``)."""
    probe_max_s: float = 1.0
    """A probe's ``seconds`` is cut to this (0: the RSU refuses every probe); default ``cp.probe_seconds``."""
    probe_max_mbps: float = 60.0
    """A probe's ``mbps`` is cut to this; default ``cp.probe_mbps``."""
    probe_duty: float = 0.1
    """Probe seconds refilled per second, all clients together: the share of time probes may run
    after the first (a token bucket of ``probe_max_s``)."""
    queries_concurrent: int = 32
    """Agent queries being answered at once, all clients together."""
    queries_per_client: int = 16
    """Agent queries being answered at once for one client (its ``cav=``, else its source id, else
    one anonymous client)."""
    queries_per_s: float = 2000.0
    """Agent queries admitted per second, all clients together (2,000 chunks of 256 KiB: 4 Gbit/s)."""
    queries_burst: int = 400
    """Agent queries admitted at once after a quiet spell (the bucket's size)."""


@dataclass(frozen=True)
class Scenario:
    name: str
    source: str
    description: str = ""
    seed: int = 1
    duration_s: float = 30.0
    warmup_s: float = 20.0
    rsus: tuple[RsuSpec, ...] = ()
    cavs: tuple[CavSpec, ...] = ()
    links: LinkChoice = field(default_factory=LinkChoice)
    cp: CpSpec = field(default_factory=CpSpec)
    download: DownloadSpec = field(default_factory=DownloadSpec)
    drive: DriveSpec = field(default_factory=DriveSpec)
    faults: tuple[FaultSpec, ...] = ()
    operator_key: str | None = None
    """The operator's Ed25519 private key: it signs the TUF metadata of the agent stores, every role
    (``testbed.bundles.tuf_repo``); None: a fresh key per run, made in memory (only its public half is
    written, ``RUN/keys/operator.pub``)."""
    trust_key: str | None = None
    """Public key the CAVs pin: the trusted TUF root must be signed by it; None: the operator key's
    (a test of refusal names another)."""
    agents: str = "tuf"
    """``security.agents``: how agents are distributed; ``tuf`` (python-tuf metadata, the only one)."""
    bus: str = "closed"
    """``security.bus``: closed (mutual TLS, passwords and access control per role: a run's endpoints
    take only its own nodes, each in its role; testbed.nodes.bus) or open (plain transport, for a
    side-by-side measurement)."""
    cavs_per_process: int = 1
    isolation: str = "relays"
    """How the nodes are kept apart: relays (socket relays on one loopback, no root) or netns (a
    network namespace per node, each radio a TUN interface behind its link; root:
    testbed.nodes.isolation). ``ldt run --isolation`` overrides it."""
    hosts: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """``hosts``: host name -> the nodes on it (``world-<rsu>``, ``links``, ``cloud``, RSU ids, CAV ids; a
    node not named is on the first host): each host a network namespace with a zenoh router, the routers
    on a backbone (testbed.nodes.hosts). {}: one host, as before. Needs isolation netns."""
    limits: LimitsSpec = field(default_factory=LimitsSpec)
    raw: dict = field(default_factory=dict, repr=False)

    def rsu(self, rsu_id: str) -> RsuSpec:
        for r in self.rsus:
            if r.id == rsu_id:
                return r
        raise KeyError(rsu_id)


def load_scenario(name_or_path: str | Path | None = None) -> Scenario:
    """A scenario by name (``default``) or path, validated."""
    path = resolve_profile(name_or_path or DEFAULT_SCENARIO, "scenarios", "scenario")
    return parse_scenario(read_yaml(path), source=str(path))


def _ident(r: Reader, key: str, default: str | None = None) -> str:
    value = r.text(key, default or "", required=default is None)
    if not value.replace("-", "").replace("_", "").isalnum() or len(value) > 32:
        r.fail(key, f"{value!r}: use letters, digits, '-' and '_' (at most 32)")
    return value


def _agent_intersection(r: Reader) -> str | None:
    """``cavs[].agent_intersection``: an intersection's id (``intersection-1``, or ``1``), and only
    beside a named agent: the RSU's own choice (``auto``) is always for the CAV's own intersection."""
    if not r.has("agent_intersection") or r.raw("agent_intersection") is None:
        return None
    raw = r.raw("agent_intersection")
    number = isinstance(raw, int) and not isinstance(raw, bool)
    value = normalize_intersection(raw if number else _ident(r, "agent_intersection"))
    if r.text("agent", "auto") in ("auto", "none"):
        r.fail("agent_intersection", "applies to an agent named by its bundle (agent: intersection-1-right)")
    return value


def _optional_text(r: Reader, key: str) -> str | None:
    if not r.has(key) or r.raw(key) is None:
        return None
    return r.text(key, required=True)


def _rsu_twin(rr: Reader) -> tuple[int | str, str | None]:
    """An RSU's twin: ``intersection: N`` (shipped), or ``twin: DIR`` (a twin folder; relative paths are the
    scenario file's folder's), or both naming the same shipped twin. Returns (intersection, twin folder):
    a shipped twin folder given as ``twin`` is its number, so it plans as ``intersection: N`` does."""
    from testbed.twin.folder import TWIN_PROFILE, check_twin_folder, shipped_twin_folder
    from testbed.twin.traffic import load_twin_profile

    number = rr.integer("intersection", 1, minimum=1, maximum=2) if rr.has("intersection") or not rr.has("twin") \
        else None
    if not rr.has("twin"):
        return number, None
    raw = rr.text("twin", required=True)
    folder = Path(raw).expanduser()
    if not folder.is_absolute():
        here = Path(rr.source)
        folder = (here.parent if here.is_file() else Path.cwd()) / folder
    try:
        folder = check_twin_folder(folder).resolve()
        load_twin_profile(folder)  # a broken profile is refused here, naming its own file and key
    except UserError as exc:
        rr.fail("twin", f"{raw!r}: {exc}")
    shipped = next((n for n in (1, 2) if shipped_twin_folder(n).resolve() == folder), None)
    if number is not None and shipped != number:
        rr.fail("twin", f"{raw!r} is not intersection {number}'s folder: give intersection or twin, not both")
    if shipped is not None:
        return shipped, None
    return str(folder / TWIN_PROFILE), str(folder)


def _twin_routes(rsu: RsuSpec) -> dict[str, tuple[str, str]] | None:
    """The routes of an RSU's twin, key -> (approach, movement), from its folder's ``discovered.yaml``
    (the shipped folders have one too); None when the folder has none (nothing to check against)."""
    from testbed.twin.folder import DISCOVERED, shipped_twin_folder

    folder = Path(rsu.twin) if rsu.twin is not None else shipped_twin_folder(int(rsu.intersection))
    if not (folder / DISCOVERED).is_file():
        return None
    found = read_yaml(folder / DISCOVERED) or {}
    return {str(m["key"]): (str(m["approach"]), str(m["movement"])) for m in found.get("movements") or ()
            if isinstance(m, dict) and {"key", "approach", "movement"} <= set(m)}


def _cav_route(cr: Reader, rsu: RsuSpec) -> tuple[str, str | None]:
    """A CAV's (direction, approach): ``route: APPROACH-MOVEMENT``, or ``direction`` and ``approach``, checked
    against the twin's routes. At a twin of one's own a missing approach is its first approach (by edge
    id) with that movement, so the plan names the route the CAV drives and the agent it needs."""
    routes = _twin_routes(rsu)
    if cr.has("route"):
        if cr.has("direction") or cr.has("approach"):
            cr.fail("route", "names the approach and movement: give route, or direction and approach, not both")
        key = cr.text("route", required=True)
        approach, _, movement = key.rpartition("-")
        if routes is not None and key not in routes:
            cr.fail("route", f"{key!r} is not a route of {rsu.twin_label}; allowed: {', '.join(sorted(routes))}")
        if movement not in DIRECTIONS or not approach:
            cr.fail("route", f"{key!r}: expected APPROACH-MOVEMENT, the movement one of {', '.join(DIRECTIONS)}")
        return movement, approach
    direction = cr.choice("direction", "right", DIRECTIONS)
    approach = _optional_text(cr, "approach")
    if routes is None:
        return direction, approach
    mine = sorted(a for a, m in routes.values() if m == direction)
    if approach is not None and approach not in mine:
        cr.fail("approach", f"{approach!r}: {rsu.twin_label} has no {direction} route from it; allowed: "
                            f"{', '.join(mine) or 'none'}")
    if not mine:
        cr.fail("direction", f"{rsu.twin_label} has no {direction} route")
    if approach is None and rsu.twin is not None:
        approach = mine[0]
    return direction, approach


def parse_scenario(data: Any, source: str = "<memory>") -> Scenario:
    r = Reader(source, "", data)
    name = r.text("name", required=True)
    description = r.text("description", "")
    seed = r.integer("seed", 1, minimum=0, maximum=2**31 - 1)
    duration = r.number("duration_s", 30.0, minimum=1.0, maximum=3600.0)
    warmup = r.number("warmup_s", 20.0, minimum=0.0, maximum=3600.0)
    per_process = r.integer("cavs_per_process", 1, minimum=1, maximum=64)
    isolation = r.choice("isolation", "relays", ("relays", "netns"))

    links = LinkChoice()
    if r.has("links"):
        lr = r.sub("links")
        links = LinkChoice(**{role: lr.text(role, getattr(links, role)) for role in (*LINK_ROLES, "realtime")})
        lr.finish((*LINK_ROLES, "realtime"))
        try:
            load_realtime(links.realtime)
        except UserError as exc:
            lr.fail("realtime", str(exc))
        for role in LINK_ROLES:
            try:
                load_profile(links.of(role))
            except ProfileError as exc:
                raise ProfileError(source, f"links.{role}", f"link profile {links.of(role)!r}: {exc}") from None

    rsus: list[RsuSpec] = []
    if not r.has("rsus") or not isinstance(r.raw("rsus"), list) or not r.raw("rsus"):
        r.fail("rsus", "is required: a list of at least one RSU (id, intersection)")
    for i, item in enumerate(r.raw("rsus")):
        rr = Reader(source, f"rsus[{i}]", item)
        intersection, twin = _rsu_twin(rr)
        spec = RsuSpec(
            id=_ident(rr, "id"),
            intersection=intersection,
            twin=twin,
            density=rr.choice("density", "middle", DENSITIES),
            agents=rr.text("agents", "agents"),
            world_seed=rr.integer("world_seed", None, minimum=0, maximum=2**31 - 1),
            traffic=rr.choice("traffic", "reactive", TRAFFIC_MODES),
            traffic_log=rr.text("traffic_log", "") or None,
        )
        rr.finish(("id", "intersection", "twin", "density", "agents", "world_seed", "traffic", "traffic_log"))
        if spec.traffic_log is not None:
            if spec.traffic != "replay":
                rr.fail("traffic_log", "is a replayed log: only with traffic: replay")
            if not Path(spec.traffic_log).expanduser().is_file():
                rr.fail("traffic_log", f"{spec.traffic_log!r}: no such file")
        if any(s.id == spec.id for s in rsus):
            rr.fail("id", f"{spec.id!r} is used twice")
        if any(s.intersection == spec.intersection for s in rsus):
            rr.fail("twin" if spec.twin is not None else "intersection",
                    f"{spec.twin_label} has an RSU already (one RSU per twin)")
        rsus.append(spec)

    cavs: list[CavSpec] = []
    if not r.has("cavs") or not isinstance(r.raw("cavs"), list) or not r.raw("cavs"):
        r.fail("cavs", "is required: a list of at least one CAV (id, rsu)")
    for i, item in enumerate(r.raw("cavs")):
        cr = Reader(source, f"cavs[{i}]", item)
        base = _ident(cr, "id")
        rsu = cr.text("rsu", rsus[0].id)
        if rsu not in {s.id for s in rsus}:
            cr.fail("rsu", f"{rsu!r} is not one of the RSUs: {', '.join(s.id for s in rsus)}")
        count = cr.integer("count", 1, minimum=1, maximum=100)
        spacing = cr.number("spacing_s", 0.0, minimum=0.0, maximum=600.0)
        direction, approach = _cav_route(cr, next(s for s in rsus if s.id == rsu))
        common = dict(
            rsu=rsu,
            direction=direction,
            approach=approach,
            start_before_m=cr.number("start_before_m", 50.0, minimum=0.0, maximum=500.0),
            speed_kmh=cr.number("speed_kmh", 20.0, minimum=1.0, maximum=130.0),
            time_of_day=_optional_text(cr, "time_of_day"),
            weather=_optional_text(cr, "weather"),
            drive=cr.choice("drive", "scripted", ("scripted", "closed")),
            agent=_ident(cr, "agent", "auto"),
            agent_intersection=_agent_intersection(cr),
        )
        closed_only = {}
        if cr.has("episode") and cr.raw("episode") is not None:
            closed_only["episode"] = cr.integer("episode", 0, minimum=0, maximum=100_000)
        if cr.has("stopped_car_m") and cr.raw("stopped_car_m") is not None:
            closed_only["stopped_car_m"] = cr.number("stopped_car_m", 20.0, minimum=6.0, maximum=500.0)
        if cr.has("start_before_range_m") and cr.raw("start_before_range_m") is not None:
            closed_only["start_before_range_m"] = cr.number("start_before_range_m", 20.0, minimum=0.0, maximum=500.0)
        if closed_only and common["drive"] != "closed":
            cr.fail(next(iter(closed_only)), "applies to a closed-loop CAV only (drive: closed)")
        common |= closed_only
        if common["drive"] == "closed" and (count > 1 or any(c.drive == "closed" and c.rsu == rsu for c in cavs)):
            cr.fail("drive", "one closed-loop CAV per twin (SUMO's ego): the others must be scripted")
        depart = cr.number("depart_s", 1.0, minimum=0.0, maximum=3600.0)
        cr.finish(("id", "rsu", "count", "spacing_s", "direction", "approach", "route", "start_before_m", "speed_kmh",
                   "time_of_day", "weather", "depart_s", "drive", "agent", "agent_intersection", "episode",
                   "stopped_car_m",
                   "start_before_range_m"))
        for k in range(count):
            cid = base if count == 1 else f"{base}-{k + 1}"
            if any(c.id == cid for c in cavs):
                cr.fail("id", f"{cid!r} is used twice")
            cavs.append(CavSpec(id=cid, depart_s=depart + k * spacing, **common))

    cp = CpSpec()
    if r.has("cp"):
        pr = r.sub("cp")
        cp = CpSpec(
            mode=pr.choice("mode", cp.mode, ("objects", "raw")),
            raw_points=_raw_points(pr, cp.raw_points),
            max_age_s=pr.number("max_age_s", cp.max_age_s, minimum=0.0, min_exclusive=True, maximum=10.0),
            probe_seconds=pr.number("probe_seconds", cp.probe_seconds, minimum=0.0, maximum=30.0),
            probe_mbps=pr.number("probe_mbps", cp.probe_mbps, minimum=0.0, min_exclusive=True, maximum=10_000.0),
            direct_mirror=_bool(pr, "direct_mirror", cp.direct_mirror),
            skew_ms=pr.number("skew_ms", cp.skew_ms, minimum=0.0, maximum=1000.0),
            accept_age_s=pr.number("accept_age_s", cp.accept_age_s, minimum=0.0, min_exclusive=True, maximum=60.0),
            replay_window=pr.integer("replay_window", cp.replay_window, minimum=1, maximum=4096),
            plausibility_margin_m=pr.number("plausibility_margin_m", cp.plausibility_margin_m, minimum=0.0,
                                            maximum=1000.0),
            encoding=pr.choice("encoding", cp.encoding, CP_ENCODINGS),
        )
        if cp.accept_age_s < cp.max_age_s:
            pr.fail("accept_age_s", f"{cp.accept_age_s:g} s is shorter than max_age_s {cp.max_age_s:g} s: CP fresh "
                                    "enough to drive with would be refused")
        raw_mode = cp.mode == "raw"
        if raw_mode and cp.encoding != "compact":
            pr.fail("encoding", f"{cp.encoding}: raw point-cloud frames have only the compact encoding")
        if pr.has("rate_mbps") and not raw_mode:
            pr.fail("rate_mbps", "sizes raw point-cloud frames: it needs mode: raw (object lists are as large as "
                                 "the scene they describe)")
        lowlatency = _bool(pr, "lowlatency", not raw_mode)
        if lowlatency and raw_mode:
            pr.fail("lowlatency", f"raw point-cloud frames are larger than the {LOWLATENCY_MAX_BYTES:,} B zenoh's "
                                  "low-latency transport carries; leave it out or set it to false with mode: raw")
        cp = dataclasses.replace(cp, lowlatency=lowlatency)
        pr.finish(("mode", "raw_points", "rate_mbps", "max_age_s", "probe_seconds", "probe_mbps", "direct_mirror",
                   "lowlatency", "skew_ms", "accept_age_s", "replay_window", "plausibility_margin_m", "encoding"))

    dl = DownloadSpec()
    if r.has("download"):
        dr = r.sub("download")
        prefer = dl.prefer
        if dr.has("prefer"):
            raw = dr.raw("prefer")
            allowed = ("mmwave", "wifi", "cellular")
            if not isinstance(raw, list) or not raw or any(p not in allowed for p in raw) or len(set(raw)) != len(raw):
                dr.fail("prefer", f"expected a list of distinct radios from {allowed}, got {raw!r}")
            prefer = tuple(raw)
        dl = DownloadSpec(
            transport=dr.choice("transport", dl.transport, TRANSPORTS),
            chunk_kib=dr.integer("chunk_kib", dl.chunk_kib, minimum=4, maximum=16384),
            chunk_timeout_s=dr.number("chunk_timeout_s", dl.chunk_timeout_s, minimum=0.01, maximum=60.0),
            prefer=prefer,
            pipeline=dr.integer("pipeline", dl.pipeline, minimum=0, maximum=64),
            deadline_s=dr.number("deadline_s", dl.deadline_s, minimum=0.1, maximum=3600.0),
            min_rate_kbps=dr.number("min_rate_kbps", dl.min_rate_kbps, minimum=0.0, maximum=1e7),
            min_rate_after_s=dr.number("min_rate_after_s", dl.min_rate_after_s, minimum=0.0, maximum=3600.0),
            timestamp_expiry_s=dr.number("timestamp_expiry_s", dl.timestamp_expiry_s, minimum=1.0,
                                         maximum=366 * 86400.0),
            targets_expiry_s=dr.number("targets_expiry_s", dl.targets_expiry_s, minimum=1.0,
                                       maximum=10 * 366 * 86400.0),
            state_dir=_optional_text(dr, "state_dir"),
        )
        dr.finish(("transport", "chunk_kib", "chunk_timeout_s", "prefer", "pipeline", "deadline_s", "min_rate_kbps",
                   "min_rate_after_s", "timestamp_expiry_s", "targets_expiry_s", "state_dir"))

    drive = DriveSpec()
    if r.has("drive"):
        vr = r.sub("drive")
        end = None
        if vr.has("end_after_pass_s") and vr.raw("end_after_pass_s") is not None:
            end = vr.number("end_after_pass_s", 1.0, minimum=0.0, maximum=600.0)
        drive = DriveSpec(
            max_pass_s=vr.number("max_pass_s", drive.max_pass_s, minimum=1.0, maximum=3600.0),
            max_approach_s=vr.number("max_approach_s", drive.max_approach_s, minimum=1.0, maximum=3600.0),
            end_after_pass_s=end,
            range_reference=vr.choice("range_reference", drive.range_reference, ("centre", "rsu")))
        vr.finish(("max_pass_s", "max_approach_s", "end_after_pass_s", "range_reference"))

    faults: list[FaultSpec] = []
    if r.has("faults"):
        raw = r.raw("faults")
        if raw is not None and not isinstance(raw, list):
            r.fail("faults", f"expected a list, got {kind(raw)}")
        names = {s.id for s in rsus} | {c.id for c in cavs} | {"cloud"} | {f"world-{s.id}" for s in rsus}
        for i, item in enumerate(raw or []):
            fr = Reader(source, f"faults[{i}]", item)
            fk = fr.choice("kind", "outage", FAULT_KINDS)
            after = fr.integer("after_bytes", -1, minimum=0, maximum=2**40) if fk == "outage" else -1
            at = fr.number("at_s", 0.0 if after >= 0 else None, minimum=0.0, maximum=3600.0,
                           required=after < 0)
            if fk in ("kill", "stall"):
                node = fr.text("node", required=True)
                if node not in names:
                    fr.fail("node", f"{node!r} is not a node of this scenario: {', '.join(sorted(names))}")
                dur = fr.number("duration_s", 0.5, minimum=0.0, min_exclusive=True, maximum=60.0) \
                    if fk == "stall" else None
                faults.append(FaultSpec(kind=fk, at_s=at, node=node, duration_s=dur))
                fr.finish(("kind", "at_s", "node") + (("duration_s",) if fk == "stall" else ()))
            else:
                cav = fr.text("cav", required=True)
                if cav not in {c.id for c in cavs}:
                    fr.fail("cav", f"{cav!r} is not a CAV of this scenario")
                link = fr.text("link", "mmwave")
                radios = link.split("+")
                if not radios or any(x not in ("wifi", "mmwave", "cellular") for x in radios) or \
                        len(set(radios)) != len(radios):
                    fr.fail("link", f"{link!r}: one of wifi, mmwave, cellular, or several joined by '+' "
                                    "(mmwave+wifi: both at once; after_bytes counts on the first)")
                dur = fr.number("duration_s", 1.0, minimum=0.0, min_exclusive=True, maximum=3600.0)
                faults.append(FaultSpec(kind=fk, at_s=at, cav=cav, link=link, duration_s=dur,
                                        after_bytes=after if after >= 0 else None))
                fr.finish(("kind", "at_s", "cav", "link", "duration_s", "after_bytes"))

    key = trust = None
    limits = LimitsSpec(probe_max_s=cp.probe_seconds, probe_max_mbps=cp.probe_mbps)
    bus_mode = "closed"
    if r.has("security"):
        sr = r.sub("security")
        key = _optional_text(sr, "operator_key")
        trust = _optional_text(sr, "trust_key")
        sr.choice("agents", "tuf", ("tuf",))
        bus_mode = sr.choice("bus", "closed", ("closed", "open"))
        cp = dataclasses.replace(cp, auth=sr.choice("cp", cp.auth, ("signed", "plain")))
        if sr.has("limits"):
            limits = _limits(sr.sub("limits"), limits, cp)
        sr.finish(("operator_key", "trust_key", "bus", "limits", "cp", "agents"))

    hosts = _hosts(r, rsus, cavs) if r.has("hosts") else {}
    if hosts and isolation != "netns":
        if r.has("isolation"):
            r.fail("hosts", "each host is a network namespace: needs isolation: netns")
        isolation = "netns"
    r.finish(("name", "description", "seed", "duration_s", "warmup_s", "cavs_per_process", "isolation", "links",
              "rsus", "cavs", "hosts",
              "cp", "download", "drive", "faults", "security"))
    return Scenario(name=name, source=source, description=description, seed=seed, duration_s=duration,
                    warmup_s=warmup, rsus=tuple(rsus), cavs=tuple(cavs), links=links, cp=cp, download=dl, drive=drive,
                    faults=tuple(faults), operator_key=key, trust_key=trust, cavs_per_process=per_process,
                    limits=limits, bus=bus_mode, isolation=isolation, hosts=hosts,
                    raw=data if isinstance(data, dict) else {})


def _hosts(r: Reader, rsus: list, cavs: list) -> dict[str, tuple[str, ...]]:
    """``hosts``: {name: [node, ...]}: names of lowercase letters and digits (at most 8), every node a
    node of this scenario, none named twice."""
    raw = r.raw("hosts")
    if not isinstance(raw, dict) or not raw:
        r.fail("hosts", "a mapping of host name -> list of nodes, e.g. {a: [world-rsu-1, rsu-1], b: [cav-1]}")
    known = {"links", "cloud", *(x.id for x in rsus), *(f"world-{x.id}" for x in rsus), *(c.id for c in cavs)}
    out: dict[str, tuple[str, ...]] = {}
    seen: dict[str, str] = {}
    hr = r.sub("hosts")
    for name, nodes in raw.items():
        if not isinstance(name, str) or not 0 < len(name) <= 8 or \
                not all(ch in "abcdefghijklmnopqrstuvwxyz0123456789" for ch in name):
            hr.fail(str(name), "a host name is lowercase letters and digits, at most 8")
        if nodes is None:
            nodes = []
        if not isinstance(nodes, list) or not all(isinstance(n, str) for n in nodes):
            hr.fail(name, "a list of node names")
        for n in nodes:
            if n not in known:
                hr.fail(name, f"{n!r} is not a node of this scenario (world-<rsu>, links, cloud, an RSU id or a "
                              "CAV id, as count names them: <id>-1..<id>-N)")
            if n in seen:
                hr.fail(name, f"{n!r} is on host {seen[n]!r} already")
            seen[n] = name
        out[name] = tuple(nodes)
    if len(out) > 16:
        r.fail("hosts", f"{len(out)} hosts; at most 16")
    return out


def _raw_points(pr: Reader, default: int) -> int:
    """``raw_points``, or the points ``rate_mbps`` asks for (one of the two)."""
    if pr.has("rate_mbps"):
        if pr.has("raw_points"):
            pr.fail("rate_mbps", "give raw_points or rate_mbps, not both (rate_mbps sizes the frames)")
        # at most 1000 Mbit/s: 781,246 points a frame, within raw_points' 1,000,000
        return raw_points_for_rate(pr.number("rate_mbps", 25.0, minimum=0.0, min_exclusive=True, maximum=1000.0))
    return pr.integer("raw_points", default, minimum=1, maximum=1_000_000)


def _limits(lr: Reader, base: LimitsSpec, cp: CpSpec) -> LimitsSpec:
    """``security.limits``; ``base`` holds the defaults (the probe's caps: the scenario's own probe)."""
    spec = LimitsSpec(
        probe_concurrent=lr.integer("probe_concurrent", base.probe_concurrent, minimum=1, maximum=64),
        probe_per_client=lr.integer("probe_per_client", base.probe_per_client, minimum=1, maximum=64),
        probe_max_s=lr.number("probe_max_s", base.probe_max_s, minimum=0.0, maximum=30.0),
        probe_max_mbps=lr.number("probe_max_mbps", base.probe_max_mbps, minimum=0.0, min_exclusive=True,
                                 maximum=10_000.0),
        probe_duty=lr.number("probe_duty", base.probe_duty, minimum=0.0, maximum=1.0),
        queries_concurrent=lr.integer("queries_concurrent", base.queries_concurrent, minimum=1, maximum=1024),
        queries_per_client=lr.integer("queries_per_client", base.queries_per_client, minimum=1, maximum=1024),
        queries_per_s=lr.number("queries_per_s", base.queries_per_s, minimum=0.0, min_exclusive=True,
                                maximum=1_000_000.0),
        queries_burst=lr.integer("queries_burst", base.queries_burst, minimum=1, maximum=1_000_000),
    )
    lr.finish(tuple(f.name for f in dataclasses.fields(LimitsSpec)))
    if spec.probe_per_client > spec.probe_concurrent:
        lr.fail("probe_per_client", f"{spec.probe_per_client} is above probe_concurrent {spec.probe_concurrent}")
    if spec.queries_per_client > spec.queries_concurrent:
        lr.fail("queries_per_client", f"{spec.queries_per_client} is above queries_concurrent "
                                      f"{spec.queries_concurrent}")
    if spec.probe_max_s < cp.probe_seconds:
        lr.fail("probe_max_s", f"{spec.probe_max_s:g} is below cp.probe_seconds {cp.probe_seconds:g}: the "
                               "scenario's own probe would be cut short")
    if spec.probe_max_mbps < cp.probe_mbps:
        lr.fail("probe_max_mbps", f"{spec.probe_max_mbps:g} is below cp.probe_mbps {cp.probe_mbps:g}: the "
                                  "scenario's own probe would be slowed")
    return spec


def _bool(r: Reader, key: str, default: bool) -> bool:
    if not r.has(key):
        return default
    value = r.raw(key)
    if not isinstance(value, bool):
        r.fail(key, f"expected true or false, got {kind(value)} {value!r}")
    return value
