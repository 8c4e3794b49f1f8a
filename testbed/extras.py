"""The optional parts of the install, and the one line a command gives when its part is missing.

``pip install ldt-testbed`` is the core: links (``ldt link``), KPI checks (``ldt kpi``), reports
(``ldt report``) and object logs (``ldt twin load``). The rest comes in extras, so that someone
who wants the link emulator does not download torch and SUMO:

- ``twin``: the SUMO twin (``ldt twin record|show|bench``);
- ``agents``: the local driving agents (``ldt agents ...``): torch, bundles, and the twin;
- ``run``: whole runs (``ldt run``, ``ldt node``, ``ldt experiment``): zenoh, TUF, and the agents;
- ``cluster``: Ray, for ``--executor ray`` of the experiment matrix and the sweeps (``testbed.executors``
  asks for it when that option is given, not on the command's parser: the local executor needs none);
- ``all``: every one of them; ``dev``: the tests' tools (and d3rlpy, the baseline of ``ldt agents bench``).

A command module declares its extra on its parser (``set_defaults(extra="twin")``); the CLI asks
:func:`require` before the handler runs, so a missing part is one line naming what to install, before
any run folder is made, instead of a traceback from deep inside. ``EXTRAS`` lists, per extra, the
modules checked and the distribution that brings each: tests/test_extras.py holds it equal to
pyproject.toml's optional dependencies.
"""

from __future__ import annotations

import importlib.util

from testbed.errors import UserError

DIST = "ldt-testbed"

_TWIN = (("libsumo", "libsumo"), ("traci", "traci"), ("sumolib", "sumolib"), ("sumo", "eclipse-sumo"),
         ("numba", "numba"))
_AGENTS = _TWIN + (("torch", "torch"), ("safetensors", "safetensors"), ("cryptography", "cryptography"))
_RUN = _AGENTS + (("zenoh", "eclipse-zenoh"), ("tuf", "tuf"), ("rosbags", "rosbags"), ("asn1tools", "asn1tools"),
                  ("xxhash", "xxhash"), ("mcap", "mcap"), ("mcap_ros2", "mcap-ros2-support"),
                  ("foxglove", "foxglove-sdk"))

#: extra -> ((module, distribution), ...): what a command of that extra needs importable
EXTRAS: dict[str, tuple[tuple[str, str], ...]] = {
    "twin": _TWIN,
    "agents": _AGENTS,
    "run": _RUN,
    "cluster": (("ray", "ray"),),
    "dev": (("d3rlpy", "d3rlpy"),),
}


class MissingExtra(UserError):
    """A command needs a part of the install that is not there."""


def install_hint(extra: str) -> str:
    return f"pip install '{DIST}[{extra}]'"


def missing(extra: str) -> list[str]:
    """The modules of ``extra`` that cannot be imported (not installed), in ``EXTRAS`` order."""
    if extra not in EXTRAS:
        raise KeyError(f"unknown extra {extra!r}; known: {', '.join(EXTRAS)}")
    return [module for module, _ in EXTRAS[extra] if not _importable(module)]


def _importable(module: str) -> bool:
    # find_spec looks for the module without importing it (torch alone takes seconds to import);
    # a module set to None in sys.modules is one the interpreter was told not to import
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(extra: str | None, command: str) -> None:
    """Raise :class:`MissingExtra` (exit 2, one line) when ``command`` needs ``extra`` and a module of
    it is not installed; ``None`` (a core command) needs nothing."""
    if extra is None:
        return
    absent = missing(extra)
    if absent:
        # a core install misses ten modules of `run`: three of them say enough, the line stays short
        names = ", ".join(absent) if len(absent) <= 3 else f"{', '.join(absent[:3])} and {len(absent) - 3} more"
        raise MissingExtra(f"{command} needs the '{extra}' extra ({names} not installed): {install_hint(extra)}")


def extra_of_module(name: str | None) -> str | None:
    """The smallest extra that brings module ``name`` (``torch.nn`` -> ``agents``), or None for a module no
    extra brings: how the CLI words an optional import that a command did not declare."""
    top = (name or "").split(".")[0]
    for extra, modules in EXTRAS.items():
        if any(module == top for module, _ in modules):
            return extra
    return None


def from_import_error(exc: ModuleNotFoundError, command: str) -> MissingExtra | None:
    """``exc`` as the one line of :func:`require` when the module it misses belongs to an extra, else None
    (a module missing from the core install is a broken install: its traceback stays)."""
    extra = extra_of_module(exc.name)
    if extra is None:
        return None
    return MissingExtra(f"{command} needs the '{extra}' extra ({exc.name.split('.')[0]} not installed): "
                        f"{install_hint(extra)}")
