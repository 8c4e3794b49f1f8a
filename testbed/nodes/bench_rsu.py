"""The V2I bench's RSU, in a process of its own (``python -m testbed.nodes.bench_rsu``).

``ldt run`` puts the RSU and every CAV in processes of their own; the bench
does the same for the RSU, so that the CAVs' receive paths (their zenoh
callbacks, the downloaders' hashing and copying) do not take the GIL from the
RSU's queryable while it answers. With the RSU in the bench's own process the
relay's queue ran dry for a few milliseconds at a time in the middle of a
download (on a 2-core host; docs/nodes.md): the downloads measured the GIL,
not the link.

It serves what ``ldt run``'s RSU serves, through the same code: one peer
session listening on the endpoints it is given (CP on the low-latency
transport when asked), bundles from an ``AgentStore`` through
``rsu_node.answer_agents``, and a CP publisher declared as the RSU node
declares it. What it publishes is driven by the bench, one JSON command a
line on stdin, one JSON answer a line on stdout:

* ``{"op": "hello"}``: one 16-byte message on the CP key (the bench checks
  that a new CAV session hears the RSU); answers ``{"ok": true}``.
* ``{"op": "cp", "objects": k, "rate_hz": r, "messages": m}``: ``m`` CP
  messages of ``k`` objects at ``r`` Hz, each stamped right before its put
  on the CP key and then put on the direct mirror key (``cp/direct``), as the
  RSU node does; answers ``{"first_seq", "last_seq", "bytes", "t0_ns",
  "t1_ns"}``.
* ``{"op": "stop"}`` or the end of stdin: close and exit 0.

With issue 17's security on (the bench's ``--security on``) it is started with
the closed bus's credentials (``--bus-certs``, ``--secrets``: its certificate
and key of the bench's run CA, its password, its listeners' dictionary;
``--acl``: the access control its listeners enforce, ``bus.access_control``
of the bench's plan) and an RSU's CP signing key and certificate
(``--cp-key``, ``--cp-cert``): it then signs each message after its stamp,
as ``rsu_logic`` does, and serves the store's TUF metadata beside the
bundles. Without them its session is open and its CP plain.

A malformed command is answered ``{"error": "..."}`` and the process goes on.
SIGTERM, SIGINT or the bench's death (``PR_SET_PDEATHSIG``) close the session
and end it.
"""

from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from testbed.bundles.store import AgentStore
from testbed.interrupts import raise_interrupt
from testbed.nodes import bus, pki
from testbed.nodes import cp_message as cpm
from testbed.nodes.cp_auth import CpSigner, load_signer
from testbed.nodes.runtime import die_with_parent

RSU_ID = "bench"  # the bench RSU's id in every key expression (``bus.K``)
RSU_NUMERIC_ID = 1  # its id in the CP header (``objects_message``), bound to its key by its CP certificate


def objects_message(k: int, seq: int, rng: np.random.Generator) -> cpm.CpMessage:
    """A CP message with ``k`` car-sized objects at random places around the RSU."""
    from testbed.twin.frame import PerceivedFrame

    f = PerceivedFrame(t=seq * 0.1, frame=seq, rsu_id=RSU_ID, track_id=np.arange(k), category=np.zeros(k, np.int8),
                       length=np.full(k, 4.5), width=np.full(k, 1.8), x=rng.uniform(-30, 30, k),
                       y=rng.uniform(-30, 30, k), yaw=rng.uniform(-3, 3, k), v=np.full(k, 5.0), v_lon=np.full(k, 5.0),
                       v_lat=np.zeros(k))
    return cpm.from_perceived(f, rsu_id=RSU_NUMERIC_ID, seq=seq, origin_xy=(0.0, 0.0))


class BenchRsu:
    def __init__(self, store_dir: Path, chunk_kib: int, listen: list[str], lowlatency: bool,
                 signer: CpSigner | None = None) -> None:
        from testbed.nodes.rsu_node import answer_agents

        self.store = AgentStore(store_dir, chunk_size=chunk_kib * 1024)
        self.store.prefetch(self.store.names)
        self.session = bus.peer(listen, lowlatency=lowlatency)
        prefix = bus.K.agents(RSU_ID) + "/"
        self.queryable = self.session.declare_queryable(prefix + "**",
                                                        lambda q: answer_agents(self.store, q, prefix))
        # as the RSU node: the CAVs' key, and the direct path's mirror put right after it
        self.pub = bus.datagram_publisher(self.session, bus.K.cp(RSU_ID))
        self.mirror = bus.datagram_publisher(self.session, bus.K.cp_direct(RSU_ID))
        self.rng = np.random.default_rng(1)
        self.seq = 0
        self.signer = signer

    def cp(self, objects: int, rate_hz: float, messages: int) -> dict[str, Any]:
        if not (1 <= objects <= 10_000 and 0 < rate_hz <= 10_000 and 1 <= messages <= 1_000_000):
            raise ValueError(f"cp: objects {objects}, rate_hz {rate_hz}, messages {messages} out of range")
        period = 1.0 / rate_hz
        first = self.seq + 1
        nbytes = 0
        t0 = time.time_ns()
        start = time.monotonic()
        for j in range(messages):
            time.sleep(max(0.0, start + j * period - time.monotonic()))
            self.seq += 1
            buf = cpm.encode(objects_message(objects, self.seq, self.rng), signed=self.signer is not None)
            if self.signer is not None:
                self.signer.warm()  # as rsu_logic: the signature inside the latency is the warm one
            cpm.stamp(buf, time.time_ns())
            if self.signer is not None:
                self.signer.sign_into(buf)  # after the stamp: the signature covers it
            nbytes = len(buf)
            data = bytes(buf)
            self.pub.put(data)
            self.mirror.put(data)
        return {"first_seq": first, "last_seq": self.seq, "bytes": nbytes, "t0_ns": t0, "t1_ns": time.time_ns()}

    def handle(self, line: str) -> dict[str, Any] | None:
        """The answer to one command line; None for ``stop``."""
        try:
            cmd = json.loads(line)
            op = cmd["op"]
            if op == "stop":
                return None
            if op == "hello":
                self.pub.put(bytes(16))
                return {"ok": True}
            if op == "cp":
                return self.cp(int(cmd["objects"]), float(cmd["rate_hz"]), int(cmd["messages"]))
            return {"error": f"unknown op {op!r} (hello, cp, stop)"}
        except (ValueError, KeyError, TypeError) as exc:
            return {"error": f"bad command {line.strip()[:200]!r}: {exc!r}"}

    def close(self) -> None:
        self.queryable.undeclare()
        self.pub.undeclare()
        self.mirror.undeclare()
        self.session.close()


def _say(obj: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m testbed.nodes.bench_rsu", description=__doc__.split("\n")[0])
    ap.add_argument("--store", type=Path, required=True, help="folder of signed bundles")
    ap.add_argument("--chunk-kib", type=int, default=256)
    ap.add_argument("--listen", action="append", required=True, help="zenoh endpoint (repeatable)")
    ap.add_argument("--lowlatency", action="store_true", help="offer zenoh's low-latency transport (CP)")
    ap.add_argument("--bus-certs", type=Path, help="closed bus: the folder of the run CA's certificates")
    ap.add_argument("--secrets", type=Path, help="closed bus: the secrets folder of its key and password")
    ap.add_argument("--acl", type=Path, help="closed bus: a JSON file of the access control its listeners enforce")
    ap.add_argument("--cp-key", type=Path, help="signed CP: its signing key (PEM)")
    ap.add_argument("--cp-cert", type=Path, help="signed CP: its certificate (PEM)")
    args = ap.parse_args(argv)
    closed = (args.bus_certs, args.secrets, args.acl)
    if any(closed) and not all(closed):
        ap.error("a closed bus needs --bus-certs, --secrets and --acl together")
    if (args.cp_key is None) != (args.cp_cert is None):
        ap.error("signed CP needs --cp-key and --cp-cert together")
    if all(closed):  # every session this process opens presents these credentials
        creds = pki.credentials(pki.RunSecrets(args.secrets), args.bus_certs, pki.identity_name("rsu", RSU_ID))
        bus.use_identity(bus.Identity(creds, json.loads(args.acl.read_text(encoding="utf-8"))))
    signer = load_signer(args.cp_key, args.cp_cert) if args.cp_key is not None else None
    die_with_parent()  # SIGTERM, and with it SIGINT, end it as Ctrl-C would: the session is closed
    signal.signal(signal.SIGTERM, raise_interrupt)
    sys.setswitchinterval(0.0005)
    rsu = BenchRsu(args.store, args.chunk_kib, args.listen, args.lowlatency, signer)
    gc.freeze()  # what it built to get here lives for the bench: no collector pass walks it (runtime.GcWatch)
    try:
        _say({"event": "ready", "agents": list(rsu.store.names)})
        for line in sys.stdin:
            if not line.strip():
                continue
            answer = rsu.handle(line)
            if answer is None:
                break
            _say(answer)
    except KeyboardInterrupt:
        pass
    finally:
        rsu.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
