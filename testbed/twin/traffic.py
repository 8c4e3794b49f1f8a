"""Human traffic for the twin: the twin profile (``profiles/twin/*.yaml``) and seeded SUMO demand.

The profile loader lives here (``load_twin_profile``; ``testbed.twin.world`` re-exports it).
A profile has these top-level keys, each validated with ``testbed.config.Reader``::

    name: intersection-1
    description: free text
    network: intersection-1          # a network's name (testbed/twin/networks/, $LDT_HOME/networks/), or a
                                     # folder relative to the profile: ``.`` in a twin folder (twin.folder)
    traffic_side: left               # left (default, the paper's Japan) or right; netconvert --lefthand
    rsu: {x_m, y_m, sensor_range_m, area_radius_m}
    traffic: {...}                   # see parse_traffic below, and the shipped profiles
    perception: {...}                # optional; parsed by testbed.twin.perception
    fit: {...}                       # optional; the data-fit bounds, testbed.twin.fit.parse_fit
    classifier: {min_travel_m, segment_m}  # optional; default from rsu.sensor_range_m (twin.direction)

RSU coordinates are SUMO network coordinates; offset normalisation is off in every
network build, so the junction centre node is the origin (0, 0).

A variant profile names a ``base`` profile and overrides some of its keys (mappings are
merged key by key, anything else replaced), with a ``variant`` label that says what it
changes, e.g. ``profiles/twin/intersection-1.parked-long.yaml`` (the long-parked car):
``base: intersection-1``, ``variant: parked-long``, ``traffic: {parked: {duration_s: ...}}``.
The merged profile is validated as a whole, and its ``name`` stays the base's
intersection (``intersection-1``): it is the same junction in another scenario.

Demand (``generate_demand``) is drawn with a numpy Generator seeded by the run's seed:
Poisson arrivals of motor vehicles, cyclists and pedestrians at the rates of the asked
density, each vehicle's approach by the approaches' shares and its movement by the
approach's turn ratios, its class by ``vehicle_mix`` and its driver by ``drivers``.
SUMO then adds its own (seeded) spread: speedFactor distributions, sigma, and the
sublane model's lateral choices. Same seed, same profile, same SUMO -> same traffic.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np

from testbed.config import Reader, looked_in, read_yaml, resolve_profile
from testbed.errors import ProfileError, UserError
from testbed.twin.direction import parse_classifier
from testbed.twin.fit import parse_fit
from testbed.twin.folder import network_dir_of, profile_path_of
from testbed.twin.network import DEFAULT_TRAFFIC_SIDE, TRAFFIC_SIDES, centre_node

DENSITY_LEVELS = ("low", "middle", "high")
DENSITIES = DENSITY_LEVELS + ("mixed",)
MOVEMENTS = ("straight", "left", "right")
VEHICLE_CLASSES = ("car", "truck", "bus", "motorcycle")
#: SUMO connection directions (sumolib / net.xml ``dir``) as the twin's movements; 't' (U-turn) is not used
SUMO_DIR_TO_MOVEMENT = {"s": "straight", "l": "left", "L": "left", "r": "right", "R": "right"}

TOP_KEYS = ("name", "description", "network", "traffic_side", "variant", "base", "rsu", "traffic", "perception",
            "fit", "classifier")
RSU_KEYS = ("x_m", "y_m", "sensor_range_m", "area_radius_m")
TRAFFIC_KEYS = ("lateral_resolution_m", "warmup_s", "horizon_s", "vehicle_mix", "drivers", "cyclist", "pedestrian",
                "approaches", "densities", "mixed", "parked", "demand", "calibration")
#: the behaviour sections a ``traffic.calibration`` profile lends: how its road users drive, cycle and walk
CALIBRATED_KEYS = ("drivers", "cyclist", "pedestrian")
#: ``traffic.calibration: none``: no calibrated behaviour, SUMO's default driver (one ``normal`` style)
NO_CALIBRATION = "none"
#: what a counts file gives per movement: the motor classes and bicycles (counts per hour)
COUNT_CLASSES = VEHICLE_CLASSES + ("bicycle",)
COUNTS_KEYS = ("counts", "pedestrians_per_h", "levels", "source")
DRIVER_KEYS = ("share", "speed_factor_mean", "speed_factor_dev", "sigma", "tau_s", "action_step_s", "impatience",
               "jm_ignore_foe_prob", "jm_ignore_foe_speed_mps", "jm_timegap_minor_s", "time_to_impatience_s",
               "lc_assertive", "lc_sublane", "lc_pushy", "min_gap_m")
CYCLIST_KEYS = ("speed_factor_mean", "speed_factor_dev", "max_speed_mps", "sigma", "tau_s", "action_step_s",
                "jm_ignore_foe_prob")
PEDESTRIAN_KEYS = ("speed_mps", "speed_dev", "jm_crossing_gap_m", "near_junction_m")
APPROACH_KEYS = ("share",) + MOVEMENTS
DENSITY_KEYS = ("vehicles_per_h", "cyclists_per_h", "pedestrians_per_h")
MIXED_KEYS = ("block_s", "cycle")
PARKED_KEYS = ("enabled", "edge", "pos_m", "pos_lat_m", "duration_s", "gap_s", "vehicle_class")

#: physical and sublane parameters of each class (the profile varies the driver, not the machine)
CLASS_PARAMS: dict[str, dict[str, Any]] = {
    "car": dict(vClass="passenger", length=4.5, width=1.8, accel=2.6, decel=4.5, emergencyDecel=8.0, maxSpeed=50,
                minGapLat=0.5, maxSpeedLat=1.0, latAlignment="center"),
    "truck": dict(vClass="truck", length=7.5, width=2.3, accel=1.3, decel=4.0, emergencyDecel=7.0, maxSpeed=25,
                  minGapLat=0.4, maxSpeedLat=0.6, latAlignment="center"),
    "bus": dict(vClass="bus", length=10.5, width=2.5, accel=1.2, decel=4.0, emergencyDecel=7.0, maxSpeed=25,
                minGapLat=0.3, maxSpeedLat=0.5, latAlignment="center"),
    "motorcycle": dict(vClass="motorcycle", length=2.2, width=0.8, accel=4.0, decel=7.0, emergencyDecel=9.0,
                       maxSpeed=40, minGapLat=0.3, maxSpeedLat=1.5, latAlignment="arbitrary"),
    "bicycle": dict(vClass="bicycle", length=1.8, width=0.65, accel=1.2, decel=3.0, emergencyDecel=5.0,
                    minGapLat=0.35, maxSpeedLat=0.8, latAlignment="right"),
    "pedestrian": dict(vClass="pedestrian", length=0.3, width=0.5, maxSpeed=3.0),
}


@dataclass(frozen=True)
class RsuSpec:
    x_m: float
    y_m: float
    sensor_range_m: float
    area_radius_m: float


@dataclass(frozen=True)
class DriverSpec:
    share: float
    speed_factor_mean: float = 1.0
    speed_factor_dev: float = 0.1
    sigma: float = 0.5
    tau_s: float = 1.0
    action_step_s: float = 0.2
    impatience: float = 0.0
    jm_ignore_foe_prob: float = 0.0
    #: the foes ``jm_ignore_foe_prob`` applies to: those slower than this (SUMO's jmIgnoreFoeSpeed);
    #: at walking pace and below it is a driver crossing in front of a standing queue
    jm_ignore_foe_speed_mps: float = 3.0
    #: gap acceptance on a minor link (SUMO's jmTimegapMinor): the time gap a yielding driver
    #: leaves to a priority foe after passing its conflict point; None: max(0.5, 1 - impatience)
    jm_timegap_minor_s: float | None = None
    #: seconds of waiting after which the driver's impatience has grown by 1 (SUMO's
    #: timeToImpatience, default 180 s): an impatient driver assumes priority foes will brake
    #: for it, so a long wait ends by forcing a gap as humans do
    time_to_impatience_s: float = 180.0
    lc_assertive: float = 1.0
    lc_sublane: float = 1.0
    lc_pushy: float = 0.0
    min_gap_m: float = 2.0


@dataclass(frozen=True)
class CyclistSpec:
    speed_factor_mean: float = 0.85
    speed_factor_dev: float = 0.1
    max_speed_mps: float = 6.0
    sigma: float = 0.5
    tau_s: float = 1.0
    action_step_s: float = 0.3
    jm_ignore_foe_prob: float = 0.0


@dataclass(frozen=True)
class PedestrianSpec:
    speed_mps: float = 1.3
    speed_dev: float = 0.15
    jm_crossing_gap_m: float = 10.0
    #: pedestrians start and end this far (at most) from the junction along their sidewalk
    near_junction_m: float = 30.0


@dataclass(frozen=True)
class ApproachSpec:
    edge: str
    share: float
    turns: dict[str, float]  # movement -> probability (normalised)


@dataclass(frozen=True)
class DemandLevel:
    vehicles_per_h: float
    cyclists_per_h: float
    pedestrians_per_h: float


@dataclass(frozen=True)
class ParkedSpec:
    enabled: bool = False
    edge: str = ""
    pos_m: float = 10.0
    pos_lat_m: float = 0.0
    duration_s: tuple[float, float] = (60.0, 240.0)
    gap_s: tuple[float, float] = (10.0, 60.0)
    vehicle_class: str = "car"


@dataclass(frozen=True)
class TrafficSpec:
    lateral_resolution_m: float
    warmup_s: float
    horizon_s: float
    vehicle_mix: dict[str, float]
    drivers: dict[str, DriverSpec]
    cyclist: CyclistSpec
    pedestrian: PedestrianSpec
    approaches: tuple[ApproachSpec, ...]
    densities: dict[str, DemandLevel]
    mixed_block_s: float
    mixed_cycle: tuple[str, ...]
    parked: ParkedSpec
    #: demand from counts (``traffic.demand``: a counts file); None: the densities, shares and turn ratios
    counts: CountsSpec | None = None
    #: whose calibrated behaviour (``CALIBRATED_KEYS``) the road users have: ``traffic.calibration`` as given
    #: (a twin profile's name or path, or ``none``); None: the profile's own sections (a shipped twin's)
    calibration: str | None = None


@dataclass(frozen=True)
class CountsSpec:
    """Demand from counts the user gives (or a calibration writes): vehicles per hour per movement and class.

    The counts file (YAML, validated by ``parse_counts``)::

        counts:                      # route key (approach edge - movement): class -> per hour
          S2C-right: {car: 120, truck: 6, bicycle: 20}
          S2C-straight: {car: 300, motorcycle: 15}
        pedestrians_per_h: 150       # optional; default: the density level's pedestrians_per_h
        levels: {low: 0.5, middle: 1.0, high: 1.5}   # optional factor per density level; default 1 each
        source: "counted 2026-05-12 08:00-09:00"    # optional, free text

    Each (movement, class) is its own Poisson stream at its rate times the level's factor, drawn from the
    run's seed, so the same seed and file give the same traffic. Classes: car, truck, bus, motorcycle
    (motor vehicles, their drivers drawn by ``traffic.drivers``' shares) and bicycle (cyclists)."""

    movements: dict[tuple[str, str], dict[str, float]]
    pedestrians_per_h: float | None = None
    levels: dict[str, float] = field(default_factory=lambda: {k: 1.0 for k in DENSITY_LEVELS})
    source: str = ""
    path: str = "<memory>"


def parse_counts(data: Any, source: str = "<memory>") -> CountsSpec:
    """Validate a counts file's data (see ``CountsSpec``); errors name the file and key."""
    r = Reader(source, "", data)
    if not r.has("counts"):
        r.fail("counts", "is required: route key (e.g. S2C-right) -> {class: vehicles per hour}")
    c = r.sub("counts")
    if not isinstance(c.data, dict) or not c.data:
        r.fail("counts", "expected a non-empty mapping of route key -> {class: vehicles per hour}")
    movements: dict[tuple[str, str], dict[str, float]] = {}
    for key in c.data:
        text = str(key)
        approach, _, movement = text.rpartition("-")
        if not approach or movement not in MOVEMENTS:
            c.fail(text, f"expected a route key APPROACH-MOVEMENT (movement one of {', '.join(MOVEMENTS)}), "
                         f"e.g. S2C-right")
        m = c.sub(text)
        if not isinstance(m.data, dict):
            c.fail(text, f"expected a mapping of class ({', '.join(COUNT_CLASSES)}) -> vehicles per hour")
        rates = {k: m.number(k, 0.0, minimum=0.0, maximum=20000.0) for k in COUNT_CLASSES if m.has(k)}
        m.finish(COUNT_CLASSES)
        movements[(approach, movement)] = {k: v for k, v in rates.items() if v > 0}
    if not any(movements.values()):
        r.fail("counts", "every count is zero: nothing would drive")
    peds = r.number("pedestrians_per_h", minimum=0.0, maximum=20000.0) if r.has("pedestrians_per_h") else None
    levels = {k: 1.0 for k in DENSITY_LEVELS}
    if r.has("levels"):
        lv = r.sub("levels")
        levels = {k: lv.number(k, 1.0, minimum=0.0, maximum=100.0) for k in DENSITY_LEVELS}
        lv.finish(DENSITY_LEVELS)
    note = r.text("source", "")
    r.finish(COUNTS_KEYS)
    return CountsSpec(movements, peds, levels, note, source)


def load_counts(path: str | Path) -> CountsSpec:
    """Read and validate a counts file."""
    p = Path(path)
    if not p.is_file():
        raise ProfileError(str(p), "", "counts file does not exist")
    return parse_counts(read_yaml(p), str(p))


def counts_data(movements: dict[tuple[str, str], dict[str, float]], pedestrians_per_h: float | None = None,
                levels: dict[str, float] | None = None, source: str = "") -> dict[str, Any]:
    """A counts file's data (what ``parse_counts`` reads back), for writers such as a calibration."""
    data: dict[str, Any] = {"counts": {f"{a}-{m}": {k: float(v) for k, v in rates.items()}
                                       for (a, m), rates in sorted(movements.items())}}
    if pedestrians_per_h is not None:
        data["pedestrians_per_h"] = float(pedestrians_per_h)
    if levels is not None:
        data["levels"] = {k: float(levels[k]) for k in DENSITY_LEVELS}
    if source:
        data["source"] = source
    return data


@dataclass
class TwinProfile:
    name: str
    description: str
    network: str
    rsu: RsuSpec
    traffic: TrafficSpec
    #: the ``perception:`` section, parsed by testbed.twin.perception (its defaults where absent)
    perception: Any = None
    source: str = "<memory>"
    raw_perception: Any = field(default=None, repr=False)
    #: which side vehicles keep to: ``left`` (the paper's setting) or ``right``; the network is
    #: built for it (``build_network(profile.network, profile.traffic_side)``)
    traffic_side: str = DEFAULT_TRAFFIC_SIDE
    #: the scenario label of a variant profile (``parked-long``); "" for a shipped base profile
    variant: str = ""
    #: the data-fit bounds (``fit:``, testbed.twin.fit.FitSpec; its defaults where absent)
    fit: Any = None
    #: the direction classifier's thresholds (``classifier:``, testbed.twin.direction.ClassifierSpec;
    #: derived from rsu.sensor_range_m where absent)
    classifier: Any = None


# ---------------------------------------------------------------------------------------------
# profile parsing


def _shares(r: Reader, key: str, allowed: tuple[str, ...]) -> dict[str, float]:
    sub = r.sub(key)
    out = {name: sub.number(name, 0.0, minimum=0.0, maximum=1.0) for name in allowed if sub.has(name)}
    sub.finish(allowed)
    total = sum(out.values())
    if total <= 0:
        r.fail(key, f"shares must not all be zero; keys: {', '.join(allowed)}")
    return {k: v / total for k, v in out.items()}


def _pair(r: Reader, key: str, default: tuple[float, float]) -> tuple[float, float]:
    if not r.has(key):
        return default
    value = r.raw(key)
    if (not isinstance(value, list) or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)
            or not 0 <= value[0] <= value[1]):
        r.fail(key, f"expected [min, max] seconds with 0 <= min <= max, got {value!r}")
    return float(value[0]), float(value[1])


def _parse_driver(r: Reader) -> DriverSpec:
    d = DriverSpec(share=0.0)
    spec = DriverSpec(
        share=r.number("share", required=True, minimum=0.0, maximum=1.0),
        speed_factor_mean=r.number("speed_factor_mean", d.speed_factor_mean, minimum=0.3, maximum=2.0),
        speed_factor_dev=r.number("speed_factor_dev", d.speed_factor_dev, minimum=0.0, maximum=0.5),
        sigma=r.number("sigma", d.sigma, minimum=0.0, maximum=1.0),
        tau_s=r.number("tau_s", d.tau_s, minimum=0.1, maximum=5.0),
        action_step_s=r.number("action_step_s", d.action_step_s, minimum=0.1, maximum=2.0),
        impatience=r.number("impatience", d.impatience, minimum=0.0, maximum=1.0),
        jm_ignore_foe_prob=r.number("jm_ignore_foe_prob", d.jm_ignore_foe_prob, minimum=0.0, maximum=1.0),
        jm_ignore_foe_speed_mps=r.number("jm_ignore_foe_speed_mps", d.jm_ignore_foe_speed_mps, minimum=0.0,
                                         maximum=20.0),
        jm_timegap_minor_s=(r.number("jm_timegap_minor_s", 1.0, minimum=0.0, maximum=10.0)
                            if r.has("jm_timegap_minor_s") else None),
        time_to_impatience_s=r.number("time_to_impatience_s", d.time_to_impatience_s, minimum=1.0, maximum=3600.0),
        lc_assertive=r.number("lc_assertive", d.lc_assertive, minimum=0.1, maximum=10.0),
        lc_sublane=r.number("lc_sublane", d.lc_sublane, minimum=0.0, maximum=10.0),
        lc_pushy=r.number("lc_pushy", d.lc_pushy, minimum=0.0, maximum=1.0),
        min_gap_m=r.number("min_gap_m", d.min_gap_m, minimum=0.5, maximum=10.0),
    )
    r.finish(DRIVER_KEYS)
    return spec


def _calibrated(r: Reader) -> tuple[Reader, str | None]:
    """``r`` with the behaviour sections of the profile its ``calibration`` names laid under its own.

    Why a key: an imported twin has no observed drivers of its own until someone fits them, so it
    borrows a calibrated twin's (``ldt twin import`` writes ``calibration: intersection-1``); the key
    says which, and the user changes it (or gives ``drivers`` / ``cyclist`` / ``pedestrian`` here,
    which win section by section). Only the behaviour is borrowed: demand, approaches and densities
    stay this profile's."""
    if not r.has("calibration"):
        return r, None
    ref = r.text("calibration", required=True)
    if ref == NO_CALIBRATION:
        return r, ref
    target = Path(ref).expanduser()
    looks_like_path = "/" in ref or ref.endswith((".yaml", ".yml")) or ref.startswith(".")
    if looks_like_path and not target.is_absolute():
        target = Path(r.source).parent / target  # relative paths are the profile's folder's
    try:
        data, path = read_twin_profile_data(target if looks_like_path else ref)
    except UserError as exc:
        r.fail("calibration", f"{ref!r}: {exc}; allowed: a twin profile's name (intersection-1, intersection-2), "
                              f"its path or twin folder, or {NO_CALIBRATION}")
    if Path(r.source).resolve() == Path(path).resolve():
        r.fail("calibration", f"{ref!r} is this profile: name another twin's profile, or {NO_CALIBRATION}")
    lent = data.get("traffic") if isinstance(data, dict) else None
    if not isinstance(lent, dict):
        r.fail("calibration", f"{ref!r} ({path}) has no traffic section to lend")
    if isinstance(lent.get("calibration"), str) and lent["calibration"] != NO_CALIBRATION:
        r.fail("calibration", f"{ref!r} ({path}) borrows its own behaviour ({lent['calibration']!r}): name the "
                              "profile that holds the calibration")
    merged = {**{k: lent[k] for k in CALIBRATED_KEYS if k in lent}, **r.data}
    out = Reader(r.source, r.path, merged)
    out.used.add("calibration")
    return out, ref


def parse_traffic(r: Reader) -> TrafficSpec:
    r, calibration = _calibrated(r)
    lat_res = r.number("lateral_resolution_m", 0.8, minimum=0.1, maximum=3.5)
    warmup = r.number("warmup_s", 60.0, minimum=0.0, maximum=3600.0)
    horizon = r.number("horizon_s", 3600.0, minimum=10.0, maximum=86400.0)
    mix = _shares(r, "vehicle_mix", VEHICLE_CLASSES) if r.has("vehicle_mix") else {"car": 1.0}

    drivers: dict[str, DriverSpec] = {}
    if r.has("drivers"):
        dr = r.sub("drivers")
        for name in dr.data:
            if not isinstance(name, str) or not name.replace("_", "").isalnum():
                dr.fail(str(name), "driver style names must be letters, digits and _")
            drivers[name] = _parse_driver(dr.sub(name))
        if not drivers or sum(d.share for d in drivers.values()) <= 0:
            r.fail("drivers", "needs at least one style with share > 0")
    else:
        drivers = {"normal": DriverSpec(share=1.0)}

    cyc = CyclistSpec()
    if r.has("cyclist"):
        c = r.sub("cyclist")
        cyc = CyclistSpec(
            speed_factor_mean=c.number("speed_factor_mean", cyc.speed_factor_mean, minimum=0.3, maximum=2.0),
            speed_factor_dev=c.number("speed_factor_dev", cyc.speed_factor_dev, minimum=0.0, maximum=0.5),
            max_speed_mps=c.number("max_speed_mps", cyc.max_speed_mps, minimum=1.0, maximum=15.0),
            sigma=c.number("sigma", cyc.sigma, minimum=0.0, maximum=1.0),
            tau_s=c.number("tau_s", cyc.tau_s, minimum=0.1, maximum=5.0),
            action_step_s=c.number("action_step_s", cyc.action_step_s, minimum=0.1, maximum=2.0),
            jm_ignore_foe_prob=c.number("jm_ignore_foe_prob", cyc.jm_ignore_foe_prob, minimum=0.0, maximum=1.0),
        )
        c.finish(CYCLIST_KEYS)

    ped = PedestrianSpec()
    if r.has("pedestrian"):
        p = r.sub("pedestrian")
        ped = PedestrianSpec(
            speed_mps=p.number("speed_mps", ped.speed_mps, minimum=0.3, maximum=3.0),
            speed_dev=p.number("speed_dev", ped.speed_dev, minimum=0.0, maximum=0.5),
            jm_crossing_gap_m=p.number("jm_crossing_gap_m", ped.jm_crossing_gap_m, minimum=0.0, maximum=100.0),
            near_junction_m=p.number("near_junction_m", ped.near_junction_m, minimum=5.0, maximum=500.0),
        )
        p.finish(PEDESTRIAN_KEYS)

    if not r.has("approaches"):
        r.fail("approaches", "is required: a mapping of incoming edge id -> {share, straight, left, right}")
    ap = r.sub("approaches")
    approaches = []
    for edge in ap.data:
        a = ap.sub(str(edge))
        share = a.number("share", required=True, minimum=0.0, maximum=1.0)
        turns = {m: a.number(m, 0.0, minimum=0.0, maximum=1.0) for m in MOVEMENTS}
        a.finish(APPROACH_KEYS)
        if sum(turns.values()) <= 0:
            ap.fail(str(edge), "turn ratios (straight, left, right) must not all be zero")
        total = sum(turns.values())
        approaches.append(ApproachSpec(str(edge), share, {m: v / total for m, v in turns.items() if v > 0}))
    if not approaches or sum(a.share for a in approaches) <= 0:
        r.fail("approaches", "needs at least one approach with share > 0")

    if not r.has("densities"):
        r.fail("densities", f"is required: one entry per density level ({', '.join(DENSITY_LEVELS)})")
    dn = r.sub("densities")
    levels: dict[str, DemandLevel] = {}
    for level in DENSITY_LEVELS:
        if not dn.has(level):
            dn.fail(level, f"is required; density levels: {', '.join(DENSITY_LEVELS)}")
        lv = dn.sub(level)
        levels[level] = DemandLevel(
            vehicles_per_h=lv.number("vehicles_per_h", 0.0, minimum=0.0, maximum=20000.0),
            cyclists_per_h=lv.number("cyclists_per_h", 0.0, minimum=0.0, maximum=20000.0),
            pedestrians_per_h=lv.number("pedestrians_per_h", 0.0, minimum=0.0, maximum=20000.0),
        )
        lv.finish(DENSITY_KEYS)
    dn.finish(DENSITY_LEVELS)

    block_s, cycle = 300.0, DENSITY_LEVELS
    if r.has("mixed"):
        m = r.sub("mixed")
        block_s = m.number("block_s", block_s, minimum=10.0, maximum=86400.0)
        if m.has("cycle"):
            raw = m.raw("cycle")
            if not isinstance(raw, list) or not raw or any(v not in DENSITY_LEVELS for v in raw):
                m.fail("cycle", f"expected a non-empty list of density levels ({', '.join(DENSITY_LEVELS)}), "
                                f"got {raw!r}")
            cycle = tuple(raw)
        m.finish(MIXED_KEYS)

    parked = ParkedSpec()
    if r.has("parked"):
        pk = r.sub("parked")
        enabled = pk.raw("enabled") if pk.has("enabled") else True
        if not isinstance(enabled, bool):
            pk.fail("enabled", f"expected true or false, got {enabled!r}")
        parked = ParkedSpec(
            enabled=enabled,
            edge=pk.text("edge", required=True),
            pos_m=pk.number("pos_m", parked.pos_m, minimum=0.0),
            pos_lat_m=pk.number("pos_lat_m", parked.pos_lat_m, minimum=-5.0, maximum=5.0),
            duration_s=_pair(pk, "duration_s", parked.duration_s),
            gap_s=_pair(pk, "gap_s", parked.gap_s),
            vehicle_class=pk.choice("vehicle_class", parked.vehicle_class, VEHICLE_CLASSES),
        )
        pk.finish(PARKED_KEYS)
        if parked.duration_s[1] <= 0:
            pk.fail("duration_s", "the stop must last > 0 s")
    counts = None
    if r.has("demand"):
        name = r.text("demand")
        counts_path = Path(name).expanduser()
        if not counts_path.is_absolute():
            counts_path = Path(r.source).parent / counts_path
        if not counts_path.is_file():
            r.fail("demand", f"{name!r}: counts file {str(counts_path)!r} does not exist (relative paths are the "
                             f"profile's folder's)")
        counts = load_counts(counts_path)
    r.finish(TRAFFIC_KEYS)
    return TrafficSpec(lat_res, warmup, horizon, mix, drivers, cyc, ped, tuple(approaches), levels, block_s, cycle,
                       parked, counts, calibration)


def parse_twin_profile(data: Any, source: str = "<memory>") -> TwinProfile:
    r = Reader(source, "", data)
    if r.has("base"):
        r.fail("base", "is resolved by load_twin_profile (a variant profile's file); parse the merged data")
    name = r.text("name", required=True)
    description = r.text("description", "")
    network = r.text("network", required=True)
    traffic_side = r.choice("traffic_side", DEFAULT_TRAFFIC_SIDE, TRAFFIC_SIDES)
    variant = r.text("variant", "")
    from testbed.twin.network import CONFIG_NAME, available_networks, network_dirs

    folder = network_dir_of(source, network)
    if folder is not None:
        if not (folder / CONFIG_NAME).is_file():
            r.fail("network", f"{network!r} names the folder {str(folder)!r}, which has no {CONFIG_NAME}: a twin "
                              f"folder holds its network's netconvert sources (ldt twin import writes them)")
        network = str(folder.resolve())
    elif network not in available_networks():
        r.fail("network", f"{network!r} is not a known network; allowed: {', '.join(available_networks()) or 'none'}; "
                          f"{looked_in(network_dirs())}")
    if not r.has("rsu"):
        r.fail("rsu", "is required: {x_m, y_m, sensor_range_m, area_radius_m}")
    rr = r.sub("rsu")
    rsu = RsuSpec(
        x_m=rr.number("x_m", required=True),
        y_m=rr.number("y_m", required=True),
        sensor_range_m=rr.number("sensor_range_m", 50.0, minimum=0.0, min_exclusive=True, maximum=1000.0),
        area_radius_m=rr.number("area_radius_m", 15.0, minimum=0.0, min_exclusive=True, maximum=500.0),
    )
    rr.finish(RSU_KEYS)
    if not r.has("traffic"):
        r.fail("traffic", "is required")
    traffic = parse_traffic(r.sub("traffic"))
    raw_perception = r.raw("perception") if r.has("perception") else None
    fit = parse_fit(r.sub("fit") if r.has("fit") else None)
    classifier = parse_classifier(r.sub("classifier") if r.has("classifier") else None, rsu.sensor_range_m)
    r.finish(TOP_KEYS)
    profile = TwinProfile(name, description, network, rsu, traffic, None, source, raw_perception, traffic_side,
                          variant, fit, classifier)
    profile.perception = _parse_perception(raw_perception, source, rsu.sensor_range_m)
    return profile


def _parse_perception(raw: Any, source: str, sensor_range_m: float) -> Any:
    """The perception section (testbed.twin.perception); its sensor range is the RSU's:
    ``rsu.sensor_range_m`` is the one place it is set."""
    from testbed.errors import ProfileError
    from testbed.twin.perception import parse_perception

    data = {} if raw is None else dict(raw)
    if "sensor_range_m" in data:
        raise ProfileError(source, "perception.sensor_range_m",
                           "the sensor range is set once, as rsu.sensor_range_m; remove it here")
    data["sensor_range_m"] = sensor_range_m
    return parse_perception(data, source=source, path="perception")


def merge_profile_data(base: Any, override: Any) -> Any:
    """``override`` laid over ``base``: mappings merged key by key, anything else replaced."""
    if isinstance(base, dict) and isinstance(override, dict):
        out = dict(base)
        for key, value in override.items():
            out[key] = merge_profile_data(base[key], value) if key in base else value
        return out
    return override


def read_twin_profile_data(name_or_path: str | Path, _seen: tuple[str, ...] = ()) -> tuple[Any, Path]:
    """The profile's data with its ``base`` chain merged in (a variant over its base), and its path."""
    path = resolve_profile(profile_path_of(name_or_path), "twin", "twin profile")
    data = read_yaml(path)
    if not isinstance(data, dict) or "base" not in data:
        return data, path
    base = data["base"]
    if not isinstance(base, str) or not base:
        raise ProfileError(str(path), "base", f"expected a twin profile name or path, got {base!r}")
    if str(path.resolve()) in _seen or len(_seen) >= 4:
        raise ProfileError(str(path), "base", "profiles base on each other in a loop (or deeper than 4)")
    base_data, _ = read_twin_profile_data(base, _seen + (str(path.resolve()),))
    if not isinstance(base_data, dict):
        raise ProfileError(str(path), "base", f"{base!r} is not a mapping")
    variant = {k: v for k, v in data.items() if k != "base"}
    return merge_profile_data({k: v for k, v in base_data.items() if k != "variant"}, variant), path


def load_twin_profile(name_or_path: str | Path) -> TwinProfile:
    """Load and validate a twin profile by bare name (``intersection-1``, looked up in profiles/twin/), path or
    twin folder (its ``twin.yaml``);
    a variant (``intersection-1.parked-long``) is merged over its ``base`` first."""
    data, path = read_twin_profile_data(name_or_path)
    return parse_twin_profile(data, source=str(path))


# ---------------------------------------------------------------------------------------------
# the network as the demand sees it


@dataclass(frozen=True)
class Movement:
    incoming: str
    outgoing: str
    movement: str  # straight / left / right


@dataclass
class NetworkLayout:
    """What demand generation needs from the built network: its movements and edge lengths."""

    movements: list[Movement]
    edge_length: dict[str, float]
    incoming: list[str]
    outgoing: list[str]
    #: incoming edge -> the outgoing edge of the same arm (the other side of the road)
    arm_pair: dict[str, str]
    #: incoming edge -> the edges before it along its arm, outermost first; outgoing edge -> the edges
    #: after it (an imported map's arm may be several edges: a change of speed limit or lanes splits it);
    #: empty for the shipped twins, whose arms are one edge each
    upstream: dict[str, list[str]] = field(default_factory=dict)
    downstream: dict[str, list[str]] = field(default_factory=dict)

    def route_edges(self, incoming: str, outgoing: str) -> list[str]:
        """The whole route of a movement: from the arm's outer end through the junction to the exit's."""
        return [*self.upstream.get(incoming, []), incoming, outgoing, *self.downstream.get(outgoing, [])]


def read_layout(net_path: str | Path) -> NetworkLayout:
    import sumolib

    net = sumolib.net.readNet(str(net_path), withInternal=False, withPedestrianConnections=False)
    centre = centre_node(net)
    movements: list[Movement] = []
    for e_in in centre.getIncoming():
        for e_out, conns in e_in.getOutgoing().items():
            dirs = {c.getDirection() for c in conns}
            names = {SUMO_DIR_TO_MOVEMENT[d] for d in dirs if d in SUMO_DIR_TO_MOVEMENT}
            if len(names) == 1:
                movements.append(Movement(e_in.getID(), e_out.getID(), names.pop()))
    incoming = [e.getID() for e in centre.getIncoming()]
    outgoing = [e.getID() for e in centre.getOutgoing()]
    arm_pair = {}
    for e_in in centre.getIncoming():
        for e_out in centre.getOutgoing():
            if e_out.getToNode() == e_in.getFromNode():
                arm_pair[e_in.getID()] = e_out.getID()
    lengths = {e.getID(): e.getLength() for e in net.getEdges()}
    upstream = {e.getID(): _along_arm(e, upstream=True) for e in centre.getIncoming()}
    downstream = {e.getID(): _along_arm(e, upstream=False) for e in centre.getOutgoing()}
    return NetworkLayout(movements, lengths, incoming, outgoing, arm_pair,
                         {k: v for k, v in upstream.items() if v}, {k: v for k, v in downstream.items() if v})


def _along_arm(edge: Any, upstream: bool, limit: int = 50) -> list[str]:
    """The edges that continue ``edge`` away from the junction while the road goes on unbranched (one
    connected edge that is not the U-turn back), outermost first for ``upstream``."""
    out: list[str] = []
    seen = {edge.getID()}
    current = edge
    while len(out) < limit:
        if upstream:
            nxt = [e for e in current.getIncoming() if e.getFromNode() != current.getToNode()]
        else:
            nxt = [e for e in current.getOutgoing() if e.getToNode() != current.getFromNode()]
        if len(nxt) != 1 or nxt[0].getID() in seen:
            break
        current = nxt[0]
        seen.add(current.getID())
        out.append(current.getID())
    return out[::-1] if upstream else out


# ---------------------------------------------------------------------------------------------
# demand


def level_at(spec: TrafficSpec, density: str, t_frame: float) -> str:
    """The demand level in force at frame time ``t_frame`` (seconds after the warm-up)."""
    if density != "mixed":
        return density
    block = int(max(t_frame, 0.0) // spec.mixed_block_s)
    return spec.mixed_cycle[block % len(spec.mixed_cycle)]


def _arrivals(rng: np.random.Generator, rate_of, t0: float, t1: float, step: float) -> np.ndarray:
    """Poisson arrival times on [t0, t1) whose rate (per hour) is constant on each ``step`` block."""
    out = []
    t = t0
    while t < t1:
        te = min(t + step, t1)
        rate = rate_of(t) / 3600.0
        if rate > 0:
            n = rng.poisson(rate * (te - t))
            out.append(np.sort(rng.uniform(t, te, n)))
        t = te
    return np.concatenate(out) if out else np.zeros(0)


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def vtype_xml(tid: str, cls: str, extra: dict[str, Any]) -> str:
    attrs = {**CLASS_PARAMS[cls], **extra}
    body = " ".join(f"{k}={quoteattr(_fmt(v) if isinstance(v, float) else str(v))}" for k, v in attrs.items())
    return f'    <vType id="{tid}" {body}/>'


def vehicle_types(spec: TrafficSpec) -> list[str]:
    out = []
    for cls in VEHICLE_CLASSES:
        for style, d in spec.drivers.items():
            lo = max(0.2, d.speed_factor_mean - 3 * d.speed_factor_dev)
            hi = d.speed_factor_mean + 3 * d.speed_factor_dev
            extra = dict(
                speedFactor=f"normc({_fmt(d.speed_factor_mean)},{_fmt(d.speed_factor_dev)},{_fmt(lo)},{_fmt(hi)})",
                sigma=d.sigma, tau=d.tau_s, actionStepLength=d.action_step_s, impatience=d.impatience,
                jmIgnoreFoeProb=d.jm_ignore_foe_prob, jmIgnoreFoeSpeed=d.jm_ignore_foe_speed_mps,
                lcAssertive=d.lc_assertive,
                lcSublane=d.lc_sublane * (2.0 if cls == "motorcycle" else 1.0), lcPushy=d.lc_pushy,
                minGap=d.min_gap_m if cls != "motorcycle" else min(d.min_gap_m, 1.5), lcSpeedGain=1.0,
                jmTimegapMinor=(d.jm_timegap_minor_s if d.jm_timegap_minor_s is not None
                                else max(0.5, 1.0 - d.impatience)),
                timeToImpatience=d.time_to_impatience_s,
            )
            out.append(vtype_xml(f"{cls}.{style}", cls, extra))
    c = spec.cyclist
    lo, hi = max(0.2, c.speed_factor_mean - 3 * c.speed_factor_dev), c.speed_factor_mean + 3 * c.speed_factor_dev
    out.append(vtype_xml("bicycle", "bicycle", dict(
        speedFactor=f"normc({_fmt(c.speed_factor_mean)},{_fmt(c.speed_factor_dev)},{_fmt(lo)},{_fmt(hi)})",
        maxSpeed=c.max_speed_mps, sigma=c.sigma, tau=c.tau_s, actionStepLength=c.action_step_s,
        jmIgnoreFoeProb=c.jm_ignore_foe_prob, jmIgnoreFoeSpeed=2.0, minGap=1.0, lcSublane=1.0)))
    p = spec.pedestrian
    out.append(vtype_xml("pedestrian", "pedestrian", dict(
        desiredMaxSpeed=p.speed_mps, jmCrossingGap=p.jm_crossing_gap_m,
        speedFactor=f"normc(1,{_fmt(p.speed_dev)},{_fmt(max(0.3, 1 - 3 * p.speed_dev))},{_fmt(1 + 3 * p.speed_dev)})")))
    return out


def _pick(rng: np.random.Generator, probs: dict[str, float], n: int) -> list[str]:
    keys = list(probs)
    if not keys:
        return []
    p = np.array([probs[k] for k in keys], dtype=float)
    return [keys[i] for i in rng.choice(len(keys), size=n, p=p / p.sum())]


@dataclass
class Demand:
    """The written routes file and what the world needs to know about it."""

    path: Path
    vehicles: int
    cyclists: int
    pedestrians: int
    parked: int
    #: vehicle id -> movement name at the junction, for every routed vehicle and cyclist
    movement_of: dict[str, str]
    #: vehicle id -> (incoming edge, outgoing edge)
    route_of: dict[str, tuple[str, str]] = field(default_factory=dict)


def validate_against_network(spec: TrafficSpec, layout: NetworkLayout, source: str) -> None:
    for a in spec.approaches:
        if a.edge not in layout.incoming:
            raise ProfileError(source, f"traffic.approaches.{a.edge}",
                               f"not an edge into the junction; allowed: {', '.join(layout.incoming)}")
        have = {m.movement for m in layout.movements if m.incoming == a.edge}
        for movement in a.turns:
            if movement not in have:
                raise ProfileError(source, f"traffic.approaches.{a.edge}.{movement}",
                                   f"the network has no {movement} movement from {a.edge}; "
                                   f"allowed: {', '.join(sorted(have))}")
    if spec.counts is not None:
        for (approach, movement) in spec.counts.movements:
            if approach not in layout.incoming:
                raise ProfileError(spec.counts.path, f"counts.{approach}-{movement}",
                                   f"{approach!r} is not an edge into the junction; allowed: "
                                   f"{', '.join(layout.incoming)}")
            have = {m.movement for m in layout.movements if m.incoming == approach}
            if movement not in have:
                raise ProfileError(spec.counts.path, f"counts.{approach}-{movement}",
                                   f"the network has no {movement} movement from {approach}; allowed: "
                                   f"{', '.join(f'{approach}-{h}' for h in sorted(have))}")
    pk = spec.parked
    if pk.enabled:
        if pk.edge not in layout.edge_length:
            raise ProfileError(source, "traffic.parked.edge",
                               f"{pk.edge!r} is not an edge; allowed: {', '.join(layout.outgoing)}")
        if pk.pos_m > layout.edge_length[pk.edge] - 1.0:
            raise ProfileError(source, "traffic.parked.pos_m",
                               f"{pk.pos_m:g} is out of range; allowed: <= {layout.edge_length[pk.edge] - 1.0:.1f}")


def generate_demand(spec: TrafficSpec, layout: NetworkLayout, density: str, seed: int, out_dir: Path,
                    end_s: float | None = None, source: str = "<memory>") -> Demand:
    """Write ``out_dir/demand.rou.xml`` for ``density`` (a level or ``mixed``); SUMO time 0 is the
    warm-up's start, frame time 0 is ``spec.warmup_s`` later. Deterministic in ``seed``."""
    if density not in DENSITIES:
        raise ValueError(f"density {density!r} is not allowed; allowed: {', '.join(DENSITIES)}")
    validate_against_network(spec, layout, source)
    rng = np.random.default_rng([int(seed), 0x7717])
    warm = spec.warmup_s
    t_end = warm + (end_s if end_s is not None else spec.horizon_s)
    block = spec.mixed_block_s if density == "mixed" else t_end
    events: list[tuple[float, int, str]] = []  # (depart, order, xml)
    movement_of: dict[str, str] = {}
    route_of: dict[str, tuple[str, str]] = {}
    routes = {(m.incoming, m.movement): m for m in layout.movements}
    approach_p = {a.edge: a.share for a in spec.approaches}

    def rate(kind: str):
        return lambda t: getattr(spec.densities[level_at(spec, density, t - warm)], kind)

    def schedule(kind: str) -> np.ndarray:
        # blocks are aligned to frame time (warm-up runs at the first block's level)
        times = _arrivals(rng, rate(kind), 0.0, t_end, block) if density != "mixed" else np.concatenate(
            [_arrivals(rng, rate(kind), 0.0, warm, max(warm, 1.0)) if warm > 0 else np.zeros(0),
             _arrivals(rng, rate(kind), warm, t_end, block)])
        return times

    if spec.counts is None:
        vt = schedule("vehicles_per_h")
        classes = _pick(rng, spec.vehicle_mix, len(vt))
        styles = _pick(rng, {k: d.share for k, d in spec.drivers.items()}, len(vt))
        n_vehicles = _routed(rng, spec, vt, "veh", [f"{c}.{s}" for c, s in zip(classes, styles)], events,
                             movement_of, route_of, routes, approach_p, layout)
        ct = schedule("cyclists_per_h")
        n_cyclists = _routed(rng, spec, ct, "bike", ["bicycle"] * len(ct), events, movement_of, route_of,
                             routes, approach_p, layout)
    else:
        n_vehicles, n_cyclists = _counted(rng, spec, density, warm, t_end, block, events, movement_of, route_of,
                                          routes, layout)

    # pedestrians: from a sidewalk near the junction on one arm to a sidewalk on another (or across the same arm)
    if spec.counts is not None and spec.counts.pedestrians_per_h is not None:
        peds, factors = spec.counts.pedestrians_per_h, spec.counts.levels
        pt = _stream(rng, lambda t: peds * factors[level_at(spec, density, t - warm)], density, warm, t_end, block)
    else:
        pt = schedule("pedestrians_per_h")
    sides = layout.incoming + layout.outgoing
    near = spec.pedestrian.near_junction_m
    for i, t in enumerate(pt):
        a, b = rng.choice(len(sides), size=2, replace=False)
        e_from, e_to = sides[a], sides[b]
        la, lb = layout.edge_length[e_from], layout.edge_length[e_to]
        da, db = rng.uniform(2.0, min(near, la - 1.0)), rng.uniform(2.0, min(near, lb - 1.0))
        pos_from = la - da if e_from in layout.incoming else da
        pos_to = lb - db if e_to in layout.incoming else db
        events.append((float(t), 1, f'    <person id="ped.{i}" type="pedestrian" depart="{t:.1f}" '
                                    f'departPos="{pos_from:.1f}"><walk from="{e_from}" to="{e_to}" '
                                    f'arrivalPos="{pos_to:.1f}"/></person>'))

    n_parked = 0
    pk = spec.parked
    if pk.enabled:
        t = 0.0
        length = layout.edge_length[pk.edge]
        cls = pk.vehicle_class
        while t < t_end:
            dur = float(rng.uniform(*pk.duration_s))
            vid = f"parked.{n_parked}"
            events.append((t, 2, f'    <vehicle id="{vid}" type="{cls}.parked" depart="{t:.1f}" departLane="best" '
                                 f'departPos="{pk.pos_m:.1f}" departSpeed="0" departPosLat="{pk.pos_lat_m:.2f}" '
                                 f'arrivalPos="{length - 0.5:.1f}"><route edges="{pk.edge}"/>'
                                 f'<stop lane="{pk.edge}_{_road_lane(layout, pk.edge)}" endPos="{pk.pos_m:.1f}" '
                                 f'posLat="{pk.pos_lat_m:.2f}" duration="{dur:.1f}"/></vehicle>'))
            n_parked += 1
            t += dur + float(rng.uniform(*pk.gap_s)) + 5.0

    events.sort(key=lambda e: (e[0], e[1]))
    vtypes = vehicle_types(spec)
    if pk.enabled:
        vtypes.append(vtype_xml(f"{pk.vehicle_class}.parked", pk.vehicle_class,
                                dict(sigma=0.2, tau=1.0, latAlignment="right")))
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "demand.rou.xml"
    with path.open("w", encoding="utf-8") as fh:
        fh.write('<?xml version="1.0" encoding="UTF-8"?>\n')
        fh.write(f"<!-- ldt-testbed twin demand: density={density} seed={seed} -->\n<routes>\n")
        fh.write("\n".join(vtypes))
        fh.write("\n")
        for _, _, xml in events:
            fh.write(xml)
            fh.write("\n")
        fh.write("</routes>\n")
    return Demand(path, n_vehicles, n_cyclists, len(pt), n_parked, movement_of, route_of)


def _road_lane(layout: NetworkLayout, edge: str) -> int:
    """Lane index of the parked vehicle: 1 (lane 0 is the sidewalk in every twin network)."""
    return 1


def _stream(rng: np.random.Generator, rate_of, density: str, warm: float, t_end: float, block: float) -> np.ndarray:
    """Arrival times of one stream, blocked as ``generate_demand``'s own (aligned to frame time for mixed)."""
    if density != "mixed":
        return _arrivals(rng, rate_of, 0.0, t_end, block)
    return np.concatenate([_arrivals(rng, rate_of, 0.0, warm, max(warm, 1.0)) if warm > 0 else np.zeros(0),
                           _arrivals(rng, rate_of, warm, t_end, block)])


def _counted(rng, spec, density, warm, t_end, block, events, movement_of, route_of, routes, layout) -> tuple[int, int]:
    """Vehicles and cyclists from counts: one Poisson stream per (movement, class) at its rate times the
    density level's factor; ids in departure order. Returns (motor vehicles, cyclists)."""
    counts = spec.counts
    styles = {k: d.share for k, d in spec.drivers.items()}
    drawn: list[tuple[float, str, str, str]] = []  # (depart, class, approach, movement)
    for (approach, movement), rates in sorted(counts.movements.items()):
        for cls in COUNT_CLASSES:
            rate = rates.get(cls, 0.0)
            if rate <= 0:
                continue

            def rate_of(t: float, rate: float = rate) -> float:
                return rate * counts.levels[level_at(spec, density, t - warm)]

            times = _stream(rng, rate_of, density, warm, t_end, block)
            drawn += [(float(t), cls, approach, movement) for t in times]
    drawn.sort(key=lambda d: (d[0], d[2], d[3], d[1]))
    motor = [d for d in drawn if d[1] != "bicycle"]
    picked = iter(_pick(rng, styles, len(motor)))
    n_veh = n_bike = 0
    for t, cls, approach, movement in drawn:
        if cls == "bicycle":
            vid, vtype = f"bike.{n_bike}", "bicycle"
            n_bike += 1
        else:
            vid, vtype = f"veh.{n_veh}", f"{cls}.{next(picked)}"
            n_veh += 1
        m = routes[(approach, movement)]
        movement_of[vid] = movement
        route_of[vid] = (m.incoming, m.outgoing)
        edges = " ".join(layout.route_edges(m.incoming, m.outgoing))
        events.append((t, 0, f'    <vehicle id="{vid}" type="{vtype}" depart="{t:.1f}" departLane="best" '
                             f'departSpeed="desired"><route edges="{edges}"/></vehicle>'))
    return n_veh, n_bike


def _routed(rng, spec, times, prefix, vtypes, events, movement_of, route_of, routes, approach_p, layout) -> int:
    """Vehicles (or cyclists) departing at ``times``: approach by share, movement by the approach's turns."""
    n = len(times)
    edges = _pick(rng, approach_p, n)
    turn_u = rng.random(n)
    by_edge = {a.edge: a for a in spec.approaches}
    for i in range(n):
        ap = by_edge[edges[i]]
        acc, movement = 0.0, list(ap.turns)[-1]
        for mname, p in ap.turns.items():
            acc += p
            if turn_u[i] < acc:
                movement = mname
                break
        m = routes[(ap.edge, movement)]
        vid = f"{prefix}.{i}"
        movement_of[vid] = movement
        route_of[vid] = (m.incoming, m.outgoing)
        events.append((float(times[i]), 0, f'    <vehicle id="{vid}" type="{vtypes[i]}" depart="{times[i]:.1f}" '
                                            f'departLane="best" departSpeed="desired">'
                                            f'<route edges="{" ".join(layout.route_edges(m.incoming, m.outgoing))}"/>'
                                            f'</vehicle>'))
    return n
