"""The stand-in node of ``tests/security/test_node_secrets.py``: ``python -m tests.security.node_standin
CERTS TLS UDP``, started as root with its secrets socket (``pki.SECRETS_FD_ENV``); it drops to uid
65534 before the node's code path runs (that test's docstring says why)."""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

UID = 65534
NAME = "rsu.rsu-1"


def standin_main(argv: list[str]) -> int:
    """A node that gets its bus secrets on the orchestrator's socket, opens a listening session with
    them, says ``ready <pid>`` and waits for its stdin to close."""
    from testbed.nodes import bus, pki

    certs, tls, udp = argv[:3]
    os.setgroups([])
    os.setresgid(UID, UID, UID)
    os.setresuid(UID, UID, UID)
    ctypes.CDLL(None).prctl(4, 1, 0, 0, 0)  # PR_SET_DUMPABLE 1: as a process this uid started itself
    held = pki.take_node_secrets()  # the node's code path (runtime.NodeContext)
    bus.use_identity(bus.Identity(pki.credentials(held, Path(certs), NAME)))
    session = bus.peer([tls, udp])
    print(f"ready {os.getpid()}", flush=True)
    sys.stdin.read()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(standin_main(sys.argv[1:]))
