"""The RSU's service bounds (testbed.nodes.limits): admission by concurrency, rate and parameters,
with an injected clock."""

from __future__ import annotations

import copy
import dataclasses
import functools
import threading

import pytest

from testbed.errors import ProfileError, UserError
from testbed.nodes.limits import (
    ANONYMOUS,
    INVALID,
    OVERFLOW,
    Limiter,
    ProbeRequest,
    Refused,
    RsuServices,
    ServiceBounds,
    Ticket,
    client_name,
    parse_probe,
    probe_due,
)
from testbed.runs.plan import LimitsPlan
from testbed.runs.scenario import load_scenario, parse_scenario

#: ``security.limits`` as the plan carries it, with bounds small enough for a test
Limits = functools.partial(LimitsPlan, queries_concurrent=4, queries_per_client=2, queries_per_s=100.0,
                           queries_burst=10)


def test_concurrency_is_bounded_per_client_and_in_total_and_freed_on_release() -> None:
    lim = Limiter("q", ServiceBounds(concurrent=3, per_client=2, rate_per_s=1e6, burst=1e6), now=0.0)
    a1, a2 = lim.admit("a", 0.0), lim.admit("a", 0.0)
    assert isinstance(a1, Ticket) and isinstance(a2, Ticket)
    a3 = lim.admit("a", 0.0)
    assert isinstance(a3, Refused) and a3.reason == "per_client"
    b1 = lim.admit("b", 0.0)
    assert isinstance(b1, Ticket)
    c1 = lim.admit("c", 0.0)  # a third name does not get past the total
    assert isinstance(c1, Refused) and c1.reason == "total"
    assert lim.running == 3 and lim.refused == 2
    lim.release(a1)
    assert isinstance(lim.admit("c", 0.0), Ticket)
    assert lim.drain() == [("a", "per_client", 1), ("c", "total", 1)]
    assert lim.drain() == []  # handed out once


def test_release_twice_is_a_bug() -> None:
    lim = Limiter("q", ServiceBounds(1, 1, 1.0, 1.0), now=0.0)
    t = lim.admit("a", 0.0)
    lim.release(t)
    with pytest.raises(ValueError, match="holds no slot"):
        lim.release(t)


def test_the_bucket_refills_at_its_rate_and_never_above_its_burst() -> None:
    lim = Limiter("q", ServiceBounds(concurrent=100, per_client=100, rate_per_s=2.0, burst=3.0), now=10.0)
    got = [lim.admit("a", 10.0) for _ in range(4)]
    assert [isinstance(g, Ticket) for g in got] == [True, True, True, False]
    assert got[3].reason == "rate"
    assert isinstance(lim.admit("a", 10.5), Ticket)  # 0.5 s at 2/s: one token
    assert isinstance(lim.admit("a", 10.5), Refused)
    # a long quiet spell refills to the burst, not beyond
    assert [isinstance(lim.admit("a", 1000.0), Ticket) for _ in range(4)] == [True, True, True, False]
    # a clock that goes back refills nothing
    assert isinstance(lim.admit("a", 5.0), Refused)


def test_a_probe_costs_its_seconds_so_duty_bounds_the_share_of_time_probes_run() -> None:
    svc = RsuServices(Limits(probe_max_s=1.0, probe_duty=0.1), now=0.0)
    first = svc.admit_probe({"cav": "cav1", "seconds": "1", "mbps": "60"}, 0.0)
    assert isinstance(first, tuple)
    svc.probe.release(first[1])
    again = svc.admit_probe({"cav": "cav1", "seconds": "1"}, 1.0)  # 1 s later: 0.1 s of probe refilled
    assert isinstance(again, Refused) and again.reason == "rate"
    later = svc.admit_probe({"cav": "cav1", "seconds": "1"}, 10.0)  # 10 s at 0.1: a whole probe again
    assert isinstance(later, tuple)


def test_forged_names_cannot_grow_the_state_they_share_the_overflow_client() -> None:
    lim = Limiter("q", ServiceBounds(concurrent=1000, per_client=1, rate_per_s=1e6, burst=1e6), now=0.0,
                  max_clients=3)
    tickets = [lim.admit(f"n{i}", 0.0) for i in range(10)]
    assert [t.client for t in tickets if isinstance(t, Ticket)] == ["n0", "n1", "n2", OVERFLOW]
    assert len(lim._known) == 3
    assert ({c for c, _, _ in lim.drain()}) == {OVERFLOW}


def test_a_closed_limiter_refuses_everything() -> None:
    lim = Limiter("q", ServiceBounds(5, 5, 1e6, 1e6), now=0.0)
    lim.close()
    r = lim.admit("a", 0.0)
    assert isinstance(r, Refused) and r.reason == "stopping" and "stopping" in r.message()


def test_concurrent_admissions_from_many_threads_never_pass_the_total() -> None:
    lim = Limiter("q", ServiceBounds(concurrent=5, per_client=5, rate_per_s=1e9, burst=1e9), now=0.0)
    peak = []
    lock = threading.Lock()
    running = [0]

    def worker(i: int) -> None:
        for _ in range(200):
            t = lim.admit(f"c{i % 3}", 0.0)
            if isinstance(t, Ticket):
                with lock:
                    running[0] += 1
                    peak.append(running[0])
                with lock:
                    running[0] -= 1
                lim.release(t)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert max(peak) <= 5 and lim.running == 0


@pytest.mark.parametrize("raw, name", [("cav1", "cav1"), ("", ANONYMOUS), (None, ANONYMOUS), ("**", INVALID),
                                       ("a/b", INVALID), ("x" * 5000, INVALID), ("..", INVALID)])
def test_client_names(raw, name) -> None:
    assert client_name(raw) == name


def test_a_probe_is_clamped_to_the_scenarios_caps() -> None:
    assert parse_probe({"cav": "cav1", "seconds": "1e6", "mbps": "1e6"}, 1.0, 60.0) == \
        ProbeRequest(cav="cav1", seconds=1.0, mbps=60.0, clamped=True)
    assert parse_probe({"cav": "cav1", "seconds": "0.5", "mbps": "20"}, 1.0, 60.0) == \
        ProbeRequest(cav="cav1", seconds=0.5, mbps=20.0, clamped=False)


@pytest.mark.parametrize("params, what", [
    ({"cav": "cav1", "mbps": "0"}, "mbps"),          # the old sender divided by it
    ({"cav": "cav1", "seconds": "nan"}, "seconds"),  # min(30, nan) was 30 in the old code
    ({"cav": "cav1", "mbps": "inf"}, "mbps"),
    ({"cav": "cav1", "seconds": "-1"}, "seconds"),
    ({"cav": "cav1", "seconds": "soon"}, "seconds"),
    ({"cav": "**"}, "cav"),                          # a wildcard in the probe's data key
    ({}, "cav"),
])
def test_bad_probe_parameters_are_refused_with_their_name(params, what) -> None:
    with pytest.raises(ValueError, match=what):
        parse_probe(params, 1.0, 60.0)
    svc = RsuServices(Limits(), now=0.0)
    r = svc.admit_probe(params, 0.0)
    assert isinstance(r, Refused) and r.reason == "bad_request" and what in r.detail


def test_a_scenario_without_a_probe_refuses_every_probe() -> None:
    svc = RsuServices(Limits(probe_max_s=0.0), now=0.0)
    r = svc.admit_probe({"cav": "cav1"}, 0.0)
    assert isinstance(r, Refused) and r.reason == "disabled"


def test_query_clients_and_refusal_rows() -> None:
    svc = RsuServices(Limits(queries_concurrent=4, queries_per_client=2), now=0.0)
    held = [svc.admit_query({"cav": "cav1"}, None, 0.0) for _ in range(3)]
    assert [isinstance(h, Ticket) for h in held] == [True, True, False]
    src = svc.admit_query({}, "a" * 32, 0.0)  # no name: the session id it sent
    assert isinstance(src, Ticket) and src.client == "a" * 32
    anon = svc.admit_query({}, None, 0.0)
    assert isinstance(anon, Ticket) and anon.client == ANONYMOUS
    svc.admit_probe({"cav": "**"}, 0.0)
    rows = svc.rows(123)
    assert rows == [{"t_ns": 123, "service": "probe", "client": INVALID, "reason": "bad_request", "refused": 1},
                    {"t_ns": 123, "service": "agents", "client": "cav1", "reason": "per_client", "refused": 1}]
    assert svc.rows(124) == []
    svc.close()
    assert isinstance(svc.admit_query({"cav": "cav2"}, None, 1.0), Refused)


def test_probe_due_paces_by_time_and_stops_at_n() -> None:
    assert probe_due(-0.1, 0.01, 10) == 0
    assert probe_due(0.0, 0.01, 10) == 1
    assert probe_due(0.0299, 0.01, 10) == 3
    assert probe_due(5.0, 0.01, 10) == 10


def test_bounds_are_checked() -> None:
    with pytest.raises(ValueError):
        ServiceBounds(concurrent=1, per_client=2, rate_per_s=1.0, burst=1.0)
    with pytest.raises(ValueError):
        ServiceBounds(concurrent=1, per_client=1, rate_per_s=float("nan"), burst=1.0)
    with pytest.raises(ValueError):
        ServiceBounds(concurrent=1, per_client=1, rate_per_s=1.0, burst=0.0)


# ---- the scenario's security.limits


def _scenario(limits: dict | None = None, cp: dict | None = None):
    data = copy.deepcopy(load_scenario("default").raw)
    if cp is not None:
        data["cp"] = {**data.get("cp", {}), **cp}
    if limits is not None:
        data.setdefault("security", {})
        data["security"] = {**(data["security"] or {}), "limits": limits}
    return parse_scenario(data, source="s.yaml")


def test_the_probe_caps_default_to_the_scenarios_own_probe_and_reach_the_plan() -> None:
    scn = _scenario(cp={"probe_seconds": 2.0, "probe_mbps": 80.0})
    assert (scn.limits.probe_max_s, scn.limits.probe_max_mbps) == (2.0, 80.0)
    assert _scenario(cp={"probe_seconds": 0.0}).limits.probe_max_s == 0.0  # no probe: every probe refused
    scn = _scenario({"probe_max_s": 3, "queries_per_client": 4})
    assert scn.limits.probe_max_s == 3.0 and scn.limits.queries_per_client == 4
    assert [f.name for f in dataclasses.fields(LimitsPlan)] == [f.name for f in dataclasses.fields(scn.limits)]


@pytest.mark.parametrize("limits, key", [
    ({"probe_flood": 1}, "security.limits.probe_flood"),
    ({"probe_concurrent": 0}, "security.limits.probe_concurrent"),
    ({"probe_concurrent": 1, "probe_per_client": 2}, "security.limits.probe_per_client"),
    ({"queries_concurrent": 4, "queries_per_client": 8}, "security.limits.queries_per_client"),
    ({"probe_max_s": 0.5}, "security.limits.probe_max_s"),  # below cp.probe_seconds (1 s)
    ({"probe_max_mbps": 10}, "security.limits.probe_max_mbps"),
    ({"probe_duty": 2}, "security.limits.probe_duty"),
    ({"queries_per_s": 0}, "security.limits.queries_per_s"),
])
def test_bad_limits_are_refused_with_their_key(limits, key) -> None:
    with pytest.raises((ProfileError, UserError), match=key.replace(".", r"\.")):
        _scenario(limits)


# ---- per-CAV keys: the client is the key the query reached (bus.K.probe_start, bus.K.agents_for)


def test_per_cav_keys_one_cav_uses_up_only_its_own_slots_and_bucket() -> None:
    """A thief with cav-2's credentials asks only on cav-2's keys (the closed bus's access control);
    with bounds per key it takes cav-2's one probe slot and its bucket, and cav-1 still probes. The
    old bounds were shared by all (``probe_concurrent`` 1 and one bucket): cav-1 was refused."""
    lim = Limits(probe_max_s=1.0, probe_duty=0.1)
    mine = RsuServices(lim, now=0.0, clients=("cav-1", "cav-2"), shared=False)
    thief = mine.admit_probe({"cav": "cav-1"}, 0.0, cav="cav-2")  # the key wins over the name it gives
    assert isinstance(thief, tuple) and thief[0].cav == "cav-2" and thief[1].client == "cav-2"
    again = mine.admit_probe({}, 0.1, cav="cav-2")
    assert isinstance(again, Refused) and again.reason == "per_client"
    mine.probe.release(thief[1])
    assert mine.admit_probe({}, 0.2, cav="cav-2").reason == "rate"  # its own bucket is spent ...
    genuine = mine.admit_probe({}, 0.3, cav="cav-1")  # ... and cav-1's is whole
    assert isinstance(genuine, tuple) and genuine[1].client == "cav-1"
    # agents: cav-2's flood fills cav-2's slots only
    flood = [mine.admit_query({}, None, 0.0, cav="cav-2") for _ in range(5)]
    assert [isinstance(t, Ticket) for t in flood] == [True, True, False, False, False]
    assert all(isinstance(mine.admit_query({}, None, 0.0, cav="cav-1"), Ticket) for _ in range(2))
    # a name that is no CAV of this RSU is no client at all
    stranger = mine.admit_query({}, None, 0.0, cav="h1")
    assert isinstance(stranger, Refused) and stranger.reason == "bad_request" and stranger.client == INVALID

    shared = RsuServices(lim, now=0.0, clients=("cav-1", "cav-2"), shared=True)  # the open bus: as before
    assert isinstance(shared.admit_probe({}, 0.0, cav="cav-2"), tuple)
    assert shared.admit_probe({}, 0.3, cav="cav-1").reason == "total"


def test_bounds_per_client_only_need_a_fixed_set_of_clients() -> None:
    with pytest.raises(ValueError, match="fixed set"):
        Limiter("q", ServiceBounds(1, 1, 1.0, 1.0), now=0.0, shared=False)
