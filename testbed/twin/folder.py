"""Twin folders: one form for the shipped intersections and for imported ones (``ldt twin import``).

A twin folder is a directory holding::

    DIR/twin.yaml          the twin profile (the schema of profiles/twin/*.yaml, validated on load)
    DIR/build.netccfg      the network: netconvert's configuration and the plain XML it names
    DIR/*.nod.xml ...      (testbed.twin.network builds it per traffic side, cached)
    DIR/discovered.yaml    what was read off the built network: the junction, approaches, movements,
                           signals, crosswalks, speed limits, traffic side (testbed.twin.importer)
    DIR/sources/           the map it came from (.osm / .xodr / .net.xml), as given (imported twins)

The profile's ``network`` is ``.`` (this folder) in an imported twin. A shipped twin folder
(``testbed/twin/networks/intersection-N/``) holds its network sources as before and its
``twin.yaml`` is the shipped profile ``profiles/twin/intersection-N.yaml`` (a link to it, so that
the variants' ``base: intersection-N`` and every reader of that path see one file); its
``network`` is the folder's name, looked up like any network.

Every command that takes ``--intersection N`` also takes ``--twin DIR``; ``twin_ref`` turns
either into the one reference the rest of the code passes on (``intersection-N`` or the folder's
``twin.yaml``), and ``profile_path_of`` is where a folder becomes its profile. This module sits
below ``traffic`` and ``world`` and imports neither.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from testbed.errors import UserError

TWIN_PROFILE = "twin.yaml"
DISCOVERED = "discovered.yaml"
SOURCES = "sources"
#: the profile's ``network`` value that means "the network in this twin folder"
HERE = "."
SHIPPED_DIR = Path(__file__).resolve().parent / "networks"


class TwinFolderError(UserError):
    """A folder given as a twin is not one, or both --intersection and --twin were given."""


def is_twin_folder(path: str | Path) -> bool:
    """True when ``path`` is a directory holding a ``twin.yaml``."""
    p = Path(path)
    return p.is_dir() and (p / TWIN_PROFILE).is_file()


def check_twin_folder(path: str | Path) -> Path:
    """``path`` as a twin folder, or a one-line error that says what is missing and how to make one."""
    p = Path(path).expanduser()
    if not p.exists():
        raise TwinFolderError(f"twin folder {str(p)!r} does not exist (make one with: ldt twin import MAP --out DIR)")
    if not p.is_dir():
        raise TwinFolderError(f"{str(p)!r} is not a twin folder: it is a file; --twin takes the folder "
                              f"(holding {TWIN_PROFILE}); a profile file goes to --intersection")
    if not (p / TWIN_PROFILE).is_file():
        raise TwinFolderError(f"{str(p)!r} is not a twin folder: it has no {TWIN_PROFILE} "
                              f"(make one with: ldt twin import MAP --out DIR)")
    return p


def profile_path_of(ref: str | Path) -> str | Path:
    """A twin folder -> its ``twin.yaml``; anything else unchanged (a profile name or file)."""
    if isinstance(ref, (str, Path)) and str(ref) and is_twin_folder(ref):
        return Path(ref) / TWIN_PROFILE
    return ref


def shipped_twin_folder(number: int) -> Path:
    """The shipped twin folder of intersection ``number``."""
    return SHIPPED_DIR / f"intersection-{int(number)}"


def shipped_twin_folders() -> list[Path]:
    """Every shipped twin folder (``testbed/twin/networks/*`` with a ``twin.yaml``)."""
    return sorted(p for p in SHIPPED_DIR.iterdir() if is_twin_folder(p)) if SHIPPED_DIR.is_dir() else []


def network_dir_of(profile_source: str | Path, network: str) -> Path | None:
    """The network folder a profile's ``network`` value names when it is a path (``.``, ``./x``,
    ``a/b``; relative to the profile's folder), else None: a network name."""
    if network != HERE and not network.startswith(("./", "../", "/", "~")) and "/" not in network:
        return None
    p = Path(network).expanduser()
    return p if p.is_absolute() else Path(profile_source).parent / p


def twin_ref(intersection: Any = None, twin: str | Path | None = None, *, required: bool = True) -> str | None:
    """The twin an ``--intersection N`` / ``--twin DIR`` pair names, as the one reference the rest of the code
    takes: ``intersection-N`` (or a profile name/path given to --intersection), or ``DIR/twin.yaml``.
    Both given, or neither when ``required``, is an error; a ``--twin`` that is not a twin folder too."""
    if intersection is not None and twin is not None:
        raise TwinFolderError("give --intersection or --twin, not both")
    if twin is not None:
        return str(check_twin_folder(twin) / TWIN_PROFILE)
    if intersection is None:
        if required:
            raise TwinFolderError("a twin is required: --intersection N (a shipped one) or --twin DIR "
                                  "(a twin folder, e.g. from ldt twin import)")
        return None
    if isinstance(intersection, bool):
        raise TwinFolderError(f"intersection {intersection!r}: expected a number, a profile name or a twin folder")
    if isinstance(intersection, int) or (isinstance(intersection, str) and intersection.isdigit()):
        return f"intersection-{int(intersection)}"
    return str(profile_path_of(intersection))


def args_twin(args: Any, *, required: bool = True) -> str | None:
    """``twin_ref`` of a parsed command line's ``--intersection`` / ``--twin`` (the one place they meet)."""
    return twin_ref(getattr(args, "intersection", None), getattr(args, "twin", None), required=required)


def add_twin_option(parser: Any) -> None:
    """Add ``--twin DIR`` beside a parser's ``--intersection``."""
    parser.add_argument("--twin", metavar="DIR",
                        help="a twin folder (from ldt twin import, or a shipped one); instead of --intersection")
