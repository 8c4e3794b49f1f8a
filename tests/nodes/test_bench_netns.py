"""``ldt node bench --isolation netns``'s security-on half, without namespaces: its plan and its table.

zenoh's TLS checks the name it connected to; under netns that is the far end of a TUN link or a
harness address, so the closed bus's certificates must name those (the whole bench needs root and
runs by hand: docs/nodes.md, Measured).
"""

from __future__ import annotations

from testbed.nodes import bench_netns
from testbed.nodes.isolation import run_addresses
from testbed.runs.plan import LinkPlan, TunPlan, resolve_link_profile


def _links() -> list[LinkPlan]:
    out = []
    for name, role, block, seed in (("cav-1.wifi", "wifi", bench_netns.WIFI_BLOCK, 100),
                                    ("cav-1.mmwave", "mmwave", bench_netns.MMWAVE_BLOCK, 200)):
        inside, outside = str(block.network_address + 2), str(block.network_address + 1)
        out.append(LinkPlan(name=name, role=role, profile=resolve_link_profile(f"{role}-5ghz" if role == "wifi"
                                                                               else "mmwave-60ghz"),
                            seed=seed, udp=(), tcp=(),
                            tun=TunPlan("cav", "rsu", role, f"cav-{role}", inside, outside)))
    return out


def test_the_security_plan_names_every_address_a_cav_connects_to(tmp_path):
    links = _links()
    plan = bench_netns.netns_security_plan(tmp_path, links, ["cav-1"])
    names = set(run_addresses(plan))
    assert {lk.tun.outside_addr for lk in links} <= names  # the CP and download endpoints
    assert bench_netns.HARNESS["rsu"] in names  # the direct session's
    assert plan.bus.mode == "closed" and list(plan.cavs) == ["cav-1"]
    # the plain bench plan (what stage_security issues from) names none of them: TLS would refuse
    from testbed.nodes.bench import security_plan

    assert not names & set(run_addresses(security_plan(tmp_path, ["cav-1"])))


def _netns_result(mode: str) -> dict:
    return {"wifi": "wifi-5ghz", "mmwave": "mmwave-60ghz", "security": mode,
            "cp": [{"objects": 1, "latency_p50_ms": 7.0, "latency_p99_ms": 9.0, "link_delay_p50_ms": 6.5,
                    "added_p50_ms": 0.4, "direct_p50_ms": 0.3, "pdr": 0.97, "refused": 2 if mode == "on" else 0}],
            "downloads": [{"ok": True, "bytes": 11_800_000, "ms": 900.0, "window_ms": 800.0, "x_window": 1.125,
                           "expected_ms": 780.0, "reason": ""}]}


def test_the_table_holds_each_mode_beside_the_relays_of_the_same_mode():
    relays = {"cp": [{"security": m, "objects": 1, "latency_p50_ms": p, "latency_p99_ms": 8.0,
                      "link_delay_p50_ms": 6.5, "added_p50_ms": 0.2, "direct_p50_ms": 0.2, "pdr_mean": 0.97}
                     for m, p in (("on", 7.7), ("off", 6.6))],
              "downloads": [{"security": m, "bytes": 11_800_000, "mean_ms": ms, "window_expected_ms": 800.0,
                             "x_window_mean": ms / 800, "expected_ms": 780.0}
                            for m, ms in (("on", 1111.0), ("off", 999.0))]
                            + [{"security": "on", "bytes": 11_800_000, "mean_ms": None, "window_expected_ms": None,
                                "x_window_mean": None, "expected_ms": 780.0, "failed": ["select: unavailable"]}]}
    on = bench_netns.format_netns_table(_netns_result("on"), relays)
    assert "(security on)" in on and "2 refused" in on and "failed: select: unavailable" in on
    assert "7.70" in on and "1111.0" in on  # the relays' on figures ...
    assert "6.60" not in on and "999.0" not in on  # ... and not the off ones
    off = bench_netns.format_netns_table(_netns_result("off"), relays)
    assert "6.60" in off and "999.0" in off and "7.70" not in off and "refused" not in off
    assert "failed" not in off


def test_the_cavs_agents_grant_moves_to_where_the_bench_serves_its_store(tmp_path):
    from testbed.nodes import bench, bus
    from testbed.nodes.bench_rsu import RSU_ID

    acl = bus.access_control(bench_netns.netns_security_plan(tmp_path, _links(), ["cav-1"]), "rsu", RSU_ID)
    out = bench.store_acl(acl, ["cav-1"])
    keys = [k for r in out["rules"] for k in r["key_exprs"]]
    before = [k for r in acl["rules"] for k in r["key_exprs"]]
    assert bus.K.agents_for(RSU_ID, "cav-1") + "/**" in before  # a run's RSU serves the CAV's own keys
    assert bus.K.agents_for(RSU_ID, "cav-1") + "/**" not in keys
    root = bus.K.agents(RSU_ID) + "/**"
    assert keys.count(root) == before.count(root) + before.count(bus.K.agents_for(RSU_ID, "cav-1") + "/**")
    assert len(keys) == len(before) and out["default_permission"] == "deny"
    assert out["subjects"] == acl["subjects"] and out["policies"] == acl["policies"]


def test_the_download_table_says_which_congestion_control_the_namespaces_ran():
    r = {**_netns_result("off"), "tcp_cc": {"cav": "cubic", "rsu": "cubic"}}
    assert "TCP (cubic in the namespaces)" in bench_netns.format_netns_table(r)
    assert "TCP (the host's in the namespaces)" in bench_netns.format_netns_table(_netns_result("off"))
