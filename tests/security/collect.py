"""The attack tests' shared parts: what a subscriber received, and sessions tried without credentials."""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from pathlib import Path

import zenoh

from testbed.nodes import bus, pki


def collector() -> tuple[Callable, Callable[[], list[bytes]]]:
    """A subscriber callback and a reader of every payload it got so far (zenoh calls back on its own
    threads, so the list is read under a lock)."""
    got: list[bytes] = []
    lock = threading.Lock()

    def on(sample) -> None:  # noqa: ANN001 - a zenoh.Sample
        with lock:
            got.append(sample.payload.to_bytes())

    def now() -> list[bytes]:
        with lock:
            return list(got)
    return on, now


def sessions_without_credentials(endpoints: Mapping[str, str], tmp_path: Path,
                                 keep: list) -> dict[tuple[str, str], zenoh.Session]:
    """Try each endpoint with no identity, with another run's credentials for ``cav.cav-1`` and, on a
    ``tls/`` one, as plain TCP; the sessions that opened, by (endpoint name, how), also go to ``keep``
    (the caller closes them)."""
    opened: dict[tuple[str, str], zenoh.Session] = {}
    with pki.RunSecrets(tmp_path / "other-secrets") as other:
        other.dir.mkdir(mode=0o700)
        pki.issue(["cav.cav-1"], other, tmp_path / "other-certs", valid_s=600)
        foreign = bus.Identity(pki.credentials(other, tmp_path / "other-certs", "cav.cav-1"))
        for what, ep in endpoints.items():
            tries = [("none", None, ep), ("foreign", foreign, ep)]
            if ep.startswith("tls/"):
                tries.append(("plain tcp", None, "tcp/" + ep.removeprefix("tls/")))
            for how, ident, endpoint in tries:
                bus.use_identity(ident)
                try:
                    s = bus.client_via(endpoint, timeout_ms=300)
                except zenoh.ZError:
                    continue
                finally:
                    bus.use_identity(None)
                keep.append(s)
                opened[(what, how)] = s
    return opened
