"""The run plan: what every node of a run is told, as frozen dataclasses, and RUN/plan.json.

The orchestrator (``testbed.nodes.orchestrator.make_plan``) builds one ``Plan`` per run and
writes it once (``Plan.write``); every node process and every reader of a run folder reads it
back with ``read_plan`` / ``load_plan`` and uses typed attributes (``plan.cavs["cav-1"].wifi_connect``),
never string keys. The JSON is exactly the dataclasses: ``Plan.from_json(plan.to_json()) == plan``.

A link carries its **resolved** profile (``ResolvedProfile``): the profile file's mapping as the
YAML gave it, the name or path the scenario used, the file it was read from, the sha256 of
that file's bytes and of every capacity trace it names. So a run folder says which link it ran,
and no node loads a profile by name: ``LinkPlan.link_profile()`` rebuilds the ``LinkProfile``
from the stored mapping with ``testbed.net.profile.parse_profile`` (validation stays there).

A plan.json that is not this version's, or is malformed (a missing or unknown key, a wrong
type, a CAV of an RSU that is not planned), is a ``PlanError``: one line naming the file and
the key. The plan is machine-written, so every key is required; there are no defaults to
drift from the writer's.

This module sits below ``nodes``, ``kpi`` and ``drive``: it imports ``testbed.net``,
``testbed.config`` and ``testbed.errors`` only.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import hashlib
import json
import os
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from testbed.config import read_yaml
from testbed.errors import ProfileError, UserError
from testbed.net.profile import LinkProfile, parse_profile, resolve_profile_path
from testbed.net.realtime import RealtimeConfig

__all__ = [
    "PLAN_VERSION", "PLAN_FILE", "PlanError", "TraceFile", "ResolvedProfile", "resolve_link_profile", "TwinPlan",
    "twin_plan",
    "TunPlan", "HostPlan", "LinkPlan", "CpPlan", "DownloadPlan", "DrivePlan", "FaultPlan", "RsuPlan", "CavPlan",
    "BusPlan", "Plan",
    "read_plan", "load_plan",
]

#: bumped whenever a field is added, removed or changes meaning; a plan of another version is refused
PLAN_VERSION = 4
PLAN_FILE = "plan.json"


class PlanError(UserError):
    """plan.json is missing, of another version, or malformed: the message names the file and key."""

    def __init__(self, source: str, key_path: str, message: str) -> None:
        self.source, self.key_path, self.detail = source, key_path, message
        super().__init__(f"{source}: {key_path}: {message}" if key_path else f"{source}: {message}")


# ----------------------------------------------------------------------------- resolved link profiles


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@dataclass(frozen=True)
class TraceFile:
    """A capacity trace a profile names, as it was when the run was planned."""

    path: str
    """Absolute path of the trace file."""
    sha256: str


@dataclass(frozen=True)
class ResolvedProfile:
    """One link profile as the run used it: its content, where it came from, and its hashes."""

    ref: str
    """What the scenario named: a profile name (``wifi-5ghz``) or a path."""
    name: str
    """The profile's own ``name:``."""
    source: str
    """The file it was read from (absolute); trace paths in ``content`` are relative to its folder."""
    sha256: str
    """sha256 of the profile file's bytes at planning time."""
    content: Mapping[str, Any]
    """The profile's mapping exactly as the YAML gave it."""
    traces: tuple[TraceFile, ...] = ()

    def build(self, where: str = "") -> LinkProfile:
        """The ``LinkProfile`` this content describes, validated by ``parse_profile``.

        ``where`` names the plan and key in errors (``RUN/plan.json: links[2].profile.content``).
        A trace that is gone or changed since planning is refused: the link would not be the
        one the plan says."""
        where = where or f"{self.source} (as planned)"
        for t in self.traces:
            p = Path(t.path)
            if not p.is_file():
                raise PlanError(where, "traces", f"trace file {t.path} no longer exists")
            if _sha256(p) != t.sha256:
                raise PlanError(where, "traces", f"trace file {t.path} changed since the run was planned "
                                                 f"(sha256 {t.sha256[:12]}...)")
        key = (self.sha256, self.source, json.dumps(self.content, sort_keys=True))
        cached = _BUILT.get(key)
        if cached is None:
            cached = parse_profile(_thaw(self.content), source=where, base_dir=Path(self.source).parent)
            _BUILT[key] = cached
        return cached


#: profiles already built in this process, by (sha256, source, content): 60 links share 4 profiles,
#: and a capacity trace is parsed once
_BUILT: dict[tuple[str, str, str], LinkProfile] = {}


def _thaw(value: Any) -> Any:
    """A plain, mutable copy (parse_profile may not be handed the plan's own objects)."""
    if isinstance(value, Mapping):
        return {k: _thaw(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_thaw(v) for v in value]
    return value


def resolve_link_profile(ref: str) -> ResolvedProfile:
    """Find, read, validate and hash the profile ``ref`` (a name or a path): what a plan stores."""
    path = resolve_profile_path(ref).resolve()
    data = read_yaml(path)
    sha = _sha256(path)
    profile = parse_profile(data, source=str(path), base_dir=path.parent)  # validates, loads its traces
    try:
        plain = json.loads(json.dumps(data, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ProfileError(str(path), "", f"holds a value JSON cannot carry into the run's plan: {exc}") from None
    if plain != data:
        raise ProfileError(str(path), "", "holds keys or values that do not survive JSON (non-string keys?)")
    traces = []
    for spec in (profile.down, profile.up):
        trace = spec.rate.trace if spec.rate is not None else None
        if trace is not None and all(t.path != str(Path(trace.path).resolve()) for t in traces):
            tp = Path(trace.path).resolve()
            traces.append(TraceFile(path=str(tp), sha256=_sha256(tp)))
    return ResolvedProfile(ref=str(ref), name=profile.name, source=str(path), sha256=sha, content=plain,
                           traces=tuple(traces))


# ----------------------------------------------------------------------------- the plan


@dataclass(frozen=True)
class TunPlan:
    """``ldt run --isolation netns``: a link as two TUN devices, point to point (``testbed.nodes.isolation``).

    ``inside`` is the connecting side (a CAV's radio, an RSU's backhaul): its up direction's packets
    come out of that device; ``outside`` is the far end, in the server's namespace."""

    inside_ns: str
    """The node (and namespace) of the inside device: a CAV process, or an RSU for a backhaul."""
    outside_ns: str
    """The node of the far end: the CAV's RSU, or the cloud."""
    inside_dev: str
    outside_dev: str
    inside_addr: str
    outside_addr: str
    """Where the inside node's clients connect: the server's address on this link."""


#: where every node of a namespace host reaches its own host's router (the same address on each host's
#: LAN, a /32 on the router's namespace: ``testbed.nodes.hosts``); certificates and endpoints name it
ROUTER_ADDR = "10.201.255.254"


@dataclass(frozen=True)
class HostPlan:
    """One namespace "host" of a run spread over hosts (the scenario's ``hosts``; ``testbed.nodes.hosts``)."""

    nodes: tuple[str, ...]
    """The node processes (namespaces) on this host, wired to its LAN."""
    namespace: str
    """The host's own namespace: its LAN's bridge, its zenoh router, its backbone wire."""
    lan: str
    """The host's harness /24 (its nodes' addresses)."""
    router_addr: str
    """The router's address on the LAN (its nodes' gateway to the other hosts)."""
    backbone_addr: str
    listen: tuple[str, ...]
    """The router's listen endpoints: the backbone, and each world's port (its nodes' world bus)."""
    connect: tuple[str, ...]
    """The routers of the hosts before this one, over the backbone."""
    worlds: tuple[str, ...]
    """The worlds on this host, at their LAN address: the router connects to each world's peer."""


@dataclass(frozen=True)
class LinkPlan:
    """One emulated link: its resolved profile, its seed and the relay pairs (listen, target)."""

    name: str
    """``<cav>.wifi``, ``<cav>.mmwave``, ``<cav>.cellular``, ``<rsu>.backhaul``."""
    role: str
    """wifi, mmwave, cellular or backhaul."""
    profile: ResolvedProfile
    seed: int
    udp: tuple[tuple[str, str], ...]
    """(listen, target) ``host:port`` pairs of the UDP relays."""
    tcp: tuple[tuple[str, str], ...]
    follow_cav: str | None = None
    """The CAV whose distance to its RSU the link follows (its range); None: always in range."""
    tun: TunPlan | None = field(default=None, metadata={"absent_ok": True})
    """``--isolation netns``: the link's TUN devices and addresses (its relay pairs then only say which
    server port each flow targets); None: socket relays. A plan.json written before this field reads as None."""

    def link_profile(self, where: str = "") -> LinkProfile:
        return self.profile.build(where or f"plan.json: links.{self.name}.profile.content")

    @property
    def range_m(self) -> float | None:
        """The link's range (the profile's ``range_m``); None: no range, always in range."""
        return self.link_profile().range_m


@dataclass(frozen=True)
class CpPlan:
    """The scenario's ``cp`` block (``testbed.runs.scenario.CpSpec`` field by field)."""

    mode: str
    raw_points: int
    max_age_s: float
    probe_seconds: float
    probe_mbps: float
    direct_mirror: bool
    lowlatency: bool
    skew_ms: float = 10.0
    """The clock skew allowed between an RSU and a CAV (``testbed.nodes.cp_auth``). Since plan version 3."""
    accept_age_s: float = 1.0
    """A CP message generated longer ago than this (+ the skew) is refused as stale."""
    replay_window: int = 64
    """Sequence numbers of the CAV's replay window, per RSU."""
    plausibility_margin_m: float = 10.0
    """How far past its RSU's sensor range a CP object may lie."""
    auth: str = "signed"
    """``security.cp``: signed (each message signed by its RSU's certificate) or plain."""
    encoding: str = "compact"
    """``cp.encoding``: compact, ros2 or cpm (the bytes TR 22.886 judges). Since plan version 4."""


@dataclass(frozen=True)
class LimitsPlan:
    """The scenario's ``security.limits`` (``testbed.runs.scenario.LimitsSpec`` field by field, resolved)."""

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
class DownloadPlan:
    """The scenario's ``download`` block (``DownloadSpec``)."""

    transport: str
    chunk_kib: int
    chunk_timeout_s: float
    prefer: tuple[str, ...]
    pipeline: int
    deadline_s: float = 30.0
    min_rate_kbps: float = 500.0
    """0: no minimum rate."""
    min_rate_after_s: float = 3.0
    timestamp_expiry_s: float = 3600.0
    targets_expiry_s: float = 7 * 86400.0
    state_dir: str | None = None
    """Where each CAV keeps its trusted TUF metadata (``<state_dir>/<cav>``); None: ``RUN/cav-state/<cav>``."""


@dataclass(frozen=True)
class DrivePlan:
    """The scenario's ``drive`` block (``DriveSpec``)."""

    max_pass_s: float
    max_approach_s: float
    end_after_pass_s: float | None
    range_reference: str = "centre"
    """``centre`` or ``rsu``: the local range's centre, for the world's pass and the CAV's mode switch"""


@dataclass(frozen=True)
class FaultPlan:
    """One fault of the scenario (``FaultSpec``); times in seconds after the drive starts."""

    kind: str
    at_s: float
    node: str | None
    cav: str | None
    link: str | None
    duration_s: float | None
    after_bytes: int | None


@dataclass(frozen=True)
class TwinPlan:
    """An RSU's own twin folder (a scenario RSU's ``twin: DIR``; ``ldt twin import``), as the run planned it:
    the network the world drives, the profile its traffic, perception and RSU pose come from, and what an
    agent must name to be this twin's. A shipped intersection has none (its number says it all)."""

    folder: str
    """The twin folder (absolute)."""
    profile: str
    """Its profile, ``DIR/twin.yaml`` (absolute): the reference every node passes on (``RsuPlan.intersection``)."""
    profile_sha256: str
    """sha256 of the profile's bytes at planning time: the world refuses a profile changed since."""
    name: str
    """The profile's ``name``: what an agent trained at this twin names as its manifest's ``intersection``."""
    network: str
    """The built SUMO network (``.net.xml``, for ``traffic_side``) the world drives."""
    traffic_side: str
    rsu_xy: tuple[float, float]
    """The RSU's position in the network (m): the origin of the RSU frame of its truth, CP and CAV poses."""
    rsu_height_m: float | None
    """The sensor's height (``perception.occlusion.sensor_height_m``); None: no height test."""
    sensor_range_m: float
    area_radius_m: float
    calibration: str | None
    """``traffic.calibration``: whose calibrated drivers the twin borrows; None: its own."""
    demand: str | None
    """The counts file its demand comes from (``traffic.demand``); None: the profile's densities."""
    routes: tuple[str, ...]
    """Its routes, ``APPROACH-MOVEMENT`` (``discovered.yaml``): what a CAV there may drive."""


def twin_plan(folder: str | Path) -> TwinPlan:
    """The ``TwinPlan`` of the twin folder ``folder``: its profile loaded and validated, its network built
    (cached: the world node finds it built), its routes read from ``discovered.yaml``."""
    from testbed.twin.folder import DISCOVERED, TWIN_PROFILE, check_twin_folder
    from testbed.twin.traffic import load_twin_profile
    from testbed.twin.world import profile_network

    root = check_twin_folder(folder).resolve()
    profile_path = root / TWIN_PROFILE
    profile = load_twin_profile(root)
    discovered = read_yaml(root / DISCOVERED) if (root / DISCOVERED).is_file() else {}
    routes = tuple(str(m["key"]) for m in (discovered or {}).get("movements") or () if isinstance(m, Mapping))
    counts = profile.traffic.counts
    height = getattr(getattr(profile.perception, "occlusion", None), "sensor_height_m", None)
    return TwinPlan(
        folder=str(root), profile=str(profile_path),
        profile_sha256=hashlib.sha256(profile_path.read_bytes()).hexdigest(), name=profile.name,
        network=str(profile_network(profile)), traffic_side=str(profile.traffic_side),
        rsu_xy=(float(profile.rsu.x_m), float(profile.rsu.y_m)),
        rsu_height_m=None if height is None else float(height), sensor_range_m=float(profile.rsu.sensor_range_m),
        area_radius_m=float(profile.rsu.area_radius_m), calibration=profile.traffic.calibration,
        demand=None if counts is None else str(counts.path), routes=routes)


@dataclass(frozen=True)
class RsuPlan:
    id: str
    numeric_id: int
    intersection: int | str
    """The twin this RSU watches, as every node passes it on: a shipped intersection's number, or an
    imported twin's profile path (``twin.profile``)."""
    density: str
    seed: int
    world_listen: str
    world_connect: str
    cp_listen: str
    agents_listen: str
    direct_listen: str
    quic_listen: str | None
    backhaul_connect: str
    store: str
    agents_source: str
    #: reactive (SUMO's drivers) or replay (traffic_log replayed, non-reactive: testbed.twin.replay)
    traffic: str = "reactive"
    #: replay: the object log and its sha256 (checked by the world node before it replays it)
    traffic_log: str | None = None
    traffic_log_sha256: str | None = None
    twin: TwinPlan | None = field(default=None, metadata={"absent_ok": True})
    """The RSU's own twin folder (``TwinPlan``); None: a shipped intersection. A plan.json written before
    this field reads as None."""

    @property
    def twin_id(self) -> int | str:
        """What an agent's manifest names this twin as (``intersection``): the number of a shipped one, the
        profile's name of an imported one (``bundles.store.choose_target`` compares them)."""
        return self.twin.name if self.twin is not None else self.intersection


@dataclass(frozen=True)
class CavPlan:
    id: str
    rsu: str
    intersection: int | str
    """Its RSU's ``intersection`` (a number, or an imported twin's profile path)."""
    direction: str
    approach: str | None
    depart_s: float
    start_before_m: float
    speed_kmh: float
    time_of_day: str | None
    weather: str | None
    drive: str
    agent: str
    episode: int | None
    stopped_car_m: float | None
    start_before_range_m: float | None
    seed: int
    wifi_connect: str
    wifi_tcp_connect: str
    mmwave_connect: str
    cellular_connect: str
    probe: bool
    direct_connect: str | None
    agent_intersection: str | None = field(default=None, metadata={"absent_ok": True})
    """The intersection its named agent must be signed for, when not its RSU's (the scenario's
    ``cavs[].agent_intersection``: the paper's cross-check); None: its RSU's own."""
    range_centre: tuple[float, float] = field(default=(0.0, 0.0), metadata={"absent_ok": True})
    """The centre of its local driving range, RSU frame (m), worked out when the run is planned
    (``testbed.rl.env.range_centre`` of its RSU's twin and ``drive.range_reference``): the CAV's mode
    switch reads it here instead of loading the twin in its own process. (0, 0), the RSU, in a plan
    written before 2026-12-21."""


#: the links every planned CAV has, by role (``<cav>.<role>``)
CAV_LINK_ROLES = ("wifi", "mmwave", "cellular")


@dataclass(frozen=True)
class BusPlan:
    """How the run's zenoh sessions are secured (the scenario's ``security.bus``). Since plan version 3."""

    mode: str = "open"
    """closed: mutual TLS on every TCP endpoint (``tls/``), user/password on every session, access
    control per role (``testbed.nodes.bus``); open: plain ``tcp/`` and ``udp/``, anyone may connect."""
    certs: str | None = None
    """The folder of the run CA's certificate (``ca.pem``) and each node's (``<name>.pem``): public,
    in the run folder (``RUN/keys/bus``); None on an open bus."""


@dataclass(frozen=True)
class Plan:
    """Everything the nodes of one run are told. Written once to RUN/plan.json."""

    run_dir: str
    scenario: str
    seed: int
    duration_s: float
    warmup_s: float
    cloud_listen: str
    trust: str
    """The public key the CAVs pin: the trusted TUF root (``trust_root``) must be signed by it."""
    cp: CpPlan
    download: DownloadPlan
    drive: DrivePlan
    rsus: Mapping[str, RsuPlan]
    cavs: Mapping[str, CavPlan]
    links: tuple[LinkPlan, ...]
    cav_processes: Mapping[str, tuple[str, ...]]
    """cav process id -> the CAVs it hosts."""
    faults: tuple[FaultPlan, ...]
    links_realtime: RealtimeConfig
    """How the links process's relay thread asks to be timed (the scenario's ``links.realtime``, resolved);
    what the kernel granted is in ``RUN/links/counters.json`` (``timing``). Since plan version 2."""
    limits: LimitsPlan = field(default_factory=LimitsPlan)
    """The RSUs' bounds on their probe and agents queryable (``testbed.nodes.limits``)."""
    bus: BusPlan = field(default_factory=BusPlan)
    """The bus's security (``BusPlan``). Since plan version 3."""
    secrets_dir: str | None = None
    """The run's secrets folder (``testbed.nodes.pki.RunSecrets``), outside the run folder: private keys
    and passwords, removed when the run ends; None when no run staged it. Since plan version 3."""
    cp_certs: str | None = None
    """The folder of the CP root's and every RSU's certificate (``RUN/keys/cp``; ``cp.auth: signed``;
    ``testbed.nodes.cp_auth``); the RSUs' keys are in ``secrets_dir``. Since plan version 3."""
    trust_root: str = ""
    """The TUF root metadata the CAVs start from (``RUN/keys/root.json``, written at staging;
    ``testbed.bundles.tuf_repo``)."""
    links_pcap: bool = field(default=False, metadata={"absent_ok": True})
    """Each link also writes the packets it carried to ``RUN/links/<link>.pcap`` (``ldt run --pcap``; the
    packet log is written either way). A plan.json written before this field reads as False."""
    live_world_port: int | None = field(default=None, metadata={"absent_ok": True})
    """``ldt run --live-world PORT``: the SUMO world of the k-th RSU (in the order of ``rsus``) takes a
    TraCI client of the user's own on ``127.0.0.1:PORT+k`` (``testbed.twin.world.SumoWorld(live_port=)``,
    docs/twin.md); None: libsumo, no port. A plan.json written before this field reads as None."""
    isolation: str = field(default="relays", metadata={"absent_ok": True})
    """How the nodes are kept apart: ``relays`` (one loopback, the links as socket relays) or ``netns`` (a
    network namespace per node, the links as TUN pairs: ``testbed.nodes.isolation``). A plan.json
    written before this field reads as relays."""
    namespaces: Mapping[str, str] = field(default_factory=dict, metadata={"absent_ok": True})
    """``netns``: node id -> its address on the harness network (the world bus, the direct mirror); {}
    with the relays."""
    hosts: Mapping[str, HostPlan] = field(default_factory=dict, metadata={"absent_ok": True})
    """``netns`` over namespace hosts (the scenario's ``hosts``): host -> its plan, the first host first;
    {} for one machine as before (every node on the one harness bridge, no router)."""
    plan_version: int = PLAN_VERSION
    source: str = field(default=PLAN_FILE, compare=False, repr=False, metadata={"json": False})
    """The file this plan was read from (error messages name it); not part of the JSON."""

    def link(self, name: str) -> LinkPlan:
        for link in self.links:
            if link.name == name:
                return link
        raise KeyError(f"no link {name!r} in the plan; links: {', '.join(lk.name for lk in self.links)}")

    def cav_link(self, cav_id: str, role: str) -> LinkPlan:
        """The CAV's link of ``role`` (wifi, mmwave, cellular)."""
        return self.link(f"{cav_id}.{role}")

    def link_profile(self, name: str) -> LinkProfile:
        """The live profile of link ``name``, rebuilt from the plan (errors name this plan's file)."""
        link = self.link(name)
        return link.link_profile(f"{self.source}: links[{self.links.index(link)}].profile.content")

    # ---- JSON
    def to_json(self) -> str:
        return json.dumps(_encode(self), indent=1, allow_nan=False)

    @classmethod
    def from_json(cls, text: str, source: str = PLAN_FILE) -> Plan:
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise PlanError(source, "", f"not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise PlanError(source, "", f"expected a JSON object, got {type(data).__name__}")
        version = data.get("plan_version")
        if version != PLAN_VERSION:
            raise PlanError(source, "plan_version", f"{version!r}: this ldt reads plan version {PLAN_VERSION} "
                                                    "(the run was planned by another version of ldt)")
        plan = dataclasses.replace(_decode(cls, data, source, ""), source=source)
        _check(plan, source)
        return plan

    def write(self, run_dir: str | Path) -> Path:
        """RUN/plan.json, whole or not at all (written aside, then renamed): a reader that sees the
        file sees all of it."""
        path = Path(run_dir) / PLAN_FILE
        tmp = path.with_name(PLAN_FILE + ".tmp")
        tmp.write_text(self.to_json() + "\n", encoding="utf-8")
        os.replace(tmp, path)
        return path


def load_plan(path: str | Path) -> Plan:
    """The plan in the file ``path`` (a node's ``--plan``)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PlanError(str(path), "", "does not exist (not a run folder ldt run wrote?)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlanError(str(path), "", f"cannot be read: {exc}") from None
    return Plan.from_json(text, source=str(path))


def read_plan(run_dir: str | Path) -> Plan:
    """The plan of the run folder ``run_dir`` (RUN/plan.json)."""
    return load_plan(Path(run_dir) / PLAN_FILE)


def _check(plan: Plan, source: str) -> None:
    """What the types cannot say: ids match their keys, references point at planned things."""
    for key, rsu in plan.rsus.items():
        if rsu.id != key:
            raise PlanError(source, f"rsus.{key}.id", f"{rsu.id!r} is not its key {key!r}")
        if rsu.twin is not None and rsu.intersection != rsu.twin.profile:
            raise PlanError(source, f"rsus.{key}.intersection", f"{rsu.intersection!r} is not its twin's profile "
                                                                f"{rsu.twin.profile!r}")
        if rsu.twin is None and not isinstance(rsu.intersection, int):
            raise PlanError(source, f"rsus.{key}.intersection", f"{rsu.intersection!r}: a twin by path needs its "
                                                                "twin (TwinPlan)")
    names = [lk.name for lk in plan.links]
    for i, lk in enumerate(plan.links):
        if lk.name in names[:i]:
            raise PlanError(source, f"links[{i}].name", f"{lk.name!r} is planned twice")
        if lk.follow_cav is not None and lk.follow_cav not in plan.cavs:
            raise PlanError(source, f"links[{i}].follow_cav", f"{lk.follow_cav!r} is not a planned CAV")
    for key, cav in plan.cavs.items():
        if cav.id != key:
            raise PlanError(source, f"cavs.{key}.id", f"{cav.id!r} is not its key {key!r}")
        if cav.rsu not in plan.rsus:
            raise PlanError(source, f"cavs.{key}.rsu", f"{cav.rsu!r} is not a planned RSU")
        if cav.intersection != plan.rsus[cav.rsu].intersection:
            raise PlanError(source, f"cavs.{key}.intersection", f"{cav.intersection!r} is not its RSU's "
                                                                f"{plan.rsus[cav.rsu].intersection!r}")
        for role in CAV_LINK_ROLES:
            if f"{key}.{role}" not in names:
                raise PlanError(source, "links", f"CAV {key!r} has no {role} link ({key}.{role})")
    for pid, ids in plan.cav_processes.items():
        for cid in ids:
            if cid not in plan.cavs:
                raise PlanError(source, f"cav_processes.{pid}", f"{cid!r} is not a planned CAV")


# ----------------------------------------------------------------------------- typed JSON, field by field


def _encode(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _encode(getattr(value, f.name)) for f in _json_fields(type(value))}
    if isinstance(value, Mapping):
        return {str(k): _encode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_encode(v) for v in value]
    return value


def _json_fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.metadata.get("json", True)]


def _kind(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", int: "an integer",
            float: "a number", type(None): "null"}.get(type(value), type(value).__name__)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _decode(tp: Any, value: Any, source: str, path: str) -> Any:
    """``value`` (parsed JSON) as type ``tp``, or a PlanError naming ``source`` and ``path``."""
    def fail(what: str) -> typing.NoReturn:
        raise PlanError(source, path, what)

    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if value is None:
            fail(f"expected {' or '.join(a.__name__ if isinstance(a, type) else str(a) for a in inner)}, got null")
        if len(inner) > 1:  # int | str: the first type the value is one of (a bool is neither)
            for option in inner:
                try:
                    return _decode(option, value, source, path)
                except PlanError:
                    continue
            fail(f"expected {' or '.join(a.__name__ if isinstance(a, type) else str(a) for a in inner)}, got "
                 f"{_kind(value)} {value!r}")
        return _decode(inner[0], value, source, path)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            fail(f"expected an object, got {_kind(value)}")
        hints = typing.get_type_hints(tp)
        fields = _json_fields(tp)
        names = [f.name for f in fields]
        for key in value:
            if key not in names:
                raise PlanError(source, _join(path, str(key)), f"unknown key; allowed here: {', '.join(names)}")
        out = {}
        for f in fields:
            if f.name not in value:
                if f.metadata.get("absent_ok"):  # a field added within a plan version: its default
                    continue
                raise PlanError(source, _join(path, f.name), "is missing")
            out[f.name] = _decode(hints[f.name], value[f.name], source, _join(path, f.name))
        return tp(**out)
    if origin in (collections.abc.Mapping, dict) or tp is dict:
        if not isinstance(value, dict):
            fail(f"expected an object, got {_kind(value)}")
        args = typing.get_args(tp)
        vt = args[1] if args else Any
        return {k: _decode(vt, v, source, _join(path, k)) for k, v in value.items()}
    if origin is tuple:
        if not isinstance(value, list):
            fail(f"expected a list, got {_kind(value)}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_decode(args[0], v, source, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            fail(f"expected a list of {len(args)}, got {len(value)}")
        return tuple(_decode(a, v, source, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        if not isinstance(value, bool):
            fail(f"expected true or false, got {_kind(value)} {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail(f"expected an integer, got {_kind(value)} {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail(f"expected a number, got {_kind(value)} {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            fail(f"expected a string, got {_kind(value)} {value!r}")
        return value
    fail(f"cannot read a value of {tp}")  # a field type this reader does not know: a bug here
