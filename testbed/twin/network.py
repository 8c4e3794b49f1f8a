"""The twin's SUMO networks: plain XML sources in the repo, built with netconvert on first use.

Each intersection is a folder under ``testbed/twin/networks/<name>/`` (or one's own, under
``$LDT_HOME/networks/<name>/``, looked up first: ``network_dirs``) holding plain
XML (``*.nod.xml``, ``*.edg.xml``, the connections and crossings) and a netconvert
configuration ``build.netccfg``. ``build_network(name, traffic_side)`` runs
``netconvert -c build.netccfg`` once per traffic side and keeps the result in a cache
folder keyed by the side and a hash of every source file and the SUMO version::

    $LDT_CACHE_DIR/networks/<name>-<side>-<hash>/<name>.net.xml   (LDT_CACHE_DIR defaults
                                                                    to ~/.cache/ldt-testbed)

Traffic side. ``left`` (the default: the paper's field is in Japan) adds netconvert's
``--lefthand``: the same nodes and edges, every road mirrored so that vehicles keep
left. Lane 0 is still the kerbside lane (the sidewalk in every twin network), so on a
left-hand road lane 0 lies on the left. The connections file names lanes by index, and
which lane turns to the near side differs between the sides, so a network may hold one
connections file per side, ``connections.<side>.con.xml``; the chosen one replaces the
configuration's ``connection-files``. Without them the configuration's own file serves
both sides (intersection #1: one road lane each way).

A build writes to a temporary file in that folder and renames it into place, so two
processes building at once both end with the same complete file. The built
``.net.xml`` is never committed.

Offset normalisation is off in every ``build.netccfg``: network coordinates are the
ones written in the node files, and the junction centre node ``C`` is the origin.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path

from testbed.config import ldt_home, looked_in
from testbed.errors import UserError
from testbed.twin.folder import DISCOVERED, SOURCES, TWIN_PROFILE

NETWORKS_DIR = Path(__file__).resolve().parent / "networks"
CONFIG_NAME = "build.netccfg"
#: the junction a twin is centred on: every twin network names its centre node ``C`` (the shipped
#: ones by hand, an import by renaming the chosen junction); without one, the junction with the most
#: incoming lanes
CENTRE_NODE = "C"
#: which side of the road vehicles keep to; ``left`` is the paper's (Japanese) setting
TRAFFIC_SIDES = ("left", "right")
DEFAULT_TRAFFIC_SIDE = "left"


class NetworkError(UserError):
    """A network is unknown or netconvert failed on it."""


def network_dirs() -> list[Path]:
    """Where a network's folder is looked up: ``$LDT_HOME/networks/``, then the ones shipped in the package."""
    home = ldt_home()
    return ([home / "networks"] if home else []) + [NETWORKS_DIR]


def available_networks() -> list[str]:
    """Every network found (a folder with its build.netccfg) in ``network_dirs``."""
    return sorted({p.name for d in network_dirs() if d.is_dir() for p in d.iterdir() if (p / CONFIG_NAME).is_file()})


def _as_dir(name: str | Path) -> Path | None:
    """A network given as a folder (a twin folder's own, ``network: .``) rather than by name."""
    if isinstance(name, Path) or "/" in str(name):
        return Path(name).expanduser()
    return None


def source_dir(name: str | Path) -> Path:
    """The network's source folder: ``name`` itself when it is a folder path, else looked up by name."""
    folder = _as_dir(name)
    if folder is not None:
        if (folder / CONFIG_NAME).is_file():
            return folder
        raise NetworkError(f"network folder {str(folder)!r} has no {CONFIG_NAME} (a twin folder holds its "
                           f"network's netconvert sources; ldt twin import writes them)")
    dirs = network_dirs()
    for directory in (d / name for d in dirs):
        if (directory / CONFIG_NAME).is_file():
            return directory
    raise NetworkError(f"unknown network {name!r}; known: {', '.join(available_networks()) or 'none'}; "
                       f"{looked_in(dirs)}")


def _is_network_input(rel: Path) -> bool:
    """A file of a network folder that the build reads: not a twin folder's profile, discoveries or map
    sources (a twin folder holds its network at its top level, beside those)."""
    return not (rel.parts[0] == SOURCES or (len(rel.parts) == 1 and rel.name in (TWIN_PROFILE, DISCOVERED)))


def cache_root() -> Path:
    base = os.environ.get("LDT_CACHE_DIR")
    root = Path(base).expanduser() if base else Path.home() / ".cache" / "ldt-testbed"
    return root / "networks"


@lru_cache(maxsize=1)
def sumo_version() -> str:
    """The SUMO version the cache key includes (the eclipse-sumo wheel, else ``netconvert --version``)."""
    try:
        from importlib.metadata import version

        return version("eclipse-sumo")
    except Exception:  # noqa: BLE001 - a SUMO not installed from the wheel
        out = subprocess.run(["netconvert", "--version"], capture_output=True, text=True, check=False)
        return (out.stdout.splitlines() or ["unknown"])[0].strip()


def check_side(traffic_side: str) -> str:
    if traffic_side not in TRAFFIC_SIDES:
        raise NetworkError(f"traffic side {traffic_side!r} is not allowed; allowed: {', '.join(TRAFFIC_SIDES)}")
    return traffic_side


def side_connections(name: str | Path, traffic_side: str) -> Path | None:
    """The side's own connections file (``connections.<side>.con.xml``), or None: the configuration's."""
    path = source_dir(name) / f"connections.{check_side(traffic_side)}.con.xml"
    return path if path.is_file() else None


def source_hash(name: str | Path, traffic_side: str = DEFAULT_TRAFFIC_SIDE) -> str:
    """Hash of the traffic side, every file of the network's source folder (names and bytes) and the
    SUMO version."""
    digest = hashlib.sha256()
    digest.update(sumo_version().encode())
    digest.update(b"\0side=" + check_side(traffic_side).encode())
    folder = source_dir(name)
    for path in sorted(p for p in folder.rglob("*") if p.is_file() and _is_network_input(p.relative_to(folder))):
        digest.update(b"\0" + str(path.relative_to(folder)).encode() + b"\0")
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def network_label(name: str | Path) -> str:
    """The name a network's cache entry and built file carry: the name, or a folder's own name."""
    folder = _as_dir(name)
    return name if folder is None else (folder.resolve().name or "network")  # type: ignore[return-value]


def cached_network_path(name: str | Path, traffic_side: str = DEFAULT_TRAFFIC_SIDE) -> Path:
    side = check_side(traffic_side)
    label = network_label(name)
    return cache_root() / f"{label}-{side}-{source_hash(name, side)}" / f"{label}.net.xml"


def netconvert_command(name: str | Path, traffic_side: str, output: Path) -> list[str]:
    """The netconvert command line that builds ``name`` for ``traffic_side`` into ``output``."""
    cmd = ["netconvert", "-c", str(source_dir(name) / CONFIG_NAME), "--output-file", str(output),
           "--no-warnings", "true", "--lefthand", "true" if check_side(traffic_side) == "left" else "false"]
    connections = side_connections(name, traffic_side)
    if connections is not None:
        cmd += ["--connection-files", str(connections)]
    return cmd


def build_network(name: str | Path, traffic_side: str = DEFAULT_TRAFFIC_SIDE) -> Path:
    """Path of the built ``.net.xml`` of network ``name`` driven on ``traffic_side``; runs netconvert
    only when not cached (each side has its own cache entry, so both coexist)."""
    target = cached_network_path(name, traffic_side)
    if target.is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{network_label(name)}.", suffix=".net.xml.tmp", dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    cmd = netconvert_command(name, traffic_side, tmp)
    try:
        try:
            result = subprocess.run(cmd, capture_output=True, text=True, check=False)
        except FileNotFoundError:
            raise NetworkError("netconvert is not on PATH (install eclipse-sumo)") from None
        if result.returncode != 0 or tmp.stat().st_size == 0:
            detail = (result.stderr or result.stdout).strip().splitlines()[-5:]
            raise NetworkError(f"netconvert failed on {source_dir(name) / CONFIG_NAME}: " + " | ".join(detail))
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()
    return target


@lru_cache(maxsize=16)
def _centre(net_path: str, mtime: float) -> tuple[float, float]:
    best: tuple[int, float, float] | None = None
    for _, elem in ET.iterparse(net_path, events=("end",)):
        if elem.tag == "junction" and elem.get("type") not in ("internal", "dead_end"):
            n_in = len((elem.get("incLanes") or "").split())
            if elem.get("id") == CENTRE_NODE:
                n_in = 1 << 30  # the named centre wins
            if best is None or n_in > best[0]:
                best = (n_in, float(elem.get("x")), float(elem.get("y")))
        elif elem.tag == "edge":
            elem.clear()
    if best is None:
        raise NetworkError(f"{net_path}: no junction found")
    return best[1], best[2]


def junction_centre(net_path: str | Path) -> tuple[float, float]:
    """(x, y) of the network's centre junction (``C``, else the one with most incoming lanes), network
    coordinates."""
    path = Path(net_path)
    return _centre(str(path), path.stat().st_mtime)


def centre_node(net):
    """The centre junction of a sumolib network: node ``C`` where it has one (every twin folder's
    junction, shipped or imported), else the non-dead-end node with most incoming normal edges. One rule
    for the world, the demand, the routes and the calibration, so that on a map of two equally busy
    junctions they all pick the same one."""
    if net.hasNode(CENTRE_NODE):
        return net.getNode(CENTRE_NODE)
    return max((n for n in net.getNodes() if n.getType() not in ("dead_end", "internal")),
               key=lambda n: len([e for e in n.getIncoming() if e.getFunction() in ("", "normal")]))
