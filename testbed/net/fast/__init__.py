"""The compiled release path of the UDP relay (``_release.c``), and whether this install has it.

``pip install`` (``./install.sh``) builds the extension from ``_release.c`` (setup.py's
``ext_modules``, optional: a machine without a C compiler still installs, and the relays keep
their pure-Python release). :func:`releaser_module` returns the module or None, and
:data:`UNAVAILABLE` says why it is missing, so a run can record which path sent its packets.
"""

from __future__ import annotations

from types import ModuleType

UNAVAILABLE: str | None = None
"""Why the compiled release path is missing (None: it is there)."""

try:
    from testbed.net.fast import _release
except ImportError as exc:  # not built: no compiler at install time, or a source tree never installed
    _release = None
    UNAVAILABLE = f"not built ({exc})"


def releaser_module() -> ModuleType | None:
    """The compiled ``_release`` module, or None where it was not built (see :data:`UNAVAILABLE`)."""
    return _release
