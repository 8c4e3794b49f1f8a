"""Bounded services: a flood of capacity-probe or agents queries cannot starve the RSU's CP.

The attack (issue 17): from one unprivileged zenoh client, 6 probe queries raised the RSU's
world-to-send p99 from 17 to 199 ms; the probe threads outlived their ``seconds`` and the node's
stop. The old ``RsuNode._on_probe`` accepted every query (a reply ``ok`` and a thread each), cut
``seconds`` at 30 and ``mbps`` at 10,000 (``nan`` passed its ``min``, ``mbps=0`` raised in the
thread) and its sender busy-waited between messages, with no deadline other than its message
count and no look at the node's stop; ``_on_agents`` answered every query.

Here the RSU's own probe and queryable code runs (``RsuNode._on_probe``, ``_probe``,
``_on_agents``, ``_end_probes``) on a real zenoh session, with stand-in queries; only the node's
constructor is skipped (no twin, store or world needed): ``bare_rsu`` sets what those methods use.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from testbed.nodes import bus
from testbed.nodes import cp_message as cpm
from testbed.nodes.bench_rsu import objects_message
from testbed.nodes.limits import RsuServices
from testbed.nodes.rsu_node import PROBE_PAYLOAD, RsuNode
from testbed.runs.plan import LimitsPlan
from testbed.runs.tables import Table
from tests.waiting import wait_until

RSU = "rsu1"


#: ``security.limits`` as the plan carries it, with bounds small enough for a test
Limits = functools.partial(LimitsPlan, queries_concurrent=4, queries_per_client=2, queries_per_s=1000.0,
                           queries_burst=100)


@dataclass
class FakeQuery:
    """What the RSU's callbacks use of a ``zenoh.Query``; the answer is recorded."""

    key_expr: str
    parameters: dict = field(default_factory=dict)
    source_info: None = None
    ok: bytes | None = None
    err: str | None = None
    answered: threading.Event = field(default_factory=threading.Event)

    def reply(self, key, data: bytes) -> None:  # noqa: ANN001
        self.ok = bytes(data)
        self.answered.set()

    def reply_err(self, message: str) -> None:
        self.err = message
        self.answered.set()


def bare_rsu(run_dir, session, limits: Limits, store=None, rsu: str = RSU, clients=None,  # noqa: ANN001
             shared: bool = True) -> RsuNode:
    """An RsuNode with what its probe and agents code uses, without its twin, store or world.
    ``clients``: its CAVs, each served on keys of its own (``RsuNode.declare_services``); ``shared``:
    the bounds hold in total too (``security.bus: open``), as ``RsuNode.__init__`` decides."""
    node = RsuNode.__new__(RsuNode)
    node.ctx = SimpleNamespace(id=rsu, stop=threading.Event(), log=logging.getLogger("test-rsu"))
    node.cav_ids = tuple(clients or ())
    node.session = session
    node.store = store
    node.served = Table(run_dir, "agent_served", RSU)
    node.refusals = Table(run_dir, "rsu_refused", RSU)
    node.services = RsuServices(limits, time.monotonic(), clients=clients, shared=shared)
    node.probes = []
    node._probe_stop = threading.Event()
    node._probes_lock = threading.Lock()
    node._refused_at = time.monotonic()
    return node


def probe_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("probe-") and t.is_alive()]


@pytest.fixture
def session():
    s = bus.peer([bus.endpoint("tcp", bus.free_port())])
    yield s
    s.close()


def refused_rows(node: RsuNode) -> pd.DataFrame:
    node._count_refusals(time.monotonic(), force=True)
    return pd.read_parquet(node.refusals.close())


def test_a_probe_flood_runs_one_probe_within_its_caps_refuses_the_rest_and_cp_goes_on(tmp_path, session) -> None:
    """7 probe queries (one asking for 1e6 s at 1e6 Mbps, 6 under other names): one runs, cut to the
    scenario's 1 s at 60 Mbps; 6 get an error at once and are counted; while it runs, the CP frames
    of this process keep their world-to-send time (the old sender's busy wait held the GIL)."""
    node = bare_rsu(tmp_path, session, Limits())
    got = []
    sub = session.declare_subscriber(bus.K.probe_data(RSU, "**"), lambda s: got.append(len(s.payload.to_bytes())))
    before = set(probe_threads())
    big = FakeQuery(bus.K.probe(RSU), {"cav": "cav1", "seconds": "1e6", "mbps": "1e6"})
    flood = [FakeQuery(bus.K.probe(RSU), {"cav": f"h{i}", "seconds": "30", "mbps": "10000"}) for i in range(6)]
    t0 = time.monotonic()
    node._on_probe(big)
    for q in flood:
        node._on_probe(q)
    assert big.ok == b"ok seconds=1 mbps=60" and big.err is None
    assert all(q.ok is None and q.err.startswith("refused (total)") for q in flood)
    assert len(set(probe_threads()) - before) == 1

    # the RSU's CP work, frame by frame, while the probe runs: encode, stamp (world-to-send, as cp_tx)
    rng = np.random.default_rng(3)
    world_to_send = []
    for k in range(15):
        due = t0 + 0.05 * k
        time.sleep(max(0.0, due - time.monotonic()))
        buf = cpm.encode(objects_message(10, k + 1, rng))
        cpm.stamp(buf, time.time_ns())
        world_to_send.append((time.monotonic() - due) * 1e3)
    # with 6 busy-waiting senders sharing the GIL (the old code), a frame waited ~5 ms per switch
    # for each of them: p99 199 ms in the RSU; bound: 10x the 5 ms switch interval
    assert np.percentile(world_to_send, 99) < 50.0, world_to_send

    wait_until(lambda: not (set(probe_threads()) - before), 1.0 + 3.0, "the probe thread to end after its 1 s")
    sub.undeclare()
    n_max = int(1.0 / (PROBE_PAYLOAD * 8 / 60e6))  # 1 s at 60 Mbit/s: 6,250 messages
    assert 0 < len(got) <= n_max and set(got) == {PROBE_PAYLOAD}
    assert node.services.probe.running == 0
    rows = refused_rows(node)
    assert set(rows["service"]) == {"probe"} and set(rows["reason"]) == {"total"}
    assert rows["refused"].sum() == 6 and set(rows["client"]) == {f"h{i}" for i in range(6)}


def test_the_probe_duty_refuses_probes_back_to_back(tmp_path, session) -> None:
    """One client that asks again as soon as its probe ends gets refused (rate): probes run at most
    ``probe_duty`` of the time after the first (the old code ran one after another for ever)."""
    node = bare_rsu(tmp_path, session, Limits(probe_max_s=0.2, probe_duty=0.01))
    first = FakeQuery(bus.K.probe(RSU), {"cav": "h1", "seconds": "0.2"})
    node._on_probe(first)
    assert first.ok is not None
    wait_until(lambda: node.services.probe.running == 0, 3.0, "the first probe to end")
    again = FakeQuery(bus.K.probe(RSU), {"cav": "h2", "seconds": "0.2"})
    node._on_probe(again)
    assert again.err.startswith("refused (rate)")
    assert list(refused_rows(node)[["client", "reason", "refused"]].itertuples(index=False, name=None)) == \
        [("h2", "rate", 1)]


@pytest.mark.parametrize("params, what", [
    ({"cav": "cav1", "mbps": "0"}, "mbps"),  # the old thread raised ZeroDivisionError after its "ok"
    ({"cav": "cav1", "seconds": "nan"}, "seconds"),  # the old min(30, nan) made it 30 s
    ({"cav": "**"}, "cav"),  # the old code declared a publisher on a wildcard: every CAV's probe key
])
def test_bad_probe_parameters_get_an_error_reply_and_no_thread(tmp_path, session, params, what) -> None:
    node = bare_rsu(tmp_path, session, Limits())
    before = set(probe_threads())
    q = FakeQuery(bus.K.probe(RSU), params)
    node._on_probe(q)
    assert q.ok is None and q.err.startswith("refused (bad_request)") and what in q.err
    assert set(probe_threads()) == before
    assert list(refused_rows(node)["reason"]) == ["bad_request"]


def test_a_probe_ends_at_the_nodes_stop_within_the_stop_budget(tmp_path, session) -> None:
    """A probe of 30 s (allowed here) ends at the node's stop, and no probe starts after it: the old
    sender looked at nothing but its message count, so the node needed SIGTERM."""
    node = bare_rsu(tmp_path, session, Limits(probe_max_s=30.0))
    q = FakeQuery(bus.K.probe(RSU), {"cav": "cav1", "seconds": "30"})
    node._on_probe(q)
    assert q.ok == b"ok seconds=30 mbps=60"
    wait_until(lambda: node.services.probe.running == 1 and probe_threads(), 2.0, "the probe to run")
    assert node._end_probes(time.monotonic() + 2.0) == []  # runtime.STOP_BUDGET_S
    assert not probe_threads() and node.services.probe.running == 0
    late = FakeQuery(bus.K.probe(RSU), {"cav": "cav2"})
    node._on_probe(late)
    assert late.err.startswith("refused (stopping)")


class SlowStore:
    """An agent store whose answers wait until released: queries pile up as in a flood."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.inside = 0
        self.lock = threading.Lock()

    def answer(self, path: str) -> bytes:
        with self.lock:
            self.inside += 1
        self.release.wait(10.0)
        return b"chunk"


def test_agents_queries_are_bounded_per_client_and_in_total(tmp_path, session) -> None:
    """10 queries at once, 6 under one name and 4 under others: 2 per client and 4 in all are
    answered, the rest refused at once (the old ``_on_agents`` took every one)."""
    store = SlowStore()
    node = bare_rsu(tmp_path, session, Limits(queries_concurrent=4, queries_per_client=2), store=store)
    prefix = bus.K.agents(RSU) + "/"
    queries = [FakeQuery(prefix + "a/chunk/0", {"cav": "h1"}) for _ in range(6)] + \
        [FakeQuery(prefix + "a/chunk/0", {"cav": f"g{i}"}) for i in range(4)]
    threads = [threading.Thread(target=node._on_agents, args=(q,)) for q in queries]
    for t in threads[:6]:
        t.start()
    wait_until(lambda: sum(q.answered.is_set() for q in queries[:6]) == 4 and store.inside == 2, 5.0,
               "h1's 2 queries in, its other 4 refused")
    for t in threads[6:]:
        t.start()
    wait_until(lambda: sum(q.answered.is_set() for q in queries[6:]) == 2 and store.inside == 4, 5.0,
               "2 more clients in, the total reached, 2 refused")
    store.release.set()
    for t in threads:
        t.join(10.0)
    answered = [q for q in queries if q.ok == b"chunk"]
    refused = [q for q in queries if q.err is not None]
    assert len(answered) == 4 and len(refused) == 6
    assert sorted(q.err.split(":")[0] for q in refused) == ["refused (per_client)"] * 4 + ["refused (total)"] * 2
    assert node.services.agents.running == 0
    rows = refused_rows(node)
    assert dict(zip(rows["reason"], rows.groupby("reason")["refused"].transform("sum"))) == \
        {"per_client": 4, "total": 2}
    assert len(pd.read_parquet(node.served.close())) == 4  # the answered ones, as before
